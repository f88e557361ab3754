//! Trains the workspace encoder and set decoder on salient sets (paper section 3.1, appendix
//! B.2): AdamW, linear warmup and cosine decay, gradient clipping, an 80/20 episode split, the
//! best validation checkpoint kept, and a resumable run directory.
//!
//! # Input
//! A dataset with `observation.state` and the salient-set columns (`salient.step`); the proprio
//! token is the first `proprio_dims` components of `observation.state`. State tasks
//! (`input.tokens` none): the encoder observes `observation.state` and a salient element is the
//! observation of its source step. Image tasks (`input.tokens`, e.g. `tokens.global`, from
//! `wksp tokenize`): the encoder observes that step's patch tokens `[patches, dim]` through its
//! pooler, and a salient element (`salient.step`, `salient.patch`, `salient.point`) is
//! reconstructed as `input.supervision` says: the token of its patch on its source frame (the
//! paper's method), its labeled point, or its source frame's mean token (the ablation of the
//! paper's table "Success vs. Supervision").
//!
//! Episodes may differ in length: a batch is padded to its longest episode at the end, where
//! the causal encoder cannot see the padding, and padded steps take no part in the loss.
//!
//! # Run directory
//! ```text
//! RUN/config.json            the training config (model sizes resolved for the data)
//! RUN/model.safetensors      the best-validation weights (keys: VarBuilder paths)
//! RUN/metrics.parquet        step, split, loss, feature, active, lr
//! RUN/last/                  model, optimizer moments and state.json, to resume the run
//! ```
//! Randomness (batches, slots z) is drawn from (seed, step), so a resumed run continues exactly
//! as an uninterrupted one. Dropout, whose candle kernel draws from a global RNG, is off in the
//! presets for that reason.

use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Int64Type};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::model::WorkspaceModel;
use super::spill::{Observations, SpillFile};
use crate::core::batch;
use crate::core::error::{Error, Location, Result};
use crate::core::schema::OBSERVATION_STATE;
use crate::dataset::Dataset;
use crate::dataset::writer::write_json;
use crate::learn::run_dir::{commit_checkpoint, save_optimizer, save_vars};
use crate::learn::training::{self, Checkpoints, MetricRow, RunState, model_err, named_vars, run_steps, write_metrics};
use crate::models::optim::{AdamW, AdamWConfig, WarmupCosine, clip_grad_norm};
use crate::models::seeded_init::normals;
use crate::models::workspace::{ObservationInput, SetLossConfig, WorkspaceEncoder, WorkspaceModelConfig, set_loss};
use crate::stages::label::mix;
use crate::stages::salient::{SALIENT_PATCH, SALIENT_POINT, SALIENT_STEP};
use crate::stages::tokenize::{TokenizeConfig, tensor_rows, tokenizer_of};
use crate::vision::patch::SupervisionTarget;

/// What the encoder observes and what its decoder reconstructs.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderInput {
    /// Image tasks: the patch-token column the encoder observes (`tokens.global`); none for
    /// state tasks, which observe `observation.state`.
    pub tokens: Option<String>,
    /// Image tasks: what the decoder reconstructs of a salient member.
    pub supervision: SupervisionTarget,
    /// Image tasks: the tokenize stage that made `tokens`, read from the dataset's provenance
    /// by [`load_episodes`] where it names one, so that a rollout makes the same tokens from its
    /// camera frames.
    pub tokenizer: Option<TokenizeConfig>,
}

/// Encoder training parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderTrainingConfig {
    /// Model sizes (observation and feature widths are set from the data).
    pub model: WorkspaceModelConfig,
    /// Loss weights and matching costs.
    pub loss: SetLossConfig,
    /// Optimizer.
    pub optimizer: AdamWConfig,
    /// Peak learning rate.
    pub lr: f64,
    /// Warmup steps.
    pub warmup_steps: u64,
    /// Training steps.
    pub max_steps: u64,
    /// Episodes per batch.
    pub batch_size: usize,
    /// Global gradient-norm bound.
    pub grad_clip: f64,
    /// Fraction of episodes held out for validation.
    pub val_fraction: f64,
    /// Validate (and checkpoint) every this many steps.
    pub eval_every: u64,
    /// Proprio token input: the first k components of `observation.state`.
    pub proprio_dims: usize,
    /// Seed of the split, the batches and the slots.
    pub seed: u64,
    /// The observation column and the supervision target (state tasks by default).
    #[serde(default)]
    pub input: EncoderInput,
}

impl EncoderTrainingConfig {
    /// A named preset: `test` (seconds), `quick` (minutes on 2 cores) or `paper` (the paper's
    /// CubeDrop column, for a GPU).
    pub fn preset(name: &str) -> Result<Self> {
        let small = WorkspaceModelConfig::state(1, 2);
        let base = Self {
            model: small.clone(),
            loss: SetLossConfig::default(),
            optimizer: AdamWConfig::default(),
            lr: 1e-3,
            warmup_steps: 20,
            max_steps: 300,
            batch_size: 16,
            grad_clip: 1.0,
            val_fraction: 0.2,
            eval_every: 50,
            proprio_dims: 2,
            seed: 0,
            input: EncoderInput::default(),
        };
        Ok(match name {
            "test" => Self {
                model: WorkspaceModelConfig { hidden: 32, trunk_hidden: 32, slots: 2, ..small },
                max_steps: 250,
                warmup_steps: 10,
                eval_every: 50,
                ..base
            },
            "quick" => Self { max_steps: 600, eval_every: 100, batch_size: 32, ..base },
            "paper" => Self {
                model: WorkspaceModelConfig {
                    hidden: 768,
                    layers: 2,
                    heads: 4,
                    mlp_ratio: 2.0,
                    dropout: 0.0,
                    slots: 8,
                    decoder_layers: 2,
                    decoder_heads: 4,
                    trunk_hidden: 768,
                    trunk_layers: 2,
                    ..small
                },
                loss: SetLossConfig { feature_weight: 1.0, existence_weight: 1.0, feature_cost: 0.5, existence_cost: 1.0 },
                lr: 1e-4,
                warmup_steps: 250,
                max_steps: 5000,
                batch_size: 32,
                eval_every: 250,
                ..base
            },
            other => return Err(Error::Config(format!("unknown encoder preset '{other}' (test, quick, paper)"))),
        })
    }
}

/// One episode, ready to batch.
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderEpisode {
    /// Episode index.
    pub episode: i64,
    /// What the encoder observes: `observation.state` rows `[T, F]`, or patch tokens
    /// `[T, patches, dim]`, row-major (spilled to a file by [`load_episodes`]).
    pub obs: Observations,
    /// The shape of one step of `obs`.
    pub observation: ObservationInput,
    /// `observation.state` rows, `[T, S]` (the proprio input is its first components).
    pub state: Vec<f32>,
    /// Width S.
    pub state_dim: usize,
    /// Salient set per step: its elements' features.
    pub targets: Vec<Vec<Vec<f32>>>,
}

/// Numbers per step of an observation.
fn step_width(observation: ObservationInput) -> usize {
    match observation {
        ObservationInput::State { dim } => dim,
        ObservationInput::Patches { patches, dim } => patches * dim,
    }
}

impl EncoderEpisode {
    /// Steps T.
    pub fn len(&self) -> usize {
        self.obs.len() / step_width(self.observation).max(1)
    }
    /// Whether the episode has no steps.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The episodes of a dataset with salient sets, read as `input` says; for image tasks
/// `input.tokenizer` is set from the dataset's provenance where it names the tokenize stage.
pub fn load_episodes(dataset: &Dataset, input: &mut EncoderInput) -> Result<Vec<EncoderEpisode>> {
    if let Some(tokenizer) = input.tokens.as_deref().and_then(|tokens| tokenizer_of(dataset, tokens)) {
        input.tokenizer = Some(tokenizer);
    }
    // Image episodes' patch tokens go to disk as each is read: memory holds one at a time.
    let mut spill = if input.tokens.is_some() { Some(SpillFile::new()?) } else { None };
    let mut out = Vec::new();
    for frames in dataset.read_episodes() {
        let mut episode = episode_from_batch(&frames?, input)?;
        if let Some(file) = &mut spill {
            file.take_observations(&mut episode)?;
        }
        out.push(episode);
    }
    Ok(out)
}

/// What the encoder observes in one episode's frames (`observation.state` and, for image tasks,
/// the token column), with no salient sets (`targets` empty).
pub fn observations(frames: &RecordBatch, input: &EncoderInput) -> Result<EncoderEpisode> {
    let episode = batch::episode_of(frames)?;
    let loc = Location::default().episode(episode);
    let (state, state_dim) =
        batch::f32_vector_rows(frames, OBSERVATION_STATE).map_err(|e| e.in_column(&loc, OBSERVATION_STATE, "the encoder needs observation.state"))?;
    let (obs, observation) = match &input.tokens {
        None => (state.clone(), ObservationInput::State { dim: state_dim }),
        Some(column) => {
            let (tokens, patches, dim) = tensor_rows(frames, column).map_err(|e| e.in_column(&loc, column, "the encoder's observation"))?;
            (tokens, ObservationInput::Patches { patches, dim })
        }
    };
    let column = input.tokens.as_deref().unwrap_or(OBSERVATION_STATE);
    if let Some(i) = obs.iter().position(|v| !v.is_finite()) {
        return Err(Error::data(loc.column(column).frame((i / step_width(observation)) as i64), "not finite"));
    }
    Ok(EncoderEpisode { episode, obs: obs.into(), observation, state, state_dim, targets: Vec::new() })
}

/// One episode's batch (with `observation.state`, the salient-set columns and, for image tasks,
/// the token column) as training data.
pub fn episode_from_batch(frames: &RecordBatch, input: &EncoderInput) -> Result<EncoderEpisode> {
    let mut episode = observations(frames, input)?;
    let observation = episode.observation;
    let loc = Location::default().episode(episode.episode);
    let list = |column: &str| {
        frames
            .column_by_name(column)
            .and_then(|c| c.as_list_opt::<i32>())
            .ok_or_else(|| Error::schema(loc.clone().column(column), "missing: run `wksp salient` first"))
    };
    let steps = list(SALIENT_STEP)?;
    // Image tasks: each member's patch and labeled point.
    let image = match input.tokens {
        Some(_) => {
            let hint = "image salient sets (from `wksp salient` after `wksp point`)";
            let patches = frames
                .column_by_name(SALIENT_PATCH)
                .and_then(|c| c.as_list_opt::<i32>())
                .ok_or_else(|| Error::schema(loc.clone().column(SALIENT_PATCH), format!("missing: an encoder on patch tokens needs {hint}")))?;
            Some((patches, batch::points_rows(frames, SALIENT_POINT).map_err(|e| e.in_column(&loc, SALIENT_POINT, hint))?))
        }
        None => None,
    };
    let width = step_width(observation);
    let obs = episode.obs.values()?;
    let mut targets = Vec::with_capacity(frames.num_rows());
    for r in 0..frames.num_rows() {
        let at = loc.clone().column(SALIENT_STEP).frame(r as i64);
        let members = steps.value(r);
        let members = members.as_primitive::<Int64Type>();
        let mut set = Vec::with_capacity(members.len());
        for (k, &s) in members.values().iter().enumerate() {
            let s = usize::try_from(s)
                .ok()
                .filter(|&s| s < frames.num_rows())
                .ok_or_else(|| Error::data(at.clone(), format!("salient member at step {s} is outside the episode")))?;
            let source = &obs[s * width..(s + 1) * width];
            set.push(match (&image, observation) {
                (None, _) => source.to_vec(),
                (Some((patch_lists, points)), ObservationInput::Patches { dim, .. }) => {
                    let patch_list = patch_lists.value(r);
                    let patch_list = patch_list.as_primitive::<arrow::datatypes::Int32Type>();
                    let point = points[r].as_ref().and_then(|p| p.get(k).copied());
                    let (Some(patch), Some(point)) = (patch_list.is_valid(k).then(|| patch_list.value(k)).and_then(|p| usize::try_from(p).ok()), point) else {
                        return Err(Error::data(
                            loc.clone().column(SALIENT_PATCH).frame(r as i64),
                            format!("member {k} has no patch and point: these are state salient sets (run `wksp point` before `wksp salient`)"),
                        ));
                    };
                    input
                        .supervision
                        .target(source, dim, patch, point)
                        .map_err(|e| Error::data(loc.clone().column(SALIENT_PATCH).frame(r as i64), e.to_string()))?
                }
                (Some(_), ObservationInput::State { .. }) => return Err(Error::Internal("image input without patch tokens".into())),
            });
        }
        targets.push(set);
    }
    drop(obs);
    episode.targets = targets;
    Ok(episode)
}

/// What a run reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderRunState {
    /// Steps done.
    pub step: u64,
    /// Best validation loss so far, and its step.
    pub best_val: Option<(f64, u64)>,
    /// Metric rows, in order.
    pub metrics: Vec<EncoderMetrics>,
    /// Fingerprint of the config and data the run was started with.
    pub fingerprint: String,
}

impl RunState for EncoderRunState {
    fn step(&self) -> u64 {
        self.step
    }
    fn fingerprint(&self) -> &str {
        &self.fingerprint
    }
}

/// One row of the encoder's metrics: a training step, or a validation pass after it. In
/// `state.json` a row is the array `[step, split, loss, feature, active, lr]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(from = "(u64, String, f64, f64, f64, f64)", into = "(u64, String, f64, f64, f64, f64)")]
pub struct EncoderMetrics {
    /// The step it follows.
    pub step: u64,
    /// `train` or `val`.
    pub split: String,
    /// The set loss.
    pub loss: f64,
    /// Its feature (reconstruction) part.
    pub feature: f64,
    /// Its existence part.
    pub active: f64,
    /// The learning rate of the step.
    pub lr: f64,
}

impl From<(u64, String, f64, f64, f64, f64)> for EncoderMetrics {
    fn from((step, split, loss, feature, active, lr): (u64, String, f64, f64, f64, f64)) -> Self {
        Self { step, split, loss, feature, active, lr }
    }
}

impl From<EncoderMetrics> for (u64, String, f64, f64, f64, f64) {
    fn from(m: EncoderMetrics) -> Self {
        (m.step, m.split, m.loss, m.feature, m.active, m.lr)
    }
}

impl MetricRow for EncoderMetrics {
    fn fields() -> Vec<Field> {
        vec![
            Field::new("step", DataType::Int64, false),
            Field::new("split", DataType::Utf8, false),
            Field::new("loss", DataType::Float32, false),
            Field::new("feature", DataType::Float32, false),
            Field::new("active", DataType::Float32, false),
            Field::new("lr", DataType::Float64, false),
        ]
    }
    fn columns(rows: &[Self]) -> Vec<ArrayRef> {
        vec![
            Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.step as i64))),
            Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.split.as_str()))),
            Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.loss as f32))),
            Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.feature as f32))),
            Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.active as f32))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.lr))),
        ]
    }
}

impl WorkspaceModel {
    /// The workspace tokens w_t `[T, D]` of one episode, in one causal pass (slots z, when
    /// drawn, from (`seed`, episode)).
    pub fn workspace_tokens(&self, episode: &EncoderEpisode, proprio_dims: usize, seed: u64) -> Result<Tensor> {
        let run = || -> candle_core::Result<Tensor> {
            let batch = self.episode_batch(episode, proprio_dims, seed)?;
            self.encoder.forward(&batch.obs, &batch.proprio, &batch.z, false)?.squeeze(0)
        };
        run().map_err(model_err)
    }

    /// One episode as the encoder's input, its slots (when drawn) from (`seed`, episode).
    fn episode_batch(&self, episode: &EncoderEpisode, proprio_dims: usize, seed: u64) -> candle_core::Result<EncoderBatch> {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, episode.episode as u64, 3));
        EncoderBatch::new(&[episode], proprio_dims, &self.encoder, &mut rng)
    }

    /// Per layer, how each step's workspace token attends over the episode's steps: row t is
    /// the attention of step t's slot token (whose output is w_t) on each step k <= t, its
    /// three tokens summed, averaged over heads; `[T * T]` row-major, each row summing to 1.
    /// The slots are drawn as [`WorkspaceModel::workspace_tokens`] draws them.
    pub fn step_attention(&self, episode: &EncoderEpisode, proprio_dims: usize, seed: u64) -> Result<Vec<Vec<f32>>> {
        let run = || -> candle_core::Result<Vec<Vec<f32>>> {
            let batch = self.episode_batch(episode, proprio_dims, seed)?;
            let t = episode.len();
            let mut layers = Vec::new();
            for weights in self.encoder.attention(&batch.obs, &batch.proprio, &batch.z)? {
                // [1, H, 3T, 3T] -> the slot tokens' rows, mean over heads, keys summed per step.
                let (_, heads, n, _) = weights.dims4()?;
                let slots = weights.squeeze(0)?.reshape((heads, t, 3, n))?.narrow(2, 2, 1)?.squeeze(2)?;
                let per_step = slots.reshape((heads, t, t, 3))?.sum(3)?.mean(0)?;
                layers.push(per_step.flatten_all()?.to_vec1::<f32>()?);
            }
            Ok(layers)
        };
        run().map_err(model_err)
    }
}

/// A batch of episodes padded at the end to the longest, T steps.
struct EncoderBatch {
    /// `[B, T, F]` (state) or `[B, T, patches, dim]` (patch tokens).
    obs: Tensor,
    /// `[B, T, proprio_dims]`.
    proprio: Tensor,
    /// Slots `[B, T, hidden]`.
    z: Tensor,
    /// Row `b * T + t` of every real (not padded) step, in order.
    steps: Tensor,
    /// The salient set of every real step, in the order of `steps`.
    targets: Vec<Vec<Vec<f32>>>,
}

impl EncoderBatch {
    fn new(episodes: &[&EncoderEpisode], proprio_dims: usize, encoder: &WorkspaceEncoder, rng: &mut ChaCha8Rng) -> candle_core::Result<Self> {
        let (b, t) = (episodes.len(), episodes.iter().map(|e| e.len()).max().unwrap_or(0));
        let observation = episodes[0].observation;
        let width = step_width(observation);
        let (mut obs, mut proprio, mut steps) = (vec![0f32; b * t * width], vec![0f32; b * t * proprio_dims], Vec::new());
        for (i, e) in episodes.iter().enumerate() {
            e.obs.read_into(&mut obs[i * t * width..][..e.obs.len()]).map_err(candle_core::Error::wrap)?;
            for s in 0..e.len() {
                proprio[(i * t + s) * proprio_dims..][..proprio_dims].copy_from_slice(&e.state[s * e.state_dim..][..proprio_dims]);
                steps.push((i * t + s) as u32);
            }
        }
        let obs = match observation {
            ObservationInput::State { dim } => Tensor::from_vec(obs, (b, t, dim), &Device::Cpu)?,
            ObservationInput::Patches { patches, dim } => Tensor::from_vec(obs, (b, t, patches, dim), &Device::Cpu)?,
        };
        Ok(Self {
            obs,
            proprio: Tensor::from_vec(proprio, (b, t, proprio_dims), &Device::Cpu)?,
            z: encoder.slot_inputs(b, t, |n| normals(rng, n))?,
            steps: Tensor::from_vec(steps, episodes.iter().map(|e| e.len()).sum::<usize>(), &Device::Cpu)?,
            targets: episodes.iter().flat_map(|e| e.targets.iter().cloned()).collect(),
        })
    }

    /// The decoder's output `(features [N, m, F], logits [N, m])` for the N real steps.
    fn decode(&self, model: &WorkspaceModel, train: bool) -> candle_core::Result<(Tensor, Tensor)> {
        let w = model.encoder.forward(&self.obs, &self.proprio, &self.z, train)?;
        let (b, t, d) = w.dims3()?;
        model.decoder.forward(&w.reshape((b * t, d))?.index_select(&self.steps, 0)?, train)
    }
}

/// The most padded steps one forward pass takes. A batch runs through the model in passes of
/// whole episodes and their gradients are summed, so a step's memory follows the pass, not the
/// batch: 32 five-cube CubeDrop episodes (479 steps each) are 15,328 salient sets, whose
/// decoder activations alone took about 3 GB in one pass. The sum equals the one-pass gradient
/// (the set loss is a mean over sets and episodes never see each other) up to the order of
/// float additions, with learned slots; drawn slots (`SlotInput::Noise`) are drawn per pass, so
/// their values depend on the split. A batch that fits one pass is computed exactly as before.
const STEPS_PER_PASS: usize = 2048;

/// The set loss of a batch (the mean over its salient sets) and its parts; with gradients of
/// the total when it was computed for training.
struct BatchLoss {
    loss: f64,
    feature: f64,
    active: f64,
    grads: Option<GradStore>,
}

/// Consecutive runs of `lengths` (episodes in batch order) whose padded size, episodes x the
/// longest, is at most `budget` steps; an episode longer than that runs alone.
fn passes(lengths: &[usize], budget: usize) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let (mut start, mut longest) = (0, 0);
    for (i, &len) in lengths.iter().enumerate() {
        let widened = longest.max(len);
        if i > start && (i + 1 - start) * widened > budget {
            out.push(start..i);
            (start, longest) = (i, len);
        } else {
            longest = widened;
        }
    }
    if start < lengths.len() {
        out.push(start..lengths.len());
    }
    out
}

/// The batch's set loss, in passes of at most `steps_per_pass` padded steps (see
/// [`STEPS_PER_PASS`]); with `train`, each pass's share of the gradient is added up.
fn batch_loss(
    model: &WorkspaceModel,
    vars: &[Var],
    episodes: &[&EncoderEpisode],
    config: &EncoderTrainingConfig,
    rng: &mut ChaCha8Rng,
    train: bool,
    steps_per_pass: usize,
) -> candle_core::Result<BatchLoss> {
    let sets: usize = episodes.iter().map(|e| e.len()).sum();
    let lengths: Vec<usize> = episodes.iter().map(|e| e.len()).collect();
    let mut out = BatchLoss { loss: 0.0, feature: 0.0, active: 0.0, grads: None };
    for pass in passes(&lengths, steps_per_pass) {
        let batch = EncoderBatch::new(&episodes[pass.clone()], config.proprio_dims, &model.encoder, rng)?;
        let (features, logits) = batch.decode(model, train)?;
        let l = set_loss(&features, &logits, &batch.targets, &config.loss)?;
        // This pass's share of the batch mean: its sets over all the batch's sets.
        let share = batch.targets.len() as f64 / sets as f64;
        let total = if share == 1.0 { l.total } else { (l.total * share)? };
        out.loss += f64::from(total.to_scalar::<f32>()?);
        out.feature += f64::from(l.feature) * share;
        out.active += f64::from(l.active) * share;
        if train {
            accumulate(out.grads.get_or_insert_with(GradStore::default), &total.backward()?, vars)?;
        }
    }
    Ok(out)
}

/// Adds the gradients `pass` holds for `vars` into `sum`. Only the weights', and detached:
/// candle's are tensors whose graph reaches back into the pass's activations, which a kept
/// gradient would keep alive (every pass's at once, before this was detached).
fn accumulate(sum: &mut GradStore, pass: &GradStore, vars: &[Var]) -> candle_core::Result<()> {
    for var in vars {
        if let Some(g) = pass.get(var) {
            let g = match sum.get(var) {
                Some(before) => (before + g)?,
                None => g.clone(),
            };
            sum.insert(var, g.detach());
        }
    }
    Ok(())
}

/// Trains on `episodes` into `run`, resuming it if it holds an interrupted run of the same
/// config and data. `progress(step, max_steps, train_loss)` is called after every step; when it
/// returns false the run stops there (as if interrupted: a later call resumes from the last
/// checkpoint).
pub fn train_encoder(
    episodes: &[EncoderEpisode],
    config: &EncoderTrainingConfig,
    run: &Path,
    progress: impl FnMut(u64, u64, f64) -> bool,
) -> Result<EncoderRunState> {
    let first = episodes.first().ok_or_else(|| Error::Config("encoder training: the dataset has no episodes".into()))?;
    if let Some(e) = episodes.iter().find(|e| e.observation != first.observation || e.state_dim != first.state_dim) {
        return Err(Error::data(
            Location::default().episode(e.episode),
            format!(
                "episodes must share their observation shape ({:?} and state width {} in episode {}, {:?} and {} here)",
                first.observation, first.state_dim, first.episode, e.observation, e.state_dim
            ),
        ));
    }
    if let Some(e) = episodes.iter().find(|e| e.is_empty()) {
        return Err(Error::data(Location::default().episode(e.episode), "an episode with no frames"));
    }
    // One trainer per run directory: a second one fails at once instead of mixing checkpoints.
    let _lock = crate::core::lock::DirLock::acquire(run, "training run")?;
    crate::models::optim::check_training("encoder training", config.lr, config.grad_clip, config.batch_size, ("eval_every", config.eval_every))
        .map_err(Error::Config)?;
    let mut config = config.clone();
    config.model.observation = first.observation;
    config.model.feature_dim = match first.observation {
        ObservationInput::State { dim } => dim,
        ObservationInput::Patches { dim, .. } => config.input.supervision.width(dim),
    };
    config.model.proprio_dim = config.proprio_dims;
    if config.proprio_dims == 0 || config.proprio_dims > first.state_dim {
        return Err(Error::Config(format!("proprio_dims must be in 1..={} (the width of observation.state)", first.state_dim)));
    }
    if let Some(big) = episodes.iter().flat_map(|e| e.targets.iter()).map(Vec::len).max().filter(|&n| n > config.model.slots) {
        return Err(Error::Config(format!("a salient set has {big} elements but the decoder has {} slots", config.model.slots)));
    }
    // The 80/20 split, by episode.
    let mut order: Vec<usize> = (0..episodes.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(config.seed));
    let n_val = ((episodes.len() as f64 * config.val_fraction).round() as usize).clamp(1, episodes.len().saturating_sub(1).max(1));
    let (val, train): (Vec<usize>, Vec<usize>) = (order[..n_val].to_vec(), order[n_val..].to_vec());
    let train = if train.is_empty() { val.clone() } else { train };

    // The data by content: rebuilt salient sets or tokens of the same lengths are a new run.
    let mut content = crate::dataset::ContentHash::default();
    for e in episodes {
        content.update(&e.episode.to_le_bytes());
        content.floats(&e.obs.values()?);
        content.floats(&e.state);
        e.targets.iter().flatten().for_each(|member| content.floats(member));
        e.targets.iter().for_each(|set| content.update(&set.len().to_le_bytes()));
    }
    let data_id = content.hex();
    let fingerprint = crate::dataset::fingerprint(&[&serde_json::to_string(&config).unwrap_or_default(), &data_id]);
    let model = WorkspaceModel::new(&config.model, config.seed)?;
    let (named, sorted) = named_vars(&model.vars)?;
    let vars: Vec<Var> = sorted.into_iter().map(|(_, v)| v).collect();
    let mut optimizer = AdamW::new(named, config.optimizer).map_err(model_err)?;
    let fresh = || EncoderRunState { step: 0, best_val: None, metrics: Vec::new(), fingerprint: fingerprint.clone() };
    let (mut state, _) = training::start(run, &model.vars, &mut optimizer, &fingerprint, fresh)?;
    write_json(&run.join("config.json"), &config)?;
    let schedule = WarmupCosine { base: config.lr, warmup: config.warmup_steps, total: config.max_steps };
    let loss_of = |idx: &[usize], rng: &mut ChaCha8Rng, train: bool| -> candle_core::Result<BatchLoss> {
        let batch: Vec<&EncoderEpisode> = idx.iter().map(|&i| &episodes[i]).collect();
        batch_loss(&model, &vars, &batch, &config, rng, train, STEPS_PER_PASS)
    };
    let step = |state: &mut EncoderRunState, optimizer: &mut AdamW| -> Result<f64> {
        let step = state.step;
        let mut rng = ChaCha8Rng::seed_from_u64(mix(config.seed, step, 1));
        let idx: Vec<usize> = (0..config.batch_size).map(|_| train[rng.random_range(0..train.len())]).collect();
        let BatchLoss { loss, feature, active, grads } = loss_of(&idx, &mut rng, true).map_err(model_err)?;
        let mut grads = grads.ok_or_else(|| Error::Internal("a training batch without gradients".into()))?;
        clip_grad_norm(&mut grads, &vars, config.grad_clip).map_err(model_err)?;
        let loss = crate::models::optim::finite_loss("encoder training", step, loss).map_err(|m| Error::data(Location::file(run), m))?;
        let lr = schedule.lr(step);
        optimizer.step(&grads, lr).map_err(model_err)?;
        state.step += 1;
        state.metrics.push(EncoderMetrics { step: state.step, split: "train".into(), loss, feature, active, lr });
        Ok(loss)
    };
    // A checkpoint validates first and keeps the best weights as the run's model.
    let checkpoint = |state: &mut EncoderRunState, optimizer: &mut AdamW| -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(config.seed, 0, 2));
        let (mut sum, mut f_sum, mut a_sum) = (0.0, 0.0, 0.0);
        for chunk in val.chunks(config.batch_size.max(1)) {
            let l = loss_of(chunk, &mut rng, false).map_err(model_err)?;
            sum += l.loss * chunk.len() as f64;
            f_sum += l.feature * chunk.len() as f64;
            a_sum += l.active * chunk.len() as f64;
        }
        let n = val.len() as f64;
        let val_loss = sum / n;
        let lr = schedule.lr(state.step - 1);
        state.metrics.push(EncoderMetrics { step: state.step, split: "val".into(), loss: val_loss, feature: f_sum / n, active: a_sum / n, lr });
        if state.best_val.is_none_or(|(best, _)| val_loss < best) {
            state.best_val = Some((val_loss, state.step));
            save_vars(&model.vars, &run.join("model.safetensors"))?;
        }
        commit_checkpoint(run, |last| {
            save_vars(&model.vars, &last.join("model.safetensors"))?;
            save_optimizer(optimizer, &last.join("optimizer.safetensors"))?;
            write_json(&last.join("state.json"), &state)
        })?;
        write_metrics(&run.join("metrics.parquet"), &state.metrics)
    };
    let when = Checkpoints { every: config.eval_every, max_steps: config.max_steps, on_stop: false };
    run_steps(&mut state, &mut optimizer, when, step, checkpoint, progress)?;
    Ok(state)
}

/// Per step, each slot's (existence probability, feature).
pub type SlotReadings = Vec<Vec<(f32, Vec<f32>)>>;

/// The decoder's reading of a trained model at every step of an episode, for inspection and
/// tests.
pub fn decode_episode(model: &WorkspaceModel, episode: &EncoderEpisode, proprio_dims: usize, seed: u64) -> Result<SlotReadings> {
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, episode.episode as u64, 3));
    let mut run = || -> candle_core::Result<SlotReadings> {
        let (features, logits) = EncoderBatch::new(&[episode], proprio_dims, &model.encoder, &mut rng)?.decode(model, false)?;
        let probs = candle_nn::ops::sigmoid(&logits)?.to_vec2::<f32>()?;
        let features = features.to_vec3::<f32>()?;
        Ok(probs.into_iter().zip(features).map(|(p, f)| p.into_iter().zip(f).collect()).collect())
    };
    run().map_err(model_err)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::workspace::SlotInput;

    fn episode(episode: i64, steps: usize, rng: &mut ChaCha8Rng) -> EncoderEpisode {
        let observation = ObservationInput::Patches { patches: 3, dim: 4 };
        EncoderEpisode {
            episode,
            obs: normals(rng, steps * 12).into(),
            observation,
            state: normals(rng, steps * 2),
            state_dim: 2,
            targets: vec![Vec::new(); steps],
        }
    }

    /// A model of width 8 over `observation`, reconstructing 4-wide members.
    fn tiny_model(observation: ObservationInput) -> WorkspaceModelConfig {
        WorkspaceModelConfig {
            observation,
            hidden: 8,
            heads: 2,
            pooler_heads: 2,
            decoder_heads: 2,
            trunk_hidden: 8,
            slots: 2,
            feature_dim: 4,
            ..WorkspaceModelConfig::state(2, 2)
        }
    }

    #[test]
    fn passes_hold_whole_episodes_within_the_budget() {
        assert_eq!(passes(&[3, 3, 3, 3], 6), vec![0..2, 2..4]);
        // Padding counts: the longest episode of a pass sets its width.
        assert_eq!(passes(&[1, 5, 1], 10), vec![0..2, 2..3]);
        assert_eq!(passes(&[9, 2], 4), vec![0..1, 1..2]);
        assert_eq!(passes(&[2, 2, 2], 100), vec![0..3]);
        assert!(passes(&[], 8).is_empty());
    }

    #[test]
    fn accumulated_gradients_add_up_detached_whichever_pass_first_has_them() {
        let (a, b) = (Var::new(&[1f32, 2.0], &Device::Cpu).unwrap(), Var::new(&[3f32], &Device::Cpu).unwrap());
        let vars = [a.clone(), b.clone()];
        // Squares: candle's gradients (2a, 3b) are then tensors that track the weights.
        let first = a.as_tensor().sqr().unwrap().sum_all().unwrap().backward().unwrap(); // b has none
        let second = (a.as_tensor().sum_all().unwrap() + (b.as_tensor().sqr().unwrap() * 1.5).unwrap().sum_all().unwrap()).unwrap().backward().unwrap();
        assert!(first.get(a.as_tensor()).unwrap().track_op() && second.get(b.as_tensor()).unwrap().track_op());
        let mut sum = GradStore::default();
        accumulate(&mut sum, &first, &vars).unwrap();
        accumulate(&mut sum, &second, &vars).unwrap();
        assert_eq!(sum.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap(), [3.0, 5.0]);
        assert_eq!(sum.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap(), [9.0]);
        assert!(vars.iter().all(|v| !sum.get(v.as_tensor()).unwrap().track_op()), "detached");
    }

    #[test]
    fn a_batch_in_passes_has_the_gradient_of_one_pass() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let episodes: Vec<EncoderEpisode> = [4, 7, 5]
            .into_iter()
            .enumerate()
            .map(|(i, steps)| {
                let mut e = episode(i as i64, steps, &mut rng);
                e.targets = (0..steps).map(|s| (0..s % 3).map(|_| normals(&mut rng, 4)).collect()).collect();
                e
            })
            .collect();
        let model_config = tiny_model(episodes[0].observation);
        let config = EncoderTrainingConfig { model: model_config.clone(), proprio_dims: 2, ..EncoderTrainingConfig::preset("test").unwrap() };
        let model = WorkspaceModel::new(&model_config, 5).unwrap();
        let batch: Vec<&EncoderEpisode> = episodes.iter().collect();
        let vars = model.vars.all_vars();
        let run = |steps_per_pass| batch_loss(&model, &vars, &batch, &config, &mut ChaCha8Rng::seed_from_u64(6), true, steps_per_pass).unwrap();
        let (whole, apart) = (run(usize::MAX), run(1));
        assert!((whole.loss - apart.loss).abs() < 1e-6 * whole.loss.abs().max(1.0), "{} vs {}", whole.loss, apart.loss);
        assert!((whole.feature - apart.feature).abs() < 1e-6 && (whole.active - apart.active).abs() < 1e-6);
        let (g_whole, g_apart) = (whole.grads.unwrap(), apart.grads.unwrap());
        let vars = model.vars.data().lock().unwrap().clone();
        for (name, var) in &vars {
            let (a, b) = (g_whole.get(var.as_tensor()).unwrap(), g_apart.get(var.as_tensor()).unwrap());
            // Relative to the gradient's size, with a floor for those that are zero but for
            // rounding (the self-attention's key bias, which softmax cancels).
            let scale = a.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1e-2);
            let gap = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(gap < 1e-4 * scale, "{name}: gradients differ by {gap} (scale {scale})");
        }
    }

    #[test]
    fn padding_does_not_reach_the_real_steps() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (short, long) = (episode(0, 3, &mut rng), episode(1, 5, &mut rng));
        // The padding check below reuses the batch's drawn slots.
        let config = WorkspaceModelConfig { slot: SlotInput::Noise, ..tiny_model(short.observation) };
        let model = WorkspaceModel::new(&config, 3).unwrap();
        let batch = EncoderBatch::new(&[&short, &long], 2, &model.encoder, &mut rng).unwrap();
        assert_eq!(batch.steps.to_vec1::<u32>().unwrap(), vec![0, 1, 2, 5, 6, 7, 8, 9]);
        let (features, logits) = batch.decode(&model, false).unwrap();
        assert_eq!(features.dims(), &[8, 2, 4]);
        // The short episode alone, with the same slots z: its 3 steps match the batch's first 3.
        let alone = |x: &Tensor| x.narrow(0, 0, 1).unwrap().narrow(1, 0, 3).unwrap().contiguous().unwrap();
        let w = model.encoder.forward(&alone(&batch.obs), &alone(&batch.proprio), &alone(&batch.z), false).unwrap();
        let (f, l) = model.decoder.forward(&w.squeeze(0).unwrap(), false).unwrap();
        let diff = |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff(&f, &features.narrow(0, 0, 3).unwrap()) < 1e-5 && diff(&l, &logits.narrow(0, 0, 3).unwrap()) < 1e-5);
    }
}
