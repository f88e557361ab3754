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
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{Array, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};

use super::memory::{KeyframeLoop, RolloutMemory, camera_tokens};
use super::train::TrainedPolicy;
use super::{History, recording};

pub use super::memory::Deployment;
use crate::core::error::{Error, Result};
use crate::dataset::writer::{write_json, write_parquet};
use crate::stages::events::KeyframeConfig;
use crate::stages::label::{OracleLabelerConfig, mix};
use crate::tasks::recorder::{FrameRecorder, FrameValue};
use crate::tasks::{Env, Outcome, Task, episode_seed};
use crate::vision::patch::mean_token;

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
        Self { episodes: 100, seed: 1_000_003, labeler: OracleLabelerConfig::default(), keyframe: KeyframeConfig::default(), wave: default_wave() }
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
    history: History,
    memory: Box<dyn RolloutMemory + 'a>,
    queue: std::collections::VecDeque<Vec<f32>>,
    replans: usize,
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
    if config.wave == 0 {
        return Err(Error::Config("eval: wave must be at least 1 (rollouts alive at once)".into()));
    }
    let conditioning = &policy.run.conditioning;
    let norm = &policy.run.normalizers;
    let pc = &policy.run.training.policy;
    if let Some((hidden, _)) = deployment.encoder_shape()
        && hidden != conditioning.token_dim
    {
        return Err(Error::Config(format!("the encoder's tokens are {hidden} wide but the policy was trained on {}-wide tokens", conditioning.token_dim)));
    }
    let model_err = |e: candle_core::Error| Error::Internal(format!("rollout: {e}"));
    // Baselines trained with image features: the backbone of their tokenize stage.
    let image = match &policy.run.training.image {
        None => None,
        Some(features) => {
            let tokenizer = features
                .tokenizer
                .as_ref()
                .ok_or_else(|| Error::Config(format!("the policy's image features ({}) name no tokenize stage in its dataset", features.tokens)))?;
            let image_norm = norm.image.as_ref().ok_or_else(|| Error::Internal("image features without their normalizer".into()))?;
            Some((tokenizer.build_backbone()?, tokenizer.camera.clone(), [features.patches, image_norm.min.len()], image_norm))
        }
    };
    let state_dim = conditioning.obs_dim - image.as_ref().map_or(0, |(_, _, [_, dim], _)| *dim);
    let step_schema = if record.is_some() { Some(recording::step_schema(task, &conditioning.method, deployment.encoder_shape())?) } else { None };
    let keyframe = || KeyframeLoop { labeler: &config.labeler, rule: &config.keyframe };
    let mut results = Vec::with_capacity(config.episodes);
    for first in (0..config.episodes).step_by(config.wave) {
        let wave = first as i64..(first + config.wave).min(config.episodes) as i64;
        let mut rollouts: Vec<Rollout> = wave
            .map(|episode| {
                let env_seed = episode_seed(config.seed, episode);
                Ok(Rollout {
                    episode,
                    env_seed,
                    env: task.env(env_seed),
                    history: History::default(),
                    memory: deployment.start(keyframe(), norm, config.seed, episode)?,
                    queue: Default::default(),
                    replans: 0,
                    replan_ms: 0.0,
                    recorder: step_schema.as_ref().map(|s| FrameRecorder::new(s.clone(), task.fps())).transpose()?,
                })
            })
            .collect::<Result<_>>()?;
        loop {
            // Observe: every live rollout records step t.
            let live: Vec<usize> = (0..rollouts.len()).filter(|&i| !rollouts[i].env.done()).collect();
            if live.is_empty() {
                break;
            }
            let mut observe_ms = vec![0.0; rollouts.len()];
            for &i in &live {
                let started = Instant::now();
                let r = &mut rollouts[i];
                let t = r.env.t();
                let raw = r.env.observation();
                if raw.len() != state_dim {
                    return Err(Error::Config(format!(
                        "task {}: its observations are {} wide, but the policy observes {state_dim} (was it trained on another task?)",
                        task.name(),
                        raw.len()
                    )));
                }
                let mut obs = norm.obs.normalize(&raw);
                if let Some((backbone, camera, shape, image_norm)) = &image {
                    let tokens = camera_tokens(r.env.as_ref(), backbone.as_ref(), camera, *shape)?;
                    obs.extend(image_norm.normalize(&mean_token(&tokens.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(model_err)?, shape[1])));
                }
                r.history.obs.push(obs);
                r.memory.observe(r.env.as_ref(), t, &raw, &mut r.history)?;
                observe_ms[i] = started.elapsed().as_secs_f64() * 1e3;
            }
            for &i in &live {
                rollouts[i].replan_ms += observe_ms[i];
            }
            // Replan, in one batch, the rollouts whose chunk is used up.
            let needy: Vec<usize> = live.iter().copied().filter(|&i| rollouts[i].queue.is_empty()).collect();
            if !needy.is_empty() {
                let started = Instant::now();
                let mut cond = Vec::with_capacity(needy.len() * conditioning.cond_dim());
                for &i in &needy {
                    let r = &rollouts[i];
                    conditioning.condition(&r.history, r.env.t(), &mut cond);
                }
                // Each rollout's noise from (seed, episode, its replan count) alone.
                let seeds: Vec<u64> = needy.iter().map(|&i| mix(mix(config.seed, rollouts[i].episode as u64, 5), rollouts[i].replans as u64, 6)).collect();
                let chunks = policy.act_rows(&cond, &seeds)?;
                let share = started.elapsed().as_secs_f64() * 1e3 / needy.len() as f64;
                for (&i, chunk) in needy.iter().zip(chunks) {
                    let r = &mut rollouts[i];
                    let start = pc.obs_horizon - 1;
                    r.queue.extend(chunk.into_iter().skip(start).take(pc.action_horizon));
                    r.replans += 1;
                    r.replan_ms += share;
                }
                progress(results.len() + rollouts.iter().filter(|r| r.env.done()).count(), config.episodes);
            }
            for &i in &live {
                let r = &mut rollouts[i];
                let action = r.queue.pop_front().ok_or_else(|| Error::Internal("empty action queue after a replan".into()))?;
                if let Some(recorder) = &mut r.recorder {
                    let mut values = r.env.frame_values(&action).ok_or_else(|| Error::Config(format!("{} cannot record its rollouts", task.name())))?;
                    values.push(FrameValue::Bool(needy.contains(&i)));
                    values.extend(r.memory.recorded()?);
                    recorder.push(values)?;
                }
                r.env.step(&action);
            }
        }
        for r in rollouts {
            let result = EpisodeResult {
                episode: r.episode,
                env_seed: r.env_seed,
                outcome: r.env.outcome(),
                steps: r.env.t(),
                replans: r.replans,
                replan_ms: r.replan_ms / r.replans.max(1) as f64,
            };
            if let (Some(recorder), Some(sink)) = (r.recorder, record.as_mut()) {
                sink(recording::with_outcome(recorder.finish(r.episode)?, result.outcome.as_str())?)?;
            }
            results.push(result);
        }
    }
    let summary = summarize(conditioning.method.name(), &results);
    Ok((results, summary))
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
