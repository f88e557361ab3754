//! The workspace model (paper section 3, appendix B.2): a causal encoder that turns the history
//! of observations into workspace tokens w_t, and a DETR-style set decoder that reconstructs the
//! salient set S_t from w_t, trained with a Hungarian-matched set loss.
//!
//! Encoder tokens per timestep t, in order: the observation token (a cross-attention pooler with
//! one learned query over the patch tokens, [`AttentionPooler`], or a linear map of a state
//! observation), the proprio token (an MLP), and the input slot z_t ([`SlotInput`]: one
//! learned vector initialized from N(0, I), or a fresh N(0, I) draw per call for encoders
//! trained before it). A learned embedding marks the position within the timestep, a fixed
//! sinusoid the timestep; a causal transformer runs over the 3T tokens and its output at slot
//! t is w_t.
//! [`WorkspaceEncoder::step`] does the same one timestep at a time with a KV cache.
//!
//! `VarBuilder` paths are the checkpoint keys: `encoder.obs_proj`, `encoder.pooler.*`,
//! `encoder.proprio.*`, `encoder.within_step`, `encoder.slot` (learned slots only),
//! `encoder.blocks.{i}.*`, `encoder.ln_f`, `decoder.queries`, `decoder.layers.{i}.*`,
//! `decoder.ln`, `decoder.trunk.{i}`, `decoder.feature`, `decoder.existence`.

use candle_core::{D, IndexOp, Result, Tensor};
use candle_nn::{Init, Module, VarBuilder};
use serde::{Deserialize, Serialize};

use super::attention_pool::AttentionPooler;
use super::linear::{Linear, linear, repeat_rows};
use super::matching::match_slots;
use super::transformer::{CrossAttentionBlock, KvCache, LayerNorm, Mlp, SelfAttentionBlock, sinusoidal};

/// How observations enter the encoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum ObservationInput {
    /// A state vector per timestep, `[B, T, dim]`, mapped linearly to one token.
    State {
        /// Its width.
        dim: usize,
    },
    /// Patch tokens per timestep, `[B, T, patches, dim]`, pooled by one learned query.
    Patches {
        /// Patches per image.
        patches: usize,
        /// Width of a patch token.
        dim: usize,
    },
}

/// What fills the input slot z_t whose encoder output is the workspace token w_t.
///
/// The paper's z_t are "initialized to be N(0, I)": read as a learned input, since a fresh
/// draw per step is noise the token carries into the policy. Measured (README, "Why Wksp does
/// not remember on BalanceBar"): with fresh draws, the slots' noise made up 0.0485 of the
/// 0.0495 variance of a 300-step BalanceBar token across episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SlotInput {
    /// One learned vector `encoder.slot` `[D]`, initialized from N(0, I), at every timestep.
    Learned,
    /// A fresh z_t ~ N(0, I) per timestep and call (encoders trained before `Learned`).
    Noise,
}

impl SlotInput {
    /// What a configuration without the field means: the encoders written before it.
    fn written_before_the_field() -> Self {
        Self::Noise
    }
}

/// Workspace model sizes (paper table "Hyperparameters for Workspace Training").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceModelConfig {
    /// Observation input.
    pub observation: ObservationInput,
    /// Width of the proprio vector.
    pub proprio_dim: usize,
    /// Encoder width D (also the width of w_t).
    pub hidden: usize,
    /// Encoder layers.
    pub layers: usize,
    /// Encoder attention heads.
    pub heads: usize,
    /// Pooler attention heads.
    pub pooler_heads: usize,
    /// MLP width as a multiple of the layer width.
    pub mlp_ratio: f64,
    /// Dropout in training.
    pub dropout: f32,
    /// m: decoder slots, the largest salient set.
    pub slots: usize,
    /// Decoder layers.
    pub decoder_layers: usize,
    /// Decoder attention heads.
    pub decoder_heads: usize,
    /// Width of the per-slot trunk MLP.
    pub trunk_hidden: usize,
    /// Layers of the trunk MLP.
    pub trunk_layers: usize,
    /// Width of a reconstructed salient element (the patch width, or the state width).
    pub feature_dim: usize,
    /// What fills the input slot z_t.
    #[serde(default = "SlotInput::written_before_the_field")]
    pub slot: SlotInput,
}

impl WorkspaceModelConfig {
    /// A small model for state tasks such as PointGoal.
    pub fn state(obs_dim: usize, proprio_dim: usize) -> Self {
        Self {
            observation: ObservationInput::State { dim: obs_dim },
            proprio_dim,
            hidden: 64,
            layers: 2,
            heads: 4,
            pooler_heads: 4,
            mlp_ratio: 2.0,
            dropout: 0.0,
            slots: 4,
            decoder_layers: 2,
            decoder_heads: 4,
            trunk_hidden: 64,
            trunk_layers: 2,
            feature_dim: obs_dim,
            slot: SlotInput::Learned,
        }
    }
}

enum ObsTokenizer {
    State(Linear),
    Patches(AttentionPooler),
}

/// The causal workspace encoder f_φ.
pub struct WorkspaceEncoder {
    config: WorkspaceModelConfig,
    tokenizer: ObsTokenizer,
    proprio: Mlp,
    within_step: Tensor,
    /// The learned slot `[D]`, or None when z_t is drawn per call.
    slot: Option<Tensor>,
    blocks: Vec<SelfAttentionBlock>,
    ln_f: LayerNorm,
}

impl WorkspaceEncoder {
    /// The encoder at `vb` (conventionally `vb.pp("encoder")`).
    pub fn new(config: &WorkspaceModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = config.hidden;
        let tokenizer = match config.observation {
            ObservationInput::State { dim } => ObsTokenizer::State(linear(dim, d, vb.pp("obs_proj"))?),
            ObservationInput::Patches { dim, .. } => ObsTokenizer::Patches(AttentionPooler::new(dim, d, config.pooler_heads, vb.clone())?),
        };
        let blocks = (0..config.layers)
            .map(|i| SelfAttentionBlock::new(d, config.heads, config.mlp_ratio, config.dropout, vb.pp(format!("blocks.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self {
            config: config.clone(),
            tokenizer,
            proprio: Mlp::new(config.proprio_dim, d, d, vb.pp("proprio"))?,
            within_step: vb.get_with_hints((3, d), "within_step", Init::Randn { mean: 0.0, stdev: 0.02 })?,
            slot: match config.slot {
                SlotInput::Learned => Some(vb.get_with_hints(d, "slot", Init::Randn { mean: 0.0, stdev: 1.0 })?),
                SlotInput::Noise => None,
            },
            blocks,
            ln_f: LayerNorm::new(d, vb.pp("ln_f"))?,
        })
    }

    /// The slot inputs z `[B, T, D]` for B histories of T steps: the learned slot at every step,
    /// or `noise(B * T * D)` standard normal draws.
    pub fn slot_inputs(&self, b: usize, t: usize, noise: impl FnOnce(usize) -> Vec<f32>) -> Result<Tensor> {
        let d = self.config.hidden;
        match &self.slot {
            Some(slot) => repeat_rows(slot, b * t)?.reshape((b, t, d)),
            None => Tensor::from_vec(noise(b * t * d), (b, t, d), self.within_step.device()),
        }
    }

    /// Observation tokens: `[B, T, F]` (state) or `[B, T, P, F]` (patches) -> `[B, T, D]`.
    fn observation_tokens(&self, obs: &Tensor) -> Result<Tensor> {
        match &self.tokenizer {
            ObsTokenizer::State(proj) => proj.forward(obs),
            ObsTokenizer::Patches(pooler) => {
                let (b, t, p, f) = obs.dims4()?;
                pooler.forward(&obs.reshape((b * t, p, f))?)?.reshape((b, t, self.config.hidden))
            }
        }
    }

    /// The 3 tokens of each of T timesteps starting at `t0`, `[B, 3T, D]`.
    fn tokens(&self, obs: &Tensor, proprio: &Tensor, z: &Tensor, t0: usize) -> Result<Tensor> {
        let o = self.observation_tokens(obs)?;
        let p = self.proprio.forward(proprio)?;
        let (b, t, d) = o.dims3()?;
        let step = sinusoidal(t0 + t, d, o.device())?.i(t0..t0 + t)?.unsqueeze(1)?; // [T, 1, D]
        let x = Tensor::stack(&[&o, &p, z], 2)?; // [B, T, 3, D]
        let x = (x + repeat_rows(&self.within_step, b * t)?.reshape((b, t, 3, d))?)?.broadcast_add(&step)?;
        x.reshape((b, 3 * t, d))
    }

    /// Workspace tokens of a whole history: obs, proprio `[B, T, p]`, slots z `[B, T, D]` ->
    /// w `[B, T, D]`.
    pub fn forward(&self, obs: &Tensor, proprio: &Tensor, z: &Tensor, train: bool) -> Result<Tensor> {
        let mut x = self.tokens(obs, proprio, z, 0)?;
        let (b, n, d) = x.dims3()?;
        for block in &self.blocks {
            x = block.forward(&x, true, train)?;
        }
        self.ln_f.forward(&x.reshape((b, n / 3, 3, d))?.i((.., .., 2))?)
    }

    /// Each layer's attention probabilities over the 3T tokens of a whole history (step t's
    /// observation, proprio and slot tokens at 3t, 3t + 1, 3t + 2), `[B, H, 3T, 3T]` per layer,
    /// as [`WorkspaceEncoder::forward`] weighs them.
    pub fn attention(&self, obs: &Tensor, proprio: &Tensor, z: &Tensor) -> Result<Vec<Tensor>> {
        let mut x = self.tokens(obs, proprio, z, 0)?;
        let mut weights = Vec::with_capacity(self.blocks.len());
        for block in &self.blocks {
            weights.push(block.attention_weights(&x, true)?);
            x = block.forward(&x, true, false)?;
        }
        Ok(weights)
    }

    /// Fresh per-layer caches for [`WorkspaceEncoder::step`].
    pub fn new_cache(&self) -> Vec<KvCache> {
        vec![KvCache::default(); self.blocks.len()]
    }

    /// The next n timesteps t.. t+n-1 (t = the number of steps already in `cache`): obs
    /// `[B, n, ..]`, proprio `[B, n, p]`, z `[B, n, D]` -> w `[B, n, D]`, equal to `forward`'s
    /// outputs at those steps. One step at a time is n = 1; a deployment that batches the frames
    /// of a whole action chunk passes them at once.
    pub fn step(&self, obs: &Tensor, proprio: &Tensor, z: &Tensor, cache: &mut [KvCache]) -> Result<Tensor> {
        let t = cache.first().map_or(0, |c| c.len() / 3);
        let mut x = self.tokens(obs, proprio, z, t)?;
        for (block, c) in self.blocks.iter().zip(cache.iter_mut()) {
            x = block.step(&x, c)?;
        }
        let (b, n, d) = x.dims3()?;
        self.ln_f.forward(&x.reshape((b, n / 3, 3, d))?.i((.., .., 2))?)
    }

    /// The configuration.
    pub fn config(&self) -> &WorkspaceModelConfig {
        &self.config
    }
}

/// The set decoder g_ψ: m learned queries cross-attend to w_t; per slot a trunk MLP, a feature
/// head and an existence logit.
pub struct SetDecoder {
    queries: Tensor,
    layers: Vec<CrossAttentionBlock>,
    ln: LayerNorm,
    trunk: Vec<Linear>,
    feature: Linear,
    existence: Linear,
}

impl SetDecoder {
    /// The decoder at `vb` (conventionally `vb.pp("decoder")`).
    pub fn new(config: &WorkspaceModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = config.hidden;
        let layers = (0..config.decoder_layers)
            .map(|i| CrossAttentionBlock::new(d, config.decoder_heads, config.mlp_ratio, config.dropout, vb.pp(format!("layers.{i}"))))
            .collect::<Result<_>>()?;
        let mut trunk = Vec::new();
        let mut width = d;
        for i in 0..config.trunk_layers {
            trunk.push(linear(width, config.trunk_hidden, vb.pp(format!("trunk.{i}")))?);
            width = config.trunk_hidden;
        }
        Ok(Self {
            queries: vb.get_with_hints((config.slots, d), "queries", Init::Randn { mean: 0.0, stdev: 1.0 })?,
            layers,
            ln: LayerNorm::new(d, vb.pp("ln"))?,
            trunk,
            feature: linear(width, config.feature_dim, vb.pp("feature"))?,
            existence: linear(width, 1, vb.pp("existence"))?,
        })
    }

    /// w `[N, D]` -> (features `[N, m, F]`, existence logits `[N, m]`).
    pub fn forward(&self, w: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let n = w.dim(0)?;
        let memory = w.unsqueeze(1)?;
        // The first layer's self-attention sees only the learned queries, the same for every
        // set: it runs once on `[1, m, D]` instead of N times (a quarter of the decoder's
        // memory and time on whole-episode batches), unless dropout makes the N copies differ.
        let shared = self.layers.first().filter(|first| !first.drops_out(train));
        let mut q = match shared {
            Some(first) => {
                let queries = first.self_attend(&self.queries.unsqueeze(0)?, train)?.squeeze(0)?;
                first.attend_memory(&repeat_rows(&queries, n)?, &memory, train)?
            }
            None => repeat_rows(&self.queries, n)?, // [N, m, D]
        };
        for layer in &self.layers[usize::from(shared.is_some())..] {
            q = layer.forward(&q, &memory, train)?;
        }
        self.read_out(&q)
    }

    /// The slots after the layers `[N, m, D]` -> (features `[N, m, F]`, existence logits `[N, m]`).
    fn read_out(&self, q: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut h = self.ln.forward(q)?;
        for l in &self.trunk {
            h = l.forward(&h)?.gelu_erf()?;
        }
        Ok((self.feature.forward(&h)?, self.existence.forward(&h)?.squeeze(D::Minus1)?))
    }
}

/// Weights and costs of the set loss (paper eq. for L_feat, L_active and the matching cost).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SetLossConfig {
    /// λ1, weight of L_feat.
    pub feature_weight: f64,
    /// λ2, weight of L_active.
    pub existence_weight: f64,
    /// Weight of the feature distance in the matching cost.
    pub feature_cost: f64,
    /// λ0, weight of the existence cross-entropy in the matching cost.
    pub existence_cost: f64,
}

impl Default for SetLossConfig {
    fn default() -> Self {
        Self { feature_weight: 1.0, existence_weight: 1.0, feature_cost: 1.0, existence_cost: 1.0 }
    }
}

/// The set loss of one batch and its parts.
pub struct SetLoss {
    /// λ1·L_feat + λ2·L_active, averaged over the N sets.
    pub total: Tensor,
    /// Mean L_feat.
    pub feature: f32,
    /// Mean L_active.
    pub active: f32,
}

fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// The set loss for predictions of N sets against their targets (`targets[n]`: the set's
/// elements, each `F` wide, at most m). Matching runs without gradient; `‖·‖²` is the mean
/// squared error over the F components; sets with no element contribute only to L_active.
pub fn set_loss(features: &Tensor, logits: &Tensor, targets: &[Vec<Vec<f32>>], config: &SetLossConfig) -> Result<SetLoss> {
    let (n, m, f) = features.dims3()?;
    if targets.len() != n {
        candle_core::bail!("{} target sets for {n} predictions", targets.len());
    }
    let pred: Vec<Vec<Vec<f32>>> = features.detach().to_vec3()?;
    let beta: Vec<Vec<f32>> = logits.detach().to_vec2()?;
    let mut matched = vec![0f32; n * m * f];
    let mut active = vec![0f32; n * m];
    let mut inv_size = vec![0f32; n];
    for s in 0..n {
        let set = &targets[s];
        let cost = |i: Option<usize>, j: usize| {
            let l = f64::from(beta[s][j]);
            match i {
                // CE(β; 1) = softplus(−logit); CE(β; 0) = softplus(logit).
                Some(i) => {
                    let mse = set[i].iter().zip(&pred[s][j]).map(|(a, b)| f64::from(a - b).powi(2)).sum::<f64>() / f as f64;
                    config.feature_cost * mse + config.existence_cost * softplus(-l)
                }
                None => config.existence_cost * softplus(l),
            }
        };
        let sigma = match_slots(m, set.len(), cost).map_err(candle_core::Error::wrap)?;
        for (j, i) in sigma.into_iter().enumerate() {
            if let Some(i) = i {
                matched[(s * m + j) * f..(s * m + j + 1) * f].copy_from_slice(&set[i]);
                active[s * m + j] = 1.0;
            }
        }
        inv_size[s] = if set.is_empty() { 0.0 } else { 1.0 / set.len() as f32 };
    }
    let device = features.device();
    let matched = Tensor::from_vec(matched, (n, m, f), device)?;
    let active = Tensor::from_vec(active, (n, m), device)?;
    let inv_size = Tensor::from_vec(inv_size, (n, 1), device)?;
    // L_feat = (1/|S|) Σ_j y(σ(j)) ‖p̂_j − p_σ(j)‖²
    let sq = (features - &matched)?.sqr()?.mean(D::Minus1)?; // [N, m]
    let l_feat = (sq * &active)?.broadcast_mul(&inv_size)?.sum(D::Minus1)?; // [N]
    // L_active = (1/m) Σ_j CE(β_j; y(σ(j))) with logits: softplus(l) − y·l
    let l_active = (softplus_tensor(logits)? - (logits * &active)?)?.mean(D::Minus1)?; // [N]
    let total = ((l_feat.clone() * config.feature_weight)? + (l_active.clone() * config.existence_weight)?)?.mean_all()?;
    Ok(SetLoss { total, feature: l_feat.mean_all()?.to_scalar()?, active: l_active.mean_all()?.to_scalar()? })
}

/// softplus(x) = max(x, 0) + ln(1 + e^{−|x|}), from ops with gradients.
fn softplus_tensor(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    use super::*;

    #[test]
    fn the_first_layers_shared_self_attention_equals_running_it_per_set() {
        let config = WorkspaceModelConfig { slots: 3, ..WorkspaceModelConfig::state(2, 2) };
        let map = VarMap::new();
        let decoder = SetDecoder::new(&config, VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu)).unwrap();
        // The shared path is the one taken (without dropout), and dropout turns it off.
        assert!(!decoder.layers[0].drops_out(true));
        let dropping = WorkspaceModelConfig { dropout: 0.1, ..config.clone() };
        let with_dropout = SetDecoder::new(&dropping, VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu)).unwrap();
        assert!(with_dropout.layers[0].drops_out(true) && !with_dropout.layers[0].drops_out(false));
        let w = Tensor::from_vec((0..5 * config.hidden).map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0).collect::<Vec<_>>(), (5, config.hidden), &Device::Cpu)
            .unwrap();
        // Every layer over N copies of the queries, as before the first one was shared.
        let per_set = || -> Result<(Tensor, Tensor)> {
            let mut q = repeat_rows(&decoder.queries, 5)?;
            for layer in &decoder.layers {
                q = layer.forward(&q, &w.unsqueeze(1)?, true)?;
            }
            decoder.read_out(&q)
        };
        let loss = |(f, e): (Tensor, Tensor)| (f.sqr().unwrap().sum_all().unwrap() + e.sum_all().unwrap()).unwrap();
        let (shared, reference) = (decoder.forward(&w, true).unwrap(), per_set().unwrap());
        for (a, b) in [(&shared.0, &reference.0), (&shared.1, &reference.1)] {
            let gap = (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(gap < 1e-5, "outputs differ by {gap}");
        }
        let (g_shared, g_ref) = (loss(shared).backward().unwrap(), loss(reference).backward().unwrap());
        for (name, var) in map.data().lock().unwrap().iter() {
            let (a, b) = (g_shared.get(var.as_tensor()).unwrap(), g_ref.get(var.as_tensor()).unwrap());
            let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap().max(1.0);
            let gap = (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(gap < 1e-4 * scale, "{name}: gradients differ by {gap}");
        }
    }
}
