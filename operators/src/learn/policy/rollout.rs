//! Closed-loop evaluation (Diffusion Policy's env runner): receding horizon with action chunks.
//! Every `action_horizon` steps the policy samples `pred_horizon` actions and executes
//! `a_t .. a_{t+Ta-1}`; episodes run side by side in waves of `wave` and replan in one batch.
//! A rollout's sampling noise comes from (seed, episode, its replan count) alone, so its chunks
//! do not depend on which rollouts share its wave or batch (beyond the last bits of batched
//! matmuls).
//!
//! At deployment each method builds its own [`History`] from what a robot would have: the
//! observations, and what its [`super::memory::RolloutMemory`] observes each step (nothing, the
//! Keyframe rule on in-loop labels, or the frozen encoder's tokens).
//!
//! # Output
//! Per episode ([`EpisodeResult`], `episodes.parquet`): `episode`, `env_seed`, `outcome`
//! (success, memory-error, control-error), `success`, `steps`, `replans`, `replan_ms`.
//! Summary ([`EvalSummary`], `summary.json`): success rate with a 95% Wilson interval, outcome
//! counts, mean replan latency.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{Array, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use serde::{Deserialize, Serialize};

use super::memory::{InLoopVlm, KeyframeLoop};
use super::recording;
use super::session::{Controller, EnvSensors, Session};
use super::train::TrainedPolicy;

pub use super::memory::Deployment;
use crate::core::error::{Error, Result};
use crate::dataset::writer::{write_json, write_parquet};
use crate::stages::events::KeyframeConfig;
use crate::stages::label::OracleLabelerConfig;
use crate::stages::label::openai::OpenAiLabelerConfig;
use crate::tasks::recorder::{FrameRecorder, FrameValue};
use crate::tasks::{Env, Outcome, Task, episode_seed};

/// Evaluation parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Rollouts.
    pub episodes: usize,
    /// Seed of the environments (episode i gets `episode_seed(seed, i)`) and of sampling.
    pub seed: u64,
    /// Keyframe: the labeler queried in the loop.
    pub labeler: OracleLabelerConfig,
    /// Keyframe: the rule run on its answers (as in training).
    pub keyframe: KeyframeConfig,
    /// Keyframe: a VLM asked in the loop instead of `labeler` (a policy trained on `openai`
    /// labels: the label stage's settings with the server to ask).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vlm: Option<OpenAiLabelerConfig>,
    /// Rollouts alive at once (their environments, encoder caches and recorded frames):
    /// episodes run in waves of this many, which bounds memory. A rollout's noise is its own, so the
    /// wave changes only the last bits of the network's batched arithmetic.
    #[serde(default = "default_wave")]
    pub wave: usize,
}

fn default_wave() -> usize {
    32
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self { episodes: 100, seed: 1_000_003, labeler: OracleLabelerConfig::default(), keyframe: KeyframeConfig::default(), vlm: None, wave: default_wave() }
    }
}

/// One rollout's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Rollout index.
    pub episode: i64,
    /// The environment's seed.
    pub env_seed: u64,
    /// How it ended.
    pub outcome: Outcome,
    /// Policy steps taken.
    pub steps: usize,
    /// Chunks sampled.
    pub replans: usize,
    /// Mean wall time per replan, ms: this episode's share of the batched policy call (batch
    /// time / batch size) plus its per-step encoder or labeler work since the previous replan.
    pub replan_ms: f64,
}

/// Success rate and its interval over a set of rollouts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// The method evaluated.
    pub method: String,
    /// Rollouts.
    pub episodes: usize,
    /// Successful rollouts.
    pub successes: usize,
    /// `successes / episodes`.
    pub success_rate: f64,
    /// 95% Wilson score interval of the success rate.
    pub interval: [f64; 2],
    /// Rollouts per outcome.
    pub outcomes: BTreeMap<String, usize>,
    /// Mean wall time per replan and episode, ms (policy, encoder and in-loop labeler).
    pub mean_replan_ms: f64,
}

impl EvalSummary {
    /// Rollouts that ended in `outcome` (`success`, `memory-error`, ...; 0 for one none did).
    pub fn outcome_count(&self, outcome: &str) -> usize {
        self.outcomes.get(outcome).copied().unwrap_or(0)
    }
}

/// The 95% Wilson score interval of `k` successes in `n` trials.
pub fn wilson_interval(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (z, n, p) = (1.959_963_984_540_054_f64, n as f64, k as f64 / n as f64);
    let center = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z / (1.0 + z * z / n) * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt();
    [(center - half).max(0.0), (center + half).min(1.0)]
}

/// One rollout in progress.
struct Rollout<'a> {
    episode: i64,
    env_seed: u64,
    env: Box<dyn Env>,
    session: Session<'a>,
    replan_ms: f64,
    /// Recording (`evaluate_recorded`): the frames so far.
    recorder: Option<FrameRecorder>,
}

/// Runs `config.episodes` rollouts of `policy` on `task`; `progress(done, total)` after each
/// replan.
pub fn evaluate(
    task: &dyn Task,
    policy: &TrainedPolicy,
    deployment: &Deployment,
    config: &EvalConfig,
    progress: impl FnMut(usize, usize),
) -> Result<(Vec<EpisodeResult>, EvalSummary)> {
    run(task, policy, deployment, config, None, progress)
}

/// As [`evaluate`], and also every rollout's frames, in episode order, in the schema of
/// [`super::recording::recording_schema`], handed to `sink` as each wave ends (for
/// [`super::recording::RecordingWriter`]).
pub fn evaluate_into(
    task: &dyn Task,
    policy: &TrainedPolicy,
    deployment: &Deployment,
    config: &EvalConfig,
    progress: impl FnMut(usize, usize),
    mut sink: impl FnMut(RecordBatch) -> Result<()>,
) -> Result<(Vec<EpisodeResult>, EvalSummary)> {
    run(task, policy, deployment, config, Some(&mut sink), progress)
}

/// As [`evaluate_into`], the frames collected.
pub fn evaluate_recorded(
    task: &dyn Task,
    policy: &TrainedPolicy,
    deployment: &Deployment,
    config: &EvalConfig,
    progress: impl FnMut(usize, usize),
) -> Result<(Vec<EpisodeResult>, EvalSummary, Vec<RecordBatch>)> {
    let mut recorded = Vec::new();
    let (results, summary) = evaluate_into(task, policy, deployment, config, progress, |frames| {
        recorded.push(frames);
        Ok(())
    })?;
    Ok((results, summary, recorded))
}

fn run(
    task: &dyn Task,
    policy: &TrainedPolicy,
    deployment: &Deployment,
    config: &EvalConfig,
    mut record: Option<&mut dyn FnMut(RecordBatch) -> Result<()>>,
    mut progress: impl FnMut(usize, usize),
) -> Result<(Vec<EpisodeResult>, EvalSummary)> {
    let vlm = config.vlm.as_ref().map(InLoopVlm::new).transpose()?;
    let keyframe = KeyframeLoop { labeler: &config.labeler, rule: &config.keyframe, vlm: vlm.as_ref() };
    let controller = Controller::new(policy, deployment, keyframe, format!("task {}", task.name()))?;
    let method = &policy.run.conditioning.method;
    let step_schema = if record.is_some() { Some(recording::step_schema(task, method, deployment.encoder_shape())?) } else { None };
    let mut results = Vec::with_capacity(config.episodes);
    for wave in waves(config)? {
        let done = results.len();
        for (result, frames) in run_wave(&controller, task, config, wave, step_schema.as_ref(), &mut |in_wave| progress(done + in_wave, config.episodes))? {
            if let (Some(frames), Some(sink)) = (frames, record.as_mut()) {
                sink(frames)?;
            }
            results.push(result);
        }
    }
    let summary = summarize(method.name(), &results);
    Ok((results, summary))
}

/// The waves of `config`: episodes `0..episodes` in consecutive runs of `wave`. A wave is the
/// unit of batching, so the same waves (whoever runs them) give the same bits.
pub fn waves(config: &EvalConfig) -> Result<Vec<Range<i64>>> {
    if config.wave == 0 {
        return Err(Error::Config("eval: wave must be at least 1 (rollouts alive at once)".into()));
    }
    Ok((0..config.episodes).step_by(config.wave).map(|first| first as i64..(first + config.wave).min(config.episodes) as i64).collect())
}

/// Rolls out the episodes `wave` side by side, replanning in one batch; `progress(done)` after
/// each replan, with the wave's episodes finished so far. Returns each episode's result and, with
/// `step_schema` ([`recording::step_schema`]), its frames with `eval.outcome`, in episode order.
pub fn run_wave(
    controller: &Controller,
    task: &dyn Task,
    config: &EvalConfig,
    wave: Range<i64>,
    step_schema: Option<&SchemaRef>,
    progress: &mut dyn FnMut(usize),
) -> Result<Vec<(EpisodeResult, Option<RecordBatch>)>> {
    let mut rollouts: Vec<Rollout> = wave
        .map(|episode| {
            let env_seed = episode_seed(config.seed, episode);
            Ok(Rollout {
                episode,
                env_seed,
                env: task.env(env_seed),
                session: controller.session(config.seed, episode)?,
                replan_ms: 0.0,
                recorder: step_schema.map(|s| FrameRecorder::new(s.clone(), task.fps())).transpose()?,
            })
        })
        .collect::<Result<_>>()?;
    loop {
        // Observe: every live rollout records step t.
        let live: Vec<usize> = (0..rollouts.len()).filter(|&i| !rollouts[i].env.done()).collect();
        if live.is_empty() {
            break;
        }
        for &i in &live {
            let started = Instant::now();
            let r = &mut rollouts[i];
            let raw = r.env.observation();
            controller.observe(&mut r.session, &EnvSensors(r.env.as_ref()), r.env.t(), &raw)?;
            r.replan_ms += started.elapsed().as_secs_f64() * 1e3;
        }
        // Replan, in one batch, the rollouts whose chunk is used up.
        let needy: Vec<usize> = live.iter().copied().filter(|&i| rollouts[i].session.needs_replan()).collect();
        if !needy.is_empty() {
            let started = Instant::now();
            let mut sessions: Vec<&mut Session> = rollouts.iter_mut().enumerate().filter(|(i, _)| needy.contains(i)).map(|(_, r)| &mut r.session).collect();
            controller.replan(&mut sessions)?;
            let share = started.elapsed().as_secs_f64() * 1e3 / needy.len() as f64;
            for &i in &needy {
                rollouts[i].replan_ms += share;
            }
            progress(rollouts.iter().filter(|r| r.env.done()).count());
        }
        for &i in &live {
            let r = &mut rollouts[i];
            let action = r.session.next_action()?;
            if let Some(recorder) = &mut r.recorder {
                let mut values = r.env.frame_values(&action).ok_or_else(|| Error::Config(format!("{} cannot record its rollouts", task.name())))?;
                values.push(FrameValue::Bool(needy.contains(&i)));
                values.extend(r.session.recorded()?);
                recorder.push(values)?;
            }
            r.env.step(&action);
        }
    }
    rollouts
        .into_iter()
        .map(|r| {
            let replans = r.session.replans();
            let result = EpisodeResult {
                episode: r.episode,
                env_seed: r.env_seed,
                outcome: r.env.outcome(),
                steps: r.env.t(),
                replans,
                replan_ms: r.replan_ms / replans.max(1) as f64,
            };
            let frames = r.recorder.map(|recorder| recording::with_outcome(recorder.finish(r.episode)?, result.outcome.as_str())).transpose()?;
            Ok((result, frames))
        })
        .collect()
}

/// The summary of a set of rollouts.
pub fn summarize(method: &str, results: &[EpisodeResult]) -> EvalSummary {
    let successes = results.iter().filter(|r| r.outcome == Outcome::Success).count();
    let mut outcomes = BTreeMap::new();
    for r in results {
        *outcomes.entry(r.outcome.as_str().to_string()).or_insert(0) += 1;
    }
    let n = results.len();
    EvalSummary {
        method: method.to_string(),
        episodes: n,
        successes,
        success_rate: if n == 0 { 0.0 } else { successes as f64 / n as f64 },
        interval: wilson_interval(successes, n),
        outcomes,
        mean_replan_ms: if n == 0 { 0.0 } else { results.iter().map(|r| r.replan_ms).sum::<f64>() / n as f64 },
    }
}

/// Writes `DIR/episodes.parquet` and `DIR/summary.json` (atomically).
pub fn write_results(dir: &Path, results: &[EpisodeResult], summary: &EvalSummary) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let schema = Schema::new(vec![
        Field::new("episode", DataType::Int64, false),
        Field::new("env_seed", DataType::Int64, false),
        Field::new("outcome", DataType::Utf8, false),
        Field::new("success", DataType::Boolean, false),
        Field::new("steps", DataType::Int64, false),
        Field::new("replans", DataType::Int64, false),
        Field::new("replan_ms", DataType::Float64, false),
    ]);
    let columns: Vec<Arc<dyn Array>> = vec![
        Arc::new(Int64Array::from_iter_values(results.iter().map(|r| r.episode))),
        // Parquet has no unsigned 64-bit logical type every reader understands; the bits are kept.
        Arc::new(Int64Array::from_iter_values(results.iter().map(|r| r.env_seed as i64))),
        Arc::new(StringArray::from_iter_values(results.iter().map(|r| r.outcome.as_str()))),
        Arc::new(BooleanArray::from_iter(results.iter().map(|r| Some(r.outcome == Outcome::Success)))),
        Arc::new(Int64Array::from_iter_values(results.iter().map(|r| r.steps as i64))),
        Arc::new(Int64Array::from_iter_values(results.iter().map(|r| r.replans as i64))),
        Arc::new(Float64Array::from_iter_values(results.iter().map(|r| r.replan_ms))),
    ];
    write_parquet(&dir.join("episodes.parquet"), &RecordBatch::try_new(Arc::new(schema), columns)?)?;
    write_json(&dir.join("summary.json"), summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_hand_computed_values() {
        // k = 95, n = 100: the textbook value [0.8883, 0.9785].
        let [lo, hi] = wilson_interval(95, 100);
        assert!((lo - 0.88826).abs() < 1e-4 && (hi - 0.97845).abs() < 1e-4, "{lo} {hi}");
        let [lo, hi] = wilson_interval(0, 10);
        assert!(lo == 0.0 && (hi - 0.27753).abs() < 1e-4, "{hi}");
        assert!((wilson_interval(10, 10)[1] - 1.0).abs() < 1e-12);
    }
}
