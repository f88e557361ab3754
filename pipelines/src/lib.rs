//! wksp pipelines: plain functions that compose stages into one timely dataflow, and the
//! configs that describe them (TOML files for `wksp run`, flags for the other verbs).

pub mod config;
pub mod eval;
pub mod experiments;
pub mod export;
pub mod follow;
pub mod inspect;
pub mod latency;
pub mod plot;
pub mod probe;
pub mod relabel;
pub mod resolve;
pub mod run;
pub mod serve;
pub mod source;
pub mod stream;
pub mod train;
pub mod view;
pub mod workspace_figures;

pub use config::{CollectConfig, EventsConfig, LabelConfig, PipelineConfig, SourceConfig, StageConfig, TaskConfig};
pub use run::{Pipeline, Progress, RunSummary, run_pipeline};
