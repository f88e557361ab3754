//! Experiments and analyses: each runs its pipelines and trainings into one directory, reuses
//! whatever an earlier run finished, and returns a report value that renders to Markdown and
//! JSON (`DIR/report.md`, `DIR/report.json`).
//!
//! - [`point_goal`]: the paper's section 2 (success versus horizon for the four methods).
//! - [`label_noise`]: the event rules' event-time error on PointGoal under label noise.
//! - [`image_label_noise`]: the same on CubeDrop with points, and the salient sets' recall.
//! - [`manipulation`]: the paper's main result, the four methods on the Franka tasks.

pub mod image_label_noise;
pub mod label_noise;
pub mod manipulation;
pub mod point_goal;

use std::path::{Path, PathBuf};

use serde::Serialize;
use wksp_operators::Result;
use wksp_operators::dataset::WriterOptions;
use wksp_operators::dataset::writer::{write_atomic, write_json};

use crate::config::{PipelineConfig, SourceConfig, StageConfig};
use crate::run::run_pipeline;

/// Progress of an experiment, one line per finished step.
pub type Log<'a> = &'a (dyn Fn(&str) + Sync);

/// Runs one pipeline on `workers` threads of this process (an output that is up to date is
/// left alone) and returns its output directory.
pub fn pipeline(workers: usize, source: SourceConfig, stages: Vec<StageConfig>, output: PathBuf) -> Result<PathBuf> {
    let config = PipelineConfig { source, stages, output: output.clone() };
    let timely = match workers {
        0 | 1 => timely::Config::thread(),
        w => timely::Config::process(w),
    };
    run_pipeline(&config, timely, WriterOptions::default(), None)?;
    Ok(output)
}

/// Writes `DIR/report.json` and `DIR/report.md`, each atomically.
pub fn write_report<R: Serialize>(dir: &Path, report: &R, markdown: &str) -> Result<()> {
    write_json(&dir.join("report.json"), report)?;
    write_atomic(&dir.join("report.md"), markdown.as_bytes())
}
