//! `wksp eval`: roll a trained policy out in closed loop on a task, with what its run recorded
//! for deployment (`RUN/deployment.json`: the Keyframe rule, its labeler, the encoder run), and
//! write the results (`OUT/episodes.parquet`, `OUT/summary.json`) and, when asked, every rollout
//! as an episode of a LeRobot dataset (see [`wksp_operators::learn::policy::recording`]).

use std::path::PathBuf;

use wksp_operators::dataset::DatasetInfo;
use wksp_operators::learn::policy::deployment::{DeploymentRecord, KeyframeFlags};
use wksp_operators::learn::policy::recording::{RecordingWriter, recording_schema};
use wksp_operators::learn::policy::rollout::{Deployment, EvalConfig, EvalSummary, evaluate, evaluate_into, write_results};
use wksp_operators::learn::policy::train::TrainedPolicy;
use wksp_operators::stages::label::OracleLabelerConfig;
use wksp_operators::tasks::TaskConfig;
use wksp_operators::{Error, Result};

/// One evaluation.
#[derive(Debug, Clone)]
pub struct EvalRequest {
    /// A `wksp train-policy` run directory.
    pub policy: PathBuf,
    /// The task to roll out in.
    pub task: TaskConfig,
    /// Wksp: the encoder run (None: the one the run's deployment record names).
    pub encoder: Option<PathBuf>,
    /// Rollouts.
    pub episodes: usize,
    /// Seed of the environments and of sampling.
    pub seed: u64,
    /// Keyframe: the in-loop labeler's error rates (None: the training labels' rates).
    pub false_positive_rate: Option<f64>,
    /// See `false_positive_rate`.
    pub false_negative_rate: Option<f64>,
    /// Keyframe: rule settings, each of which must agree with the recorded rule.
    pub keyframe: KeyframeFlags,
    /// Rollouts alive at once.
    pub wave: usize,
    /// Where `episodes.parquet` and `summary.json` go.
    pub out: PathBuf,
    /// Also record every rollout as a dataset here.
    pub record: Option<PathBuf>,
}

/// Runs `request`; `progress(done, total)` after each replan. Returns the summary and the
/// recorded dataset's info when it was asked for.
pub fn run_eval(request: &EvalRequest, progress: impl FnMut(usize, usize)) -> Result<(EvalSummary, Option<DatasetInfo>)> {
    let policy = TrainedPolicy::load(&request.policy)?;
    let task = request.task.build()?;
    let record = DeploymentRecord::load(&request.policy)?;
    let encoder = record.encoder(request.encoder.as_deref(), &request.policy)?;
    let deployment = Deployment::for_method(&policy.run.conditioning.method, encoder.as_deref())?;
    let trained = record.labeler.clone().unwrap_or_default();
    let config = EvalConfig {
        episodes: request.episodes,
        seed: request.seed,
        labeler: OracleLabelerConfig {
            false_positive_rate: request.false_positive_rate.unwrap_or(trained.false_positive_rate),
            false_negative_rate: request.false_negative_rate.unwrap_or(trained.false_negative_rate),
            sample_rate: trained.sample_rate,
            seed: request.seed,
        },
        keyframe: record.keyframe(request.keyframe, &request.policy)?,
        wave: request.wave,
    };
    let (results, summary, writer) = match &request.record {
        None => {
            let (results, summary) = evaluate(task.as_ref(), &policy, &deployment, &config, progress)?;
            (results, summary, None)
        }
        Some(_) if request.episodes == 0 => return Err(Error::Config("no rollouts to record (--episodes 0)".into())),
        Some(dir) => {
            let provenance = serde_json::json!({
                "policy": request.policy, "encoder": encoder, "method": policy.run.conditioning.method,
                "task": task.name(), "task_config": task.config_json(), "eval": config,
            });
            // Opened (and locked) before the rollouts, so an existing dataset there is refused
            // before any runs; each wave's rollouts are written as it ends.
            let schema = recording_schema(task.as_ref(), &policy.run.conditioning.method, deployment.encoder_shape())?;
            let mut writer = RecordingWriter::create(dir, task.as_ref(), provenance, schema)?;
            let (results, summary) = evaluate_into(task.as_ref(), &policy, &deployment, &config, progress, |frames| writer.push(&frames))?;
            (results, summary, Some(writer))
        }
    };
    write_results(&request.out, &results, &summary)?;
    let info = writer.map(RecordingWriter::finish).transpose()?;
    Ok((summary, info))
}
