//! Model pieces of the learning core that need no tensor library: assignment for the set
//! decoder's loss, and the diffusion noise schedule.

pub mod matching;
pub mod noise_scheduler;
