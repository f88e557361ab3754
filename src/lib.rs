//! wksp: workspace models, VLM-distilled memory for robot policies, as Arrow dataflows.
//!
//! This facade re-exports the two crates: [`operators`] (dataset format, operator contract,
//! dataflow adapters, tasks, labelers, event rules) and [`pipelines`] (compositions and their
//! configs). The `wksp` binary is the CLI over both.

pub use wksp_operators as operators;
pub use wksp_pipelines as pipelines;
