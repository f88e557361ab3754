//! Learning: the workspace encoder and its trainer, the diffusion policy with its four
//! conditionings, training and closed-loop rollouts, and the run directories both trainers
//! write (resume, checkpoints, metrics).

pub mod encoder;
pub mod policy;
pub mod run_dir;
pub mod training;
