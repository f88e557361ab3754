//! wksp stages: the dataset format, the operator contract and its dataflow adapters, tasks,
//! labelers and event post-processing.
//!
//! Every stage is a core with no I/O ([`op::BatchOp`]) built by a validated plan node
//! ([`op::Stage`]); [`dataflow`] runs stages on timely workers, and [`op::drive_episodes`]
//! runs them in-process, as the reference.

pub mod batch;
pub mod collect;
pub mod dataflow;
pub mod dataset;
pub mod encode;
pub mod error;
pub mod events;
pub mod label;
pub mod models;
pub mod op;
pub mod policy;
pub mod run_dir;
pub mod salient;
pub mod schema;
pub mod sim;
pub mod tasks;
pub mod train_encoder;
pub mod vision;

pub use error::{Error, Location, Result};
