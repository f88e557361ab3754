//! Experiments and analyses: each runs its pipelines and trainings into one directory, reuses
//! whatever an earlier run finished, and returns a report value that renders to Markdown and
//! JSON (`DIR/report.md`, `DIR/report.json`).
//!
//! - [`point_goal`]: the paper's section 2 (success versus horizon for the four methods).
//! - [`label_noise`]: the event rules' event-time error on PointGoal under label noise.
//! - [`image_label_noise`]: the same on CubeDrop with points, and the salient sets' recall.
//! - [`manipulation`]: the paper's main result, the four methods on the Franka tasks.
//! - [`supervision`]: the paper's supervision ablation, on the manipulation experiment's cells.
//! - [`noise_success`]: Wksp and Keyframe success as the labels grow noisy, on the same cells.
//! - [`jitter`]: Keyframe on exact and jittered keyframe timings (the paper's aliasing study).

pub mod image_label_noise;
pub mod jitter;
pub mod label_noise;
pub mod manipulation;
pub mod noise_success;
pub mod point_goal;
pub mod supervision;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow::array::RecordBatch;

use serde::Serialize;
use serde::de::DeserializeOwned;
use wksp_operators::core::batch;
use wksp_operators::core::schema::EPISODE_INDEX;
use wksp_operators::dataset::writer::{write_atomic, write_json};
use wksp_operators::dataset::{Dataset, WriterOptions};
use wksp_operators::learn::policy::recording::outcome_of;
use wksp_operators::learn::policy::rollout::{Deployment, EvalConfig, EvalSummary, evaluate, evaluate_into, write_results};
use wksp_operators::learn::policy::train::{PolicyRunState, PolicyTrainingConfig, TrainedPolicy};
use wksp_operators::tasks::Task;
use wksp_operators::{Error, Result};

use crate::config::{PipelineConfig, SourceConfig, StageConfig};
use crate::run::run_pipeline;

/// Progress of an experiment, one line per finished step.
pub type Log<'a> = &'a (dyn Fn(&str) + Sync);

/// Runs one pipeline on `workers` threads of this process (an output that is up to date is
/// left alone) and returns its output directory.
pub fn pipeline(workers: usize, source: SourceConfig, stages: Vec<StageConfig>, output: PathBuf) -> Result<PathBuf> {
    let config = PipelineConfig { source, stages, output: output.clone(), append: false };
    let timely = match workers {
        0 | 1 => timely::Config::thread(),
        w => timely::Config::process(w),
    };
    run_pipeline(&config, timely, WriterOptions::default(), None)?;
    Ok(output)
}

/// Writes `DIR/report.json` and `DIR/report.md`, each atomically.
pub fn write_report<R: Serialize>(dir: &Path, report: &R, markdown: &str) -> Result<()> {
    write_report_as(dir, "report", report, markdown)
}

/// Writes `DIR/{stem}.json` and `DIR/{stem}.md`, each atomically (the ablations, which share
/// a manipulation run's directory and its `report.*`).
pub fn write_report_as<R: Serialize>(dir: &Path, stem: &str, report: &R, markdown: &str) -> Result<()> {
    write_json(&dir.join(format!("{stem}.json")), report)?;
    write_atomic(&dir.join(format!("{stem}.md")), markdown.as_bytes())
}

/// A cell's `dir/cell.json` from an earlier run, when `current` says it was made by this
/// configuration (a missing or unreadable file is a cell still to run).
pub fn finished_cell<C: DeserializeOwned>(dir: &Path, current: impl Fn(&C) -> bool) -> Option<C> {
    let text = std::fs::read_to_string(dir.join("cell.json")).ok()?;
    serde_json::from_str::<C>(&text).ok().filter(current)
}

/// Where a cell's policy trains and where its evaluation goes.
#[derive(Debug, Clone, Copy)]
pub struct CellDirs<'a> {
    /// The policy's run directory: the cell's own `policy/`, or another cell's whose policy it
    /// shares (a finished run resumes at its last step and trains no more).
    pub policy: &'a Path,
    /// The cell's directory: `eval/` and the filmstrips go here.
    pub cell: &'a Path,
}

/// One method's cell: trains `training` on the dataset `data` into `dirs.policy` (with its
/// `deployment.json`), then rolls it out on `task` into `dirs.cell/eval`; a Wksp policy deploys
/// the `encoder` run. With `filmstrip_camera` (an image task's camera column), the first rollout
/// of each outcome is drawn as `dirs.cell/eval/{outcome}.png`; returned as (outcome, path under
/// `dirs.cell`).
pub fn train_and_evaluate(
    task: &dyn Task,
    data: &Path,
    training: PolicyTrainingConfig,
    encoder: Option<&Path>,
    eval: &EvalConfig,
    dirs: CellDirs<'_>,
    filmstrip_camera: Option<&str>,
) -> Result<(PolicyRunState, EvalSummary, BTreeMap<String, PathBuf>)> {
    let (run, dir) = (dirs.policy, dirs.cell);
    let method = training.method.clone();
    let (state, _) = crate::train::train_policy_on(&Dataset::open(data)?, training, run, &mut |_, _, _| true)?;
    let policy = TrainedPolicy::load(run)?;
    let deployment = Deployment::for_method(&method, encoder)?;
    let mut filmstrips = BTreeMap::new();
    let (results, summary) = match filmstrip_camera {
        None => evaluate(task, &policy, &deployment, eval, |_, _| {})?,
        Some(camera) => {
            // Only the first rollout of each outcome is kept, so memory stays one episode's.
            let mut first: BTreeMap<String, RecordBatch> = BTreeMap::new();
            let evaluated = evaluate_into(
                task,
                &policy,
                &deployment,
                eval,
                |_, _| {},
                |frames| {
                    first.entry(outcome_of(&frames)?.to_string()).or_insert(frames);
                    Ok(())
                },
            )?;
            for (outcome, frames) in &first {
                let path = PathBuf::from("eval").join(format!("{outcome}.png"));
                let episode = batch::i64_column(frames, EPISODE_INDEX)?.value(0);
                let title = format!("{} on {}: rollout {episode}, {outcome}", method.name(), task.name());
                crate::inspect::rollout_filmstrip(frames, camera, &title, &dir.join(&path))?;
                filmstrips.insert(outcome.clone(), path);
            }
            evaluated
        }
    };
    write_results(&dir.join("eval"), &results, &summary)?;
    Ok((state, summary, filmstrips))
}

/// Checks that every noise rate is a probability.
pub fn check_rates(experiment: &str, rates: &[f64]) -> Result<()> {
    if rates.iter().any(|r| !(0.0..=1.0).contains(r)) {
        return Err(Error::Config(format!("{experiment}: noise rates must lie in [0, 1], got {rates:?}")));
    }
    Ok(())
}
