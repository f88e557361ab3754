//! Trains the workspace encoder and set decoder on salient sets (paper section 3.1, appendix
//! B.2): AdamW, linear warmup and cosine decay, gradient clipping, an 80/20 episode split, the
//! best validation checkpoint kept, and a resumable run directory.
//!
//! # Input
//! A dataset with `observation.state` and the salient-set columns (`salient.step`). For state
//! tasks a salient element is the observation of its source step; the proprio token is the
//! first `proprio_dims` components of `observation.state`.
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

use arrow::array::{AsArray, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Int64Type, Schema};
use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::batch;
use crate::dataset::writer::{write_json, write_parquet};
use crate::dataset::Dataset;
use crate::error::{Error, Location, Result};
use crate::label::mix;
use crate::models::seeded_init::{normals, SeededVarMap};
use crate::models::optim::{clip_grad_norm, AdamW, AdamWConfig, WarmupCosine};
use crate::models::workspace::{set_loss, ObservationInput, SetDecoder, SetLossConfig, WorkspaceEncoder, WorkspaceModelConfig};
use crate::run_dir::{read_json, save_optimizer, save_vars};
use crate::salient::SALIENT_STEP;
use crate::schema::OBSERVATION_STATE;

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
        };
        Ok(match name {
            "test" => Self { model: WorkspaceModelConfig { hidden: 32, trunk_hidden: 32, slots: 2, ..small }, max_steps: 250, warmup_steps: 10, eval_every: 50, ..base },
            "quick" => Self { max_steps: 600, eval_every: 100, batch_size: 32, ..base },
            "paper" => Self {
                model: WorkspaceModelConfig { hidden: 768, layers: 2, heads: 4, mlp_ratio: 2.0, dropout: 0.0, slots: 8, decoder_layers: 2, decoder_heads: 4, trunk_hidden: 768, trunk_layers: 2, ..small },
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
    /// `observation.state` rows, `[T, F]` row-major.
    pub obs: Vec<f32>,
    /// Width F.
    pub obs_dim: usize,
    /// Salient set per step: its elements' features.
    pub targets: Vec<Vec<Vec<f32>>>,
}

impl EncoderEpisode {
    /// Steps T.
    pub fn len(&self) -> usize {
        self.targets.len()
    }
    /// Whether the episode has no steps.
    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }
}

/// The episodes of a dataset with salient sets, for a state task.
pub fn load_episodes(dataset: &Dataset) -> Result<Vec<EncoderEpisode>> {
    let mut out = Vec::new();
    for frames in dataset.read_episodes() {
        out.push(episode_from_batch(&frames?)?);
    }
    Ok(out)
}

/// One episode's batch (with `observation.state` and `salient.step`) as training data.
pub fn episode_from_batch(frames: &RecordBatch) -> Result<EncoderEpisode> {
    let episode = batch::episode_of(frames)?;
    let loc = Location::default().episode(episode);
    let (obs, dim) = batch::f32_vector_rows(frames, OBSERVATION_STATE).map_err(|e| match e {
        Error::Schema { message, .. } => Error::schema(loc.clone().column(OBSERVATION_STATE), format!("encoder training needs observation.state: {message}")),
        other => other,
    })?;
    let steps = frames
        .column_by_name(SALIENT_STEP)
        .and_then(|c| c.as_list_opt::<i32>())
        .ok_or_else(|| Error::schema(loc.clone().column(SALIENT_STEP), "missing: run `wksp salient` first"))?;
    let mut targets = Vec::with_capacity(frames.num_rows());
    for r in 0..frames.num_rows() {
        let members = steps.value(r);
        let members = members.as_primitive::<Int64Type>();
        let set = members
            .values()
            .iter()
            .map(|&s| {
                let s = usize::try_from(s).ok().filter(|&s| s < frames.num_rows()).ok_or_else(|| Error::data(loc.clone().column(SALIENT_STEP).frame(r as i64), format!("salient member at step {s} is outside the episode")))?;
                Ok(obs[s * dim..(s + 1) * dim].to_vec())
            })
            .collect::<Result<Vec<_>>>()?;
        targets.push(set);
    }
    Ok(EncoderEpisode { episode, obs, obs_dim: dim, targets })
}

/// What a run reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderRunState {
    /// Steps done.
    pub step: u64,
    /// Best validation loss so far, and its step.
    pub best_val: Option<(f64, u64)>,
    /// Metric rows: (step, split, loss, feature, active, lr).
    pub metrics: Vec<(u64, String, f64, f64, f64, f64)>,
    /// Fingerprint of the config and data the run was started with.
    pub fingerprint: String,
}

/// The trained model, in memory.
pub struct WorkspaceModel {
    /// Encoder.
    pub encoder: WorkspaceEncoder,
    /// Decoder.
    pub decoder: SetDecoder,
    /// Weights.
    pub vars: VarMap,
    /// Configuration.
    pub config: WorkspaceModelConfig,
}

impl WorkspaceModel {
    /// A freshly initialized model (seeded).
    pub fn new(config: &WorkspaceModelConfig, seed: u64) -> Result<Self> {
        let vars = VarMap::new();
        let vb = SeededVarMap::builder(&vars, seed, &Device::Cpu);
        let encoder = WorkspaceEncoder::new(config, vb.pp("encoder")).map_err(model_err)?;
        let decoder = SetDecoder::new(config, vb.pp("decoder")).map_err(model_err)?;
        Ok(Self { encoder, decoder, vars, config: config.clone() })
    }

    /// Loads `model.safetensors` and `config.json` from a run directory.
    pub fn load(run: &Path) -> Result<Self> {
        let config: EncoderTrainingConfig = read_json(&run.join("config.json"))?;
        let mut model = Self::new(&config.model, config.seed)?;
        model.vars.load(run.join("model.safetensors")).map_err(model_err)?;
        Ok(model)
    }
}

fn model_err(e: candle_core::Error) -> Error {
    Error::Internal(format!("model: {e}"))
}


/// Inputs of a batch of episodes of equal length: obs `[B, T, F]`, proprio `[B, T, p]`, z, and
/// the targets of every (b, t) in order.
fn batch_tensors(episodes: &[&EncoderEpisode], proprio_dims: usize, hidden: usize, rng: &mut ChaCha8Rng) -> candle_core::Result<(Tensor, Tensor, Tensor, Vec<Vec<Vec<f32>>>)> {
    let (b, t, f) = (episodes.len(), episodes[0].len(), episodes[0].obs_dim);
    let obs: Vec<f32> = episodes.iter().flat_map(|e| e.obs.iter().copied()).collect();
    let obs = Tensor::from_vec(obs, (b, t, f), &Device::Cpu)?;
    let proprio = obs.narrow(2, 0, proprio_dims)?.contiguous()?;
    let z = Tensor::from_vec(normals(rng, b * t * hidden), (b, t, hidden), &Device::Cpu)?;
    let targets = episodes.iter().flat_map(|e| e.targets.iter().cloned()).collect();
    Ok((obs, proprio, z, targets))
}

/// Trains on `episodes` into `run`, resuming it if it holds an interrupted run of the same
/// config and data. `progress(step, max_steps, train_loss)` is called after every step; when it
/// returns false the run stops there (as if interrupted: a later call resumes from the last
/// checkpoint).
pub fn train_encoder(episodes: &[EncoderEpisode], config: &EncoderTrainingConfig, run: &Path, mut progress: impl FnMut(u64, u64, f64) -> bool) -> Result<EncoderRunState> {
    let first = episodes.first().ok_or_else(|| Error::Config("encoder training: the dataset has no episodes".into()))?;
    if let Some(e) = episodes.iter().find(|e| e.len() != first.len() || e.obs_dim != first.obs_dim) {
        return Err(Error::data(Location::default().episode(e.episode), format!("episodes must share length and observation width ({} x {} in episode {}, {} x {} here)", first.len(), first.obs_dim, first.episode, e.len(), e.obs_dim)));
    }
    let mut config = config.clone();
    config.model.observation = ObservationInput::State { dim: first.obs_dim };
    config.model.feature_dim = first.obs_dim;
    config.model.proprio_dim = config.proprio_dims;
    if config.proprio_dims == 0 || config.proprio_dims > first.obs_dim {
        return Err(Error::Config(format!("proprio_dims must be in 1..={}", first.obs_dim)));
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

    let data_id: String = episodes.iter().map(|e| format!("{}:{}", e.episode, e.len())).collect::<Vec<_>>().join(",");
    let fingerprint = crate::dataset::fingerprint(&[&serde_json::to_string(&config).unwrap_or_default(), &data_id]);
    let model = WorkspaceModel::new(&config.model, config.seed)?;
    let vars: Vec<Var> = {
        let data = model.vars.data().lock().map_err(|_| Error::Internal("var map poisoned".into()))?;
        let mut named: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        named.into_iter().map(|(_, v)| v).collect()
    };
    let named = model.vars.data().lock().map_err(|_| Error::Internal("var map poisoned".into()))?.clone();
    let mut optimizer = AdamW::new(named, config.optimizer).map_err(model_err)?;
    std::fs::create_dir_all(run.join("last")).map_err(|e| Error::io(run, e))?;
    write_json(&run.join("config.json"), &config)?;
    let mut state = match read_json::<EncoderRunState>(&run.join("last/state.json")) {
        Ok(s) if s.fingerprint == fingerprint => {
            model.vars.clone().load(run.join("last/model.safetensors")).map_err(model_err)?;
            optimizer.load(&run.join("last/optimizer.safetensors"), s.step).map_err(model_err)?;
            s
        }
        _ => EncoderRunState { step: 0, best_val: None, metrics: Vec::new(), fingerprint },
    };
    let schedule = WarmupCosine { base: config.lr, warmup: config.warmup_steps, total: config.max_steps };
    let loss_of = |idx: &[usize], rng: &mut ChaCha8Rng, train: bool| -> candle_core::Result<(Tensor, f32, f32)> {
        let batch: Vec<&EncoderEpisode> = idx.iter().map(|&i| &episodes[i]).collect();
        let (obs, proprio, z, targets) = batch_tensors(&batch, config.proprio_dims, config.model.hidden, rng)?;
        let w = model.encoder.forward(&obs, &proprio, &z, train)?;
        let (b, t, d) = w.dims3()?;
        let (features, logits) = model.decoder.forward(&w.reshape((b * t, d))?, train)?;
        let l = set_loss(&features, &logits, &targets, &config.loss)?;
        Ok((l.total, l.feature, l.active))
    };
    while state.step < config.max_steps {
        let step = state.step;
        let mut rng = ChaCha8Rng::seed_from_u64(mix(config.seed, step, 1));
        let idx: Vec<usize> = (0..config.batch_size).map(|_| train[rng.random_range(0..train.len())]).collect();
        let (loss, feature, active) = loss_of(&idx, &mut rng, true).map_err(model_err)?;
        let mut grads = loss.backward().map_err(model_err)?;
        clip_grad_norm(&mut grads, &vars, config.grad_clip).map_err(model_err)?;
        let lr = schedule.lr(step);
        optimizer.step(&grads, lr).map_err(model_err)?;
        let loss = f64::from(loss.to_scalar::<f32>().map_err(model_err)?);
        state.step += 1;
        state.metrics.push((state.step, "train".into(), loss, f64::from(feature), f64::from(active), lr));
        let go_on = progress(state.step, config.max_steps, loss);
        if state.step % config.eval_every == 0 || state.step == config.max_steps {
            let mut rng = ChaCha8Rng::seed_from_u64(mix(config.seed, 0, 2));
            let (mut sum, mut f_sum, mut a_sum) = (0.0, 0.0, 0.0);
            let chunks: Vec<&[usize]> = val.chunks(config.batch_size.max(1)).collect();
            for chunk in &chunks {
                let (l, f, a) = loss_of(chunk, &mut rng, false).map_err(model_err)?;
                sum += f64::from(l.to_scalar::<f32>().map_err(model_err)?) * chunk.len() as f64;
                f_sum += f64::from(f) * chunk.len() as f64;
                a_sum += f64::from(a) * chunk.len() as f64;
            }
            let n = val.len() as f64;
            let val_loss = sum / n;
            state.metrics.push((state.step, "val".into(), val_loss, f_sum / n, a_sum / n, lr));
            if state.best_val.is_none_or(|(best, _)| val_loss < best) {
                state.best_val = Some((val_loss, state.step));
                save_vars(&model.vars, &run.join("model.safetensors"))?;
            }
            save_vars(&model.vars, &run.join("last/model.safetensors"))?;
            save_optimizer(&optimizer, &run.join("last/optimizer.safetensors"))?;
            write_json(&run.join("last/state.json"), &state)?;
            write_parquet(&run.join("metrics.parquet"), &metrics_batch(&state.metrics)?)?;
        }
        if !go_on {
            break;
        }
    }
    Ok(state)
}



fn metrics_batch(rows: &[(u64, String, f64, f64, f64, f64)]) -> Result<RecordBatch> {
    let schema = Schema::new(vec![
        Field::new("step", DataType::Int64, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("loss", DataType::Float32, false),
        Field::new("feature", DataType::Float32, false),
        Field::new("active", DataType::Float32, false),
        Field::new("lr", DataType::Float64, false),
    ]);
    Ok(RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.0 as i64))),
            Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.1.as_str()))),
            Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.2 as f32))),
            Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.3 as f32))),
            Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.4 as f32))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.5))),
        ],
    )?)
}

/// The decoder's reading of a trained model at every step of an episode: per step, the slots'
/// (existence probability, feature), for inspection and tests.
pub fn decode_episode(model: &WorkspaceModel, episode: &EncoderEpisode, proprio_dims: usize, seed: u64) -> Result<Vec<Vec<(f32, Vec<f32>)>>> {
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, episode.episode as u64, 3));
    let mut run = || -> candle_core::Result<Vec<Vec<(f32, Vec<f32>)>>> {
        let (obs, proprio, z, _) = batch_tensors(&[episode], proprio_dims, model.config.hidden, &mut rng)?;
        let w = model.encoder.forward(&obs, &proprio, &z, false)?;
        let (_, t, d) = w.dims3()?;
        let (features, logits) = model.decoder.forward(&w.reshape((t, d))?, false)?;
        let probs = candle_nn::ops::sigmoid(&logits)?.to_vec2::<f32>()?;
        let features = features.to_vec3::<f32>()?;
        Ok(probs.into_iter().zip(features).map(|(p, f)| p.into_iter().zip(f).collect()).collect())
    };
    run().map_err(model_err)
}
