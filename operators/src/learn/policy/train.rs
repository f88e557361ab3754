//! Trains a diffusion policy for one method (paper appendix B.1): windows sampled uniformly over
//! all frames, actions and conditions normalized to [-1, 1] from the dataset's `stats.json`,
//! AdamW with warmup and cosine decay, gradient clipping, and an EMA of the weights, which is
//! what is saved and evaluated.
//!
//! # Input
//! A dataset with `observation.state` and `action`; Keyframe also needs `event.memory` from the
//! Keyframe rule (`wksp events --rule keyframe`), Wksp needs `workspace.token` (`wksp encode`).
//! With `image` (image tasks, the baselines), each step's observation is `observation.state`
//! followed by the mean of that frame's patch tokens (a frozen backbone's features, from `wksp
//! tokenize`), each part min-max normalized on its own; or, with `image.pooler`, the state
//! alone, and every patch token of each observed frame (each channel min-max normalized over
//! all patches) goes through an attention pooler trained with the policy, whose features end
//! the condition. Its weights are saved beside the U-Net's under `image_pooler.`.
//!
//! # Window at frame t (To = 2, T = 16)
//! Condition: [`Conditioning::condition`] at t. Actions: `a_{t-To+1} .. a_{t-To+T}`, indices
//! clamped into the episode (Diffusion Policy's edge padding); the rollout executes
//! `a_t .. a_{t+Ta-1}`.
//!
//! # Run directory
//! ```text
//! RUN/config.json            the training config, resolved (condition width, normalizers)
//! RUN/model.safetensors      the EMA weights (keys: the U-Net's LeRobot state_dict keys)
//! RUN/metrics.parquet        step, loss, lr
//! RUN/last/                  live weights, EMA, optimizer moments and state.json, to resume
//! RUN/snapshots/step-N/      with `snapshot_every`: config.json and the EMA weights at step N
//! ```
//! Batches and noise are drawn from (seed, step), so a resumed run equals an uninterrupted one.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, Float32Array, Float64Array, Int64Array, RecordBatch};
use arrow::datatypes::{DataType, Field, Int64Type};
use candle_core::{Device, Module, Tensor, Var};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{Conditioning, History, ImagePooler, Memory, Method, Normalizers};
use crate::core::batch;
use crate::core::error::{Error, Location, Result};
use crate::core::schema::{ACTION, EVENT_MEMORY, OBSERVATION_STATE};
use crate::dataset::Dataset;
use crate::dataset::stats::Accumulator;
use crate::dataset::writer::write_json;
use crate::learn::run_dir::{commit_checkpoint, read_json, save_optimizer, save_tensors, save_vars};
use crate::learn::training::{self, Checkpoints, MetricRow, RunState, model_err, named_vars, run_steps, write_metrics};
use crate::models::attention_pool::AttentionPooler;
use crate::models::diffusion_policy::{DiffusionPolicy, DiffusionPolicyConfig, MinMax};
use crate::models::ema::{Ema, EmaConfig};
use crate::models::noise_scheduler::{NoiseScheduler, NoiseSchedulerConfig, Sampler};
use crate::models::optim::{AdamW, AdamWConfig, WarmupCosine, clip_grad_norm};
use crate::models::seeded_init::SeededVarMap;
use crate::models::unet::{ConditionalUnet1d, UnetConfig};
use crate::stages::encode::WORKSPACE_TOKEN;
use crate::stages::label::mix;
use crate::stages::tokenize::{TokenizeConfig, tensor_rows, tokenizer_of};
use crate::vision::patch::mean_token;

/// Image tasks: the frozen backbone features every observation carries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageFeatures {
    /// The patch-token column (`tokens.global`) whose per-frame mean joins each observation.
    pub tokens: String,
    /// The tokenize stage that made them, from the dataset's provenance where it names one (set
    /// by [`load_episodes`]), so that a rollout makes the same features from its camera.
    #[serde(default)]
    pub tokenizer: Option<TokenizeConfig>,
    /// Patches per frame in the training data (set by [`load_episodes`]): a rollout's frames
    /// must give as many.
    #[serde(default)]
    pub patches: usize,
    /// Pool every patch token with a learned pooler trained with the policy, instead of
    /// appending the frozen mean token to the observation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pooler: Option<ImagePooler>,
}

impl ImageFeatures {
    /// The mean token of `tokens` (a column of `wksp tokenize`), nothing filled in yet.
    pub fn mean(tokens: &str) -> Self {
        Self { tokens: tokens.into(), tokenizer: None, patches: 0, pooler: None }
    }
}

/// Policy training parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyTrainingConfig {
    /// What the policy is conditioned on.
    pub method: Method,
    /// Network, schedule and horizons (action and condition widths are set from the data).
    pub policy: DiffusionPolicyConfig,
    /// Wksp: the proprio part is the first `proprio_dims` components of `observation.state`.
    pub proprio_dims: usize,
    /// Optimizer.
    pub optimizer: AdamWConfig,
    /// Peak learning rate.
    pub lr: f64,
    /// Warmup steps.
    pub warmup_steps: u64,
    /// Training steps.
    pub max_steps: u64,
    /// Windows per batch.
    pub batch_size: usize,
    /// Global gradient-norm bound.
    pub grad_clip: f64,
    /// Weight averaging.
    pub ema: EmaConfig,
    /// Save `last/` (and metrics) every this many steps.
    pub checkpoint_every: u64,
    /// Also keep the EMA weights every this many steps (0: never; a multiple of
    /// `checkpoint_every`) as a run directory of their own, `RUN/snapshots/step-N/`, which `wksp
    /// eval` takes: a learning curve from one run (on its learning-rate schedule). Not part of
    /// the run's identity: changing it resumes the run.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub snapshot_every: u64,
    /// Seed of initialization, batches and noise.
    pub seed: u64,
    /// Image tasks: frozen backbone features appended to each observation (not for Wksp, which
    /// sees frames through its workspace tokens).
    #[serde(default)]
    pub image: Option<ImageFeatures>,
}

impl PolicyTrainingConfig {
    /// A named preset for `method`: `test` (seconds), `quick` (tens of seconds on 2 cores, the
    /// PointGoal experiment) or `paper` (the paper's table B.1, for a GPU).
    ///
    /// `test` and `quick` use Ta = 4 and T = 8: PointGoal's expert moves in the last 4 steps,
    /// and with Ta = 4 a replan lands exactly where the move starts for every L in the
    /// experiment (L − 4 is a multiple of 4), so the decision can use the latest observation.
    pub fn preset(name: &str, method: Method) -> Result<Self> {
        let unet = |dims: Vec<usize>, embed: usize, kernel: usize| UnetConfig {
            action_dim: 1,
            global_cond_dim: 1,
            step_embed_dim: embed,
            down_dims: dims,
            kernel_size: kernel,
            n_groups: 8,
            film_scale: true,
        };
        let small = DiffusionPolicyConfig {
            unet: unet(vec![16, 32, 64], 16, 3),
            scheduler: NoiseSchedulerConfig::default(),
            obs_horizon: 2,
            action_horizon: 4,
            pred_horizon: 8,
            sampler: Sampler::Ddim,
            inference_steps: 10,
        };
        let base = Self {
            method,
            policy: small.clone(),
            proprio_dims: 2,
            optimizer: AdamWConfig { weight_decay: 1e-6, beta1: 0.95, ..Default::default() },
            lr: 3e-3,
            warmup_steps: 20,
            max_steps: 300,
            batch_size: 32,
            grad_clip: 1.0,
            ema: EmaConfig::default(),
            checkpoint_every: 100,
            snapshot_every: 0,
            seed: 0,
            image: None,
        };
        Ok(match name {
            "test" => Self { max_steps: 500, ..base },
            // Measured on PointGoal (200 demos, 2 cores): at L = 32 (Keyframe), dims [16, 32, 64]
            // and 1200 steps reach 87% success in 48 s, dims [32, 64, 128] 89% in 101 s; at L = 64
            // (Wksp) 1200 steps reach 62%, 3600 steps 90%: longer training sharpens when the move
            // starts. 2000 steps keep the whole quick experiment near 12 minutes.
            "quick" => Self { max_steps: 2000, batch_size: 64, checkpoint_every: 500, ..base },
            "paper" => Self {
                policy: DiffusionPolicyConfig {
                    unet: unet(vec![64, 128, 256], 64, 5),
                    action_horizon: 8,
                    pred_horizon: 16,
                    sampler: Sampler::Ddpm,
                    inference_steps: 100,
                    ..small
                },
                lr: 1e-4,
                warmup_steps: 500,
                max_steps: 500_000,
                batch_size: 128,
                checkpoint_every: 5000,
                ..base
            },
            other => return Err(Error::Config(format!("unknown policy preset '{other}' (test, quick, paper)"))),
        })
    }
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// The resolved configuration saved as `RUN/config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyRunConfig {
    /// The training config, with the U-Net's widths set from the data.
    pub training: PolicyTrainingConfig,
    /// How conditions are built.
    pub conditioning: Conditioning,
    /// The normalizers of the training data.
    pub normalizers: Normalizers,
}

/// One training episode: its history and normalized actions.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyEpisode {
    /// Episode index.
    pub episode: i64,
    /// Normalized past, as the method reads it.
    pub history: History,
    /// Normalized actions, one row per step.
    pub actions: Vec<Vec<f32>>,
}

fn minmax(stats: &crate::dataset::FeatureStats) -> MinMax {
    MinMax::new(stats.min.iter().map(|&v| v as f32).collect(), stats.max.iter().map(|&v| v as f32).collect())
}

fn rows(values: Vec<f32>, dim: usize, norm: &MinMax) -> Vec<Vec<f32>> {
    norm.normalize(&values).chunks(dim.max(1)).map(<[f32]>::to_vec).collect()
}

/// The normalizers of `dataset` for `method` (from `meta/stats.json`, which holds no statistics
/// of tensor columns: [`load_episodes`] sets `image` from the features it reads).
pub fn normalizers(dataset: &Dataset, method: &Method) -> Result<Normalizers> {
    let mut features = vec![OBSERVATION_STATE, ACTION];
    if method.memory() == Memory::WorkspaceTokens {
        features.push(WORKSPACE_TOKEN);
    }
    let stats = dataset.feature_stats(&features)?;
    Ok(Normalizers { obs: minmax(&stats[0]), action: minmax(&stats[1]), token: stats.get(2).map(minmax), image: None })
}

/// The min-max normalizer of image features: per channel over `rows` (mean tokens, or patch
/// tokens), each `dim` wide.
fn image_minmax<'a>(rows: impl IntoIterator<Item = &'a [f32]>) -> MinMax {
    let mut acc: Option<Accumulator> = None;
    for row in rows {
        let row: Vec<f64> = row.iter().map(|&v| f64::from(v)).collect();
        acc.get_or_insert_with(|| Accumulator::new(row.len())).push(&row);
    }
    acc.map_or_else(|| MinMax::new(Vec::new(), Vec::new()), |a| minmax(&a.finish()))
}

/// Adds each step's image `features` (as [`frame_features`] gives them), normalized by `norm`,
/// to `history`: joined to its observation, or with a pooler as its patches.
fn append_image_features(history: &mut History, features: Vec<Vec<f32>>, norm: &MinMax, pooled: bool, at: &Location, column: &str) -> Result<()> {
    if let Some(t) = features.iter().position(|f| f.iter().any(|v| !v.is_finite())) {
        return Err(Error::data(at.clone().column(column).frame(t as i64), "not finite"));
    }
    if pooled {
        history.patches = features.iter().map(|f| norm.normalize(f)).collect();
    } else {
        for (row, feature) in history.obs.iter_mut().zip(features) {
            row.extend(norm.normalize(&feature));
        }
    }
    Ok(())
}

/// The image features of every frame of `frames` in the token column `column`: its mean patch
/// token, or with a pooler all its patch tokens (`P·F`); and the token width F.
fn frame_features(frames: &RecordBatch, column: &str, pooled: bool) -> Result<(Vec<Vec<f32>>, usize)> {
    let at = Location::default().episode(batch::episode_of(frames)?);
    let (tokens, patches, dim) = tensor_rows(frames, column).map_err(|e| e.in_column(&at, column, "image features"))?;
    let frame = |tokens: &[f32]| if pooled { tokens.to_vec() } else { mean_token(tokens, dim) };
    Ok((tokens.chunks(patches * dim).map(frame).collect(), dim))
}

/// One episode's batch as training data for `method`; `image` names the token column whose
/// features (its `pooler` says which) join each step (normalized by `norm.image`).
pub fn episode_from_batch(frames: &RecordBatch, method: &Method, norm: &Normalizers, image: Option<&ImageFeatures>) -> Result<PolicyEpisode> {
    let episode = batch::episode_of(frames)?;
    let loc = Location::default().episode(episode);
    let (obs, obs_dim) =
        batch::f32_vector_rows(frames, OBSERVATION_STATE).map_err(|e| e.in_column(&loc, OBSERVATION_STATE, "policy training needs observation.state"))?;
    let (actions, action_dim) = batch::f32_vector_rows(frames, ACTION).map_err(|e| e.in_column(&loc, ACTION, "policy training needs action"))?;
    for (column, values, dim) in [(OBSERVATION_STATE, &obs, obs_dim), (ACTION, &actions, action_dim)] {
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::data(loc.clone().column(column).frame((i / dim) as i64), "not finite"));
        }
    }
    let mut history = History { obs: rows(obs, obs_dim, &norm.obs), ..Default::default() };
    if let Some(image) = image {
        let image_norm = norm.image.as_ref().ok_or_else(|| Error::Internal("image features without their normalizer".into()))?;
        let pooled = image.pooler.is_some();
        append_image_features(&mut history, frame_features(frames, &image.tokens, pooled)?.0, image_norm, pooled, &loc, &image.tokens)?;
    }
    match method.memory() {
        Memory::Keyframes => {
            let memory = frames.column_by_name(EVENT_MEMORY).and_then(|c| c.as_list_opt::<i32>()).ok_or_else(|| {
                Error::schema(
                    loc.clone().column(EVENT_MEMORY),
                    "missing: keyframe policies need the Keyframe rule's event.memory (run `wksp events --rule keyframe` first)",
                )
            })?;
            for r in 0..frames.num_rows() {
                let kept: Vec<i64> = if memory.is_valid(r) { memory.value(r).as_primitive::<Int64Type>().values().to_vec() } else { Vec::new() };
                if let Some(&bad) = kept.iter().find(|&&f| f < 0 || f as usize > r) {
                    return Err(Error::data(loc.clone().column(EVENT_MEMORY).frame(r as i64), format!("remembers frame {bad}, which is not in the past")));
                }
                history.memory.push(kept);
            }
        }
        Memory::WorkspaceTokens => {
            let (tokens, dim) = batch::f32_vector_rows(frames, WORKSPACE_TOKEN)
                .map_err(|e| e.in_column(&loc, WORKSPACE_TOKEN, "wksp policies need workspace tokens (run `wksp encode` first)"))?;
            let token_norm = norm.token.as_ref().ok_or_else(|| Error::Internal("wksp normalizers without a token normalizer".into()))?;
            history.tokens = rows(tokens, dim, token_norm);
        }
        Memory::Observations => {}
    }
    Ok(PolicyEpisode { episode, history, actions: rows(actions, action_dim, &norm.action) })
}

/// The episodes of `dataset` as training data for `method`, and the normalizers used; `image`
/// (image features) gets its `tokenizer` from the dataset's provenance.
pub fn load_episodes(dataset: &Dataset, method: &Method, image: Option<&mut ImageFeatures>) -> Result<(Vec<PolicyEpisode>, Normalizers)> {
    let column = image.as_ref().map(|i| (i.tokens.clone(), i.pooler.is_some()));
    if let Some(image) = image {
        if let Some(tokenizer) = tokenizer_of(dataset, &image.tokens) {
            image.tokenizer = Some(tokenizer);
        }
        image.patches = dataset.info().features.get(&image.tokens).and_then(|f| f.shape.first()).map_or(0, |&p| p as usize);
    }
    let mut norm = normalizers(dataset, method)?;
    // One pass: image features are kept raw until their normalizer is known.
    let (mut out, mut features, mut dim) = (Vec::new(), Vec::new(), 1);
    for frames in dataset.read_episodes() {
        let frames = frames?;
        if let Some((column, pooled)) = &column {
            let (rows, width) = frame_features(&frames, column, *pooled)?;
            features.push(rows);
            dim = width;
        }
        out.push(episode_from_batch(&frames, method, &norm, None)?);
    }
    if let Some((column, pooled)) = &column {
        let image_norm = image_minmax(features.iter().flatten().flat_map(|f| f.chunks(dim)));
        for (episode, features) in out.iter_mut().zip(features) {
            append_image_features(&mut episode.history, features, &image_norm, *pooled, &Location::default().episode(episode.episode), column)?;
        }
        norm.image = Some(image_norm);
    }
    Ok((out, norm))
}

/// What a run reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyRunState {
    /// Steps done.
    pub step: u64,
    /// Metric rows, one per step.
    pub metrics: Vec<PolicyMetrics>,
    /// Fingerprint of the config and data the run was started with.
    pub fingerprint: String,
}

impl RunState for PolicyRunState {
    fn step(&self) -> u64 {
        self.step
    }
    fn fingerprint(&self) -> &str {
        &self.fingerprint
    }
}

/// One training step's metrics. In `state.json` a row is the array `[step, loss, lr]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "(u64, f64, f64)", into = "(u64, f64, f64)")]
pub struct PolicyMetrics {
    /// The step.
    pub step: u64,
    /// The diffusion loss.
    pub loss: f64,
    /// The learning rate.
    pub lr: f64,
}

impl From<(u64, f64, f64)> for PolicyMetrics {
    fn from((step, loss, lr): (u64, f64, f64)) -> Self {
        Self { step, loss, lr }
    }
}

impl From<PolicyMetrics> for (u64, f64, f64) {
    fn from(m: PolicyMetrics) -> Self {
        (m.step, m.loss, m.lr)
    }
}

impl MetricRow for PolicyMetrics {
    fn fields() -> Vec<Field> {
        vec![Field::new("step", DataType::Int64, false), Field::new("loss", DataType::Float32, false), Field::new("lr", DataType::Float64, false)]
    }
    fn columns(rows: &[Self]) -> Vec<ArrayRef> {
        vec![
            Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.step as i64))),
            Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.loss as f32))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.lr))),
        ]
    }
}

/// A policy in memory: network, schedule, conditioning and normalizers.
pub struct TrainedPolicy {
    /// The diffusion policy.
    pub policy: DiffusionPolicy,
    /// Its weights.
    pub vars: VarMap,
    /// The resolved run configuration.
    pub run: PolicyRunConfig,
    /// The image pooler of a baseline trained with one (keys `image_pooler.*`).
    pub pooler: Option<AttentionPooler>,
}

impl TrainedPolicy {
    /// A freshly initialized policy (seeded).
    pub fn new(run: PolicyRunConfig) -> Result<Self> {
        let vars = VarMap::new();
        let vb = SeededVarMap::builder(&vars, run.training.seed, &Device::Cpu);
        let config = &run.training.policy;
        let unet = ConditionalUnet1d::new(&config.unet, vb.clone()).map_err(model_err)?;
        let pooler = match (run.conditioning.image_pooler, &run.normalizers.image) {
            (Some(p), Some(image)) => Some(AttentionPooler::new(image.min.len(), p.dim, p.heads, vb.pp("image_pooler")).map_err(model_err)?),
            (Some(_), None) => return Err(Error::Internal("an image pooler without the image normalizer".into())),
            (None, _) => None,
        };
        let scheduler = NoiseScheduler::new(config.scheduler.clone())?;
        Ok(Self { policy: DiffusionPolicy { unet, scheduler, config: config.clone() }, vars, run, pooler })
    }

    /// Appends the whole condition at step `t` of `history`: the method's part, then (with an
    /// image pooler) the pooled frames it observes.
    pub fn condition(&self, history: &History, t: usize, out: &mut Vec<f32>) -> Result<()> {
        let conditioning = &self.run.conditioning;
        conditioning.condition(history, t, out);
        let mut steps = Vec::new();
        conditioning.pooled_steps(history, t, &mut steps);
        if steps.is_empty() {
            return Ok(());
        }
        let frame = |s: usize| history.patches.get(s).map(Vec::as_slice).ok_or_else(|| Error::Internal(format!("no patch tokens of step {s} to pool")));
        let frames: Vec<Option<&[f32]>> = steps.iter().map(|s| s.map(frame).transpose()).collect::<Result<_>>()?;
        let pooled = self.pool_frames(&frames, 1).and_then(|p| p.flatten_all()?.to_vec1::<f32>()).map_err(model_err)?;
        out.extend(pooled);
        Ok(())
    }

    /// The pooled features `[rows, slots·D]` of `frames` (`rows·slots` of them, row by row,
    /// each `P·F` normalized patch values; `None`, an empty slot, gives zeros), differentiable
    /// in the pooler's weights.
    pub fn pool_frames(&self, frames: &[Option<&[f32]>], rows: usize) -> candle_core::Result<Tensor> {
        let pooler = self.pooler.as_ref().ok_or_else(|| candle_core::Error::Msg("the policy has no image pooler".into()))?;
        let f = self.run.normalizers.image.as_ref().map_or(1, |m| m.min.len());
        let size = frames.iter().flatten().next().map_or(f, |x| x.len());
        if let Some(bad) = frames.iter().flatten().find(|x| x.len() != size || x.is_empty() || !x.len().is_multiple_of(f)) {
            candle_core::bail!("pooled frames of {} and {} values, in patches of {f}", bad.len(), size);
        }
        let (mut data, mut present) = (Vec::with_capacity(frames.len() * size), Vec::with_capacity(frames.len()));
        for frame in frames {
            match frame {
                Some(x) => data.extend_from_slice(x),
                None => data.resize(data.len() + size, 0.0),
            }
            present.push(if frame.is_some() { 1f32 } else { 0.0 });
        }
        let n = frames.len();
        let x = Tensor::from_vec(data, (n, size / f, f), &Device::Cpu)?;
        let pooled = pooler.forward(&x)?.broadcast_mul(&Tensor::from_vec(present, (n, 1), &Device::Cpu)?)?;
        let d = pooled.dim(1)?;
        pooled.reshape((rows, n / rows.max(1) * d))
    }

    /// What this policy's image pooler makes of each frame of one episode's `frames` (its
    /// token column, normalized as in training): `[T * D]` row-major and D, the pooled width.
    /// The baselines' view of the camera, for contrast with workspace tokens.
    pub fn pooled_observations(&self, frames: &RecordBatch) -> Result<(Vec<f32>, usize)> {
        let (Some(image), Some(norm)) = (&self.run.training.image, &self.run.normalizers.image) else {
            return Err(Error::Config("the policy has no image features to pool (trained without --image-features)".into()));
        };
        if self.pooler.is_none() {
            return Err(Error::Config(format!("the policy sees {} as each frame's mean token, without a pooler (--image-pooler)", image.tokens)));
        }
        let at = Location::default().episode(batch::episode_of(frames)?);
        let (features, _) = frame_features(frames, &image.tokens, true)?;
        let normalized: Vec<Vec<f32>> = features.iter().map(|f| norm.normalize(f)).collect();
        let mut rows = Vec::new();
        for chunk in normalized.chunks(64) {
            let frames: Vec<Option<&[f32]>> = chunk.iter().map(|f| Some(f.as_slice())).collect();
            let pooled =
                self.pool_frames(&frames, frames.len()).and_then(|p| p.flatten_all()?.to_vec1::<f32>()).map_err(|e| Error::data(at.clone(), e.to_string()))?;
            rows.extend(pooled);
        }
        let width = rows.len() / normalized.len().max(1);
        Ok((rows, width))
    }

    /// Loads `config.json` and the EMA weights `model.safetensors` of a run directory.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join("config.json");
        let run: PolicyRunConfig = read_json(&path)?;
        // An edited or damaged config is refused here, not by an underflow mid-rollout.
        let invalid = |m: String| Error::data(Location::file(&path), m);
        run.training.policy.validate().map_err(invalid)?;
        run.conditioning.validate().map_err(invalid)?;
        run.normalizers.validate(&run.conditioning, run.training.policy.unet.action_dim).map_err(invalid)?;
        let mut policy = Self::new(run)?;
        let weights = dir.join("model.safetensors");
        if !weights.exists() {
            return Err(Error::data(Location::file(&weights), "missing: the policy run has not finished (rerun `wksp train-policy` to resume it)"));
        }
        policy.vars.load(&weights).map_err(|e| Error::model(&weights, e))?;
        Ok(policy)
    }

    /// Action chunks (denormalized) for a batch of condition vectors, `cond` holding `B`
    /// rows of the condition width; all noise from `seed`.
    pub fn act(&self, cond: &[f32], seed: u64) -> Result<Vec<Vec<Vec<f32>>>> {
        self.act_with(cond, |policy, cond| policy.sample(cond, seed))
    }

    /// As [`Self::act`], row `i`'s noise from `seeds[i]` alone (closed loop: a rollout's
    /// chunks do not depend on which rollouts replan beside it).
    pub fn act_rows(&self, cond: &[f32], seeds: &[u64]) -> Result<Vec<Vec<Vec<f32>>>> {
        self.act_with(cond, |policy, cond| policy.sample_rows(cond, seeds))
    }

    fn act_with(&self, cond: &[f32], sample: impl Fn(&DiffusionPolicy, &Tensor) -> candle_core::Result<Tensor>) -> Result<Vec<Vec<Vec<f32>>>> {
        let g = self.run.conditioning.cond_dim();
        let b = cond.len() / g.max(1);
        let run = || -> candle_core::Result<Vec<Vec<Vec<f32>>>> {
            let cond = Tensor::from_slice(cond, (b, g), &Device::Cpu)?;
            sample(&self.policy, &cond)?.to_vec3::<f32>()
        };
        let sampled = run().map_err(model_err)?;
        Ok(sampled.into_iter().map(|chunk| chunk.into_iter().map(|a| self.run.normalizers.action.denormalize(&a)).collect()).collect())
    }
}

/// Writes a run directory of the EMA weights `averaged` at `path` (`config.json`,
/// `model.safetensors`), atomically: filled beside it, then renamed into place.
fn write_snapshot(path: &Path, run: &PolicyRunConfig, averaged: &HashMap<String, Tensor>) -> Result<()> {
    let io = |p: &Path, e| Error::io(p, e);
    let next = path.with_extension("next");
    if next.exists() {
        std::fs::remove_dir_all(&next).map_err(|e| io(&next, e))?;
    }
    std::fs::create_dir_all(&next).map_err(|e| io(&next, e))?;
    write_json(&next.join("config.json"), run)?;
    save_tensors(averaged, &next.join("model.safetensors"))?;
    if path.exists() {
        std::fs::remove_dir_all(path).map_err(|e| io(path, e))?;
    }
    std::fs::rename(&next, path).map_err(|e| io(&next, e))
}

/// The condition (the method's part) and action window of frame `t` of `episode`, appended to
/// `cond` and `actions`.
pub fn window(conditioning: &Conditioning, config: &DiffusionPolicyConfig, episode: &PolicyEpisode, t: usize, cond: &mut Vec<f32>, actions: &mut Vec<f32>) {
    conditioning.condition(&episode.history, t, cond);
    let last = episode.actions.len() - 1;
    for k in 0..config.pred_horizon {
        let i = (t + k).saturating_sub(config.obs_horizon - 1).min(last);
        actions.extend_from_slice(&episode.actions[i]);
    }
}

/// Trains on `episodes` (normalized with `normalizers`) into `dir`, resuming an interrupted run
/// of the same config and data. `progress(step, max_steps, loss)` is called after every step;
/// when it returns false the run stops there, as if interrupted.
pub fn train_policy(
    episodes: &[PolicyEpisode],
    normalizers: &Normalizers,
    config: &PolicyTrainingConfig,
    dir: &Path,
    progress: impl FnMut(u64, u64, f64) -> bool,
) -> Result<PolicyRunState> {
    let first = episodes.first().ok_or_else(|| Error::Config("policy training: the dataset has no episodes".into()))?;
    let (obs_dim, action_dim) = (first.history.obs[0].len(), first.actions[0].len());
    let token_dim = first.history.tokens.first().map_or(0, Vec::len);
    if let Some(e) = episodes.iter().find(|e| e.history.is_empty() || e.history.obs[0].len() != obs_dim || e.actions[0].len() != action_dim) {
        return Err(Error::data(Location::default().episode(e.episode), "episodes must be non-empty and share observation and action widths"));
    }
    // One trainer per run directory: a second one fails at once instead of mixing checkpoints.
    let _lock = crate::core::lock::DirLock::acquire(dir, "training run")?;
    crate::models::optim::check_training("policy training", config.lr, config.grad_clip, config.batch_size, ("checkpoint_every", config.checkpoint_every))
        .map_err(Error::Config)?;
    if !config.snapshot_every.is_multiple_of(config.checkpoint_every) {
        return Err(Error::Config(format!(
            "policy training: snapshot_every ({}) must be a multiple of checkpoint_every ({})",
            config.snapshot_every, config.checkpoint_every
        )));
    }
    if config.image.is_some() && config.method.memory() == Memory::WorkspaceTokens {
        return Err(Error::Config("wksp policies see frames through their workspace tokens; image features are for the baselines".into()));
    }
    let image_pooler = config.image.as_ref().and_then(|i| i.pooler);
    if image_pooler.is_some()
        && let Some(e) = episodes.iter().find(|e| e.history.patches.len() != e.history.len())
    {
        return Err(Error::data(
            Location::default().episode(e.episode),
            "the image pooler needs every step's patch tokens (load the episodes with the pooler set)",
        ));
    }
    let conditioning = Conditioning {
        method: config.method.clone(),
        obs_horizon: config.policy.obs_horizon,
        obs_dim,
        proprio_dims: config.proprio_dims,
        token_dim,
        image_pooler,
    };
    conditioning.validate().map_err(|m| Error::Config(format!("{}: {m}", config.method.name())))?;
    let mut config = config.clone();
    config.policy.unet.action_dim = action_dim;
    config.policy.unet.global_cond_dim = conditioning.cond_dim();
    config.policy.validate().map_err(|m| Error::Config(format!("policy: {m}")))?;
    let run = PolicyRunConfig { training: config.clone(), conditioning: conditioning.clone(), normalizers: normalizers.clone() };
    let model = TrainedPolicy::new(run.clone())?;

    // The data by content: relabeled events or rebuilt tokens of the same lengths are a new run.
    let mut content = crate::dataset::ContentHash::default();
    for e in episodes {
        content.update(&e.episode.to_le_bytes());
        e.actions.iter().chain(&e.history.obs).chain(&e.history.tokens).chain(&e.history.patches).for_each(|row| content.floats(row));
        e.history.memory.iter().for_each(|m| content.update(&m.iter().flat_map(|f| f.to_le_bytes()).collect::<Vec<u8>>()));
    }
    let data_id = content.hex();
    let identity = PolicyRunConfig { training: PolicyTrainingConfig { snapshot_every: 0, ..run.training.clone() }, ..run.clone() };
    let fingerprint = crate::dataset::fingerprint(&[&serde_json::to_string(&identity).unwrap_or_default(), &data_id]);
    let (named, sorted) = named_vars(&model.vars)?;
    let vars: Vec<Var> = sorted.iter().map(|(_, v)| v.clone()).collect();
    let optimizer = AdamW::new(named, config.optimizer).map_err(model_err)?;
    let ema = Ema::new(&vars, config.ema).map_err(model_err)?;
    let mut learner = (optimizer, ema);
    let fresh = || PolicyRunState { step: 0, metrics: Vec::new(), fingerprint: fingerprint.clone() };
    let (mut state, last) = training::start(dir, &model.vars, &mut learner.0, &fingerprint, fresh)?;
    if let Some(last) = last {
        let path = last.join("ema.safetensors");
        let saved = candle_core::safetensors::load(&path, &Device::Cpu).map_err(|e| Error::model(&path, e))?;
        let averaged = sorted
            .iter()
            .map(|(n, _)| saved.get(n).cloned().ok_or_else(|| Error::data(Location::file(&path), format!("lacks {n}"))))
            .collect::<Result<Vec<_>>>()?;
        learner.1.restore(averaged, state.step).map_err(model_err)?;
    }
    write_json(&dir.join("config.json"), &run)?;
    // Every frame of every episode is a window start, drawn uniformly.
    let starts: Vec<(usize, usize)> = episodes.iter().enumerate().flat_map(|(e, ep)| (0..ep.actions.len()).map(move |t| (e, t))).collect();
    let schedule = WarmupCosine { base: config.lr, warmup: config.warmup_steps, total: config.max_steps };
    let (g, h) = (conditioning.cond_dim(), config.policy.pred_horizon);
    let own = g - conditioning.pooled_dim(); // the method's part of each condition
    let averaged = |ema: &Ema| -> HashMap<String, Tensor> { sorted.iter().map(|(n, _)| n.clone()).zip(ema.averaged()).collect() };
    let step = |state: &mut PolicyRunState, (optimizer, ema): &mut (AdamW, Ema)| -> Result<f64> {
        let step = state.step;
        let mut rng = ChaCha8Rng::seed_from_u64(mix(config.seed, step, 11));
        let (mut cond, mut actions) = (Vec::with_capacity(config.batch_size * own), Vec::with_capacity(config.batch_size * h * action_dim));
        let (mut steps, mut frames) = (Vec::new(), Vec::new());
        for _ in 0..config.batch_size {
            let (e, t) = starts[rng.random_range(0..starts.len())];
            window(&conditioning, &config.policy, &episodes[e], t, &mut cond, &mut actions);
            steps.clear();
            conditioning.pooled_steps(&episodes[e].history, t, &mut steps);
            frames.extend(steps.iter().map(|s| s.map(|s| episodes[e].history.patches[s].as_slice())));
        }
        let b = config.batch_size;
        let loss = (|| -> candle_core::Result<(f64, candle_core::backprop::GradStore)> {
            let cond = Tensor::from_vec(cond, (b, own), &Device::Cpu)?;
            // The pooled frames, with gradients to the pooler: it trains with the policy.
            let cond = if frames.is_empty() { cond } else { Tensor::cat(&[cond, model.pool_frames(&frames, b)?], 1)? };
            let actions = Tensor::from_vec(actions, (b, h, action_dim), &Device::Cpu)?;
            let loss = model.policy.loss(&actions, &cond, rng.random())?;
            let mut grads = loss.backward()?;
            clip_grad_norm(&mut grads, &vars, config.grad_clip)?;
            Ok((f64::from(loss.to_scalar::<f32>()?), grads))
        })();
        let (loss, grads) = loss.map_err(model_err)?;
        let loss = crate::models::optim::finite_loss("policy training", step, loss).map_err(|m| Error::data(Location::file(dir), m))?;
        let lr = schedule.lr(step);
        optimizer.step(&grads, lr).map_err(model_err)?;
        ema.update().map_err(model_err)?;
        state.step += 1;
        state.metrics.push(PolicyMetrics { step: state.step, loss, lr });
        Ok(loss)
    };
    // The run's model is the average of the weights, written at the last step.
    let checkpoint = |state: &mut PolicyRunState, (optimizer, ema): &mut (AdamW, Ema)| -> Result<()> {
        let averaged = averaged(ema);
        // Before the checkpoint: a run killed in between redoes these steps and this snapshot.
        if config.snapshot_every > 0 && state.step.is_multiple_of(config.snapshot_every) {
            write_snapshot(&dir.join("snapshots").join(format!("step-{}", state.step)), &run, &averaged)?;
        }
        commit_checkpoint(dir, |last| {
            save_vars(&model.vars, &last.join("model.safetensors"))?;
            save_tensors(&averaged, &last.join("ema.safetensors"))?;
            save_optimizer(optimizer, &last.join("optimizer.safetensors"))?;
            write_json(&last.join("state.json"), &state)
        })?;
        write_metrics(&dir.join("metrics.parquet"), &state.metrics)?;
        if state.step == config.max_steps {
            save_tensors(&averaged, &dir.join("model.safetensors"))?;
        }
        Ok(())
    };
    let when = Checkpoints { every: config.checkpoint_every, max_steps: config.max_steps, on_stop: true };
    run_steps(&mut state, &mut learner, when, step, checkpoint, progress)?;
    // A run killed between its last checkpoint and the final model resumes here at max_steps.
    if state.step == config.max_steps && !dir.join("model.safetensors").exists() {
        save_tensors(&averaged(&learner.1), &dir.join("model.safetensors"))?;
    }
    Ok(state)
}
