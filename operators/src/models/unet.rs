//! Diffusion Policy's noise-prediction network: a 1D conditional U-Net with FiLM (Chi et al.),
//! as LeRobot's `DiffusionConditionalUnet1d` builds it; `VarBuilder` paths equal its
//! `state_dict` keys, so its weights load as they are (golden parity:
//! `data/golden/make_unet_golden.py`).
//!
//! ```text
//! step k -> sinusoid -> Linear(4x) -> Mish -> Linear = e_k;  cond = [e_k, global_cond]
//! x [B, T, A] -> per level: Res(FiLM) x2, Conv1d(k3, s2)  (not after the last level)
//!             -> mid: Res x2
//!             -> per level up: cat skip, Res x2, ConvTranspose1d(k4, s2)
//!             -> Conv1dBlock -> Conv1d(1x1) -> [B, T, A]
//! ```
//! T must be divisible by 2^(levels − 1). candle's `conv_transpose1d` has no backward, so the
//! transposed convolution is computed as zero insertion, padding and a convolution with the
//! flipped, transposed kernel; convolutions use [`super::conv`], whose kernel gradients are
//! right (candle's are not).

use candle_core::{D, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::linear::{Linear, linear};

use super::conv::{Conv1d, conv1d};
use serde::{Deserialize, Serialize};

/// U-Net sizes (the paper's table: step embedding 64, dims [64, 128, 256], 8 groups).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    /// Action width A.
    pub action_dim: usize,
    /// Width of the global conditioning vector.
    pub global_cond_dim: usize,
    /// Width of the diffusion-step embedding.
    pub step_embed_dim: usize,
    /// Channels per level.
    pub down_dims: Vec<usize>,
    /// Convolution kernel size (odd).
    pub kernel_size: usize,
    /// GroupNorm groups.
    pub n_groups: usize,
    /// FiLM predicts a scale as well as a bias.
    pub film_scale: bool,
}

impl UnetConfig {
    /// The horizons this U-Net accepts are the multiples of this.
    pub fn horizon_multiple(&self) -> usize {
        1 << self.down_dims.len().saturating_sub(1)
    }

    /// Checks the sizes: at least one level, positive widths, an odd kernel, and channels
    /// that divide into `n_groups` groups.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.down_dims.is_empty() || self.down_dims.contains(&0) {
            return Err(format!("unet.down_dims must be one or more positive widths, not {:?}", self.down_dims));
        }
        if self.action_dim == 0 || self.step_embed_dim == 0 {
            return Err("unet.action_dim and unet.step_embed_dim must be at least 1".into());
        }
        if self.kernel_size.is_multiple_of(2) {
            return Err(format!("unet.kernel_size must be odd, not {}", self.kernel_size));
        }
        if self.n_groups == 0 || self.down_dims.iter().any(|d| d % self.n_groups != 0) {
            return Err(format!("unet.n_groups must be at least 1 and divide every down_dims width ({:?}), not {}", self.down_dims, self.n_groups));
        }
        Ok(())
    }

    /// Checks a prediction horizon against the down-sampling.
    pub fn check_horizon(&self, horizon: usize) -> std::result::Result<(), String> {
        let m = self.horizon_multiple();
        if horizon == 0 || !horizon.is_multiple_of(m) {
            return Err(format!("prediction horizon {horizon} must be a positive multiple of {m} for a U-Net with {} levels", self.down_dims.len()));
        }
        Ok(())
    }
}

/// Mish, fused with its own backward ([`super::fused::mish`]); inputs made contiguous first.
fn mish(x: &Tensor) -> Result<Tensor> {
    super::fused::mish(&x.contiguous()?)
}

/// GroupNorm over `[B, C, T]` (PyTorch's `weight`, `bias` of `[C]`): each group of C/G
/// channels is normalized by the fused per-row op of [`super::fused::normalize_last_dim`].
struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
}

impl GroupNorm {
    fn new(groups: usize, channels: usize, vb: VarBuilder) -> Result<Self> {
        if groups == 0 || !channels.is_multiple_of(groups) {
            candle_core::bail!("GroupNorm: {channels} channels are not divisible into {groups} groups");
        }
        Ok(Self { weight: vb.get_with_hints(channels, "weight", Init::Const(1.0))?, bias: vb.get_with_hints(channels, "bias", Init::Const(0.0))?, groups })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, t) = x.dims3()?;
        let normalized = super::fused::normalize_last_dim(&x.reshape((b, self.groups, c / self.groups * t))?, 1e-5)?.reshape((b, c, t))?;
        normalized.broadcast_mul(&self.weight.reshape((1, c, 1))?)?.broadcast_add(&self.bias.reshape((1, c, 1))?)
    }
}

/// Conv1d -> GroupNorm -> Mish (`block.0`, `block.1`).
struct ConvBlock {
    conv: Conv1d,
    norm: GroupNorm,
}

impl ConvBlock {
    fn new(cin: usize, cout: usize, k: usize, groups: usize, vb: VarBuilder) -> Result<Self> {
        let conv = Conv1d::new(cin, cout, k, k / 2, 1, vb.pp("block.0"))?;
        let norm = GroupNorm::new(groups, cout, vb.pp("block.1"))?;
        Ok(Self { conv, norm })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        mish(&self.norm.forward(&self.conv.forward(x)?)?)
    }
}

/// Residual block with FiLM: conv1 -> scale·x + bias from the condition -> conv2, + residual.
struct ResBlock {
    conv1: ConvBlock,
    cond: Linear,
    conv2: ConvBlock,
    residual: Option<Conv1d>,
    out: usize,
    film_scale: bool,
}

impl ResBlock {
    fn new(cin: usize, cout: usize, c: &UnetConfig, cond_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv1: ConvBlock::new(cin, cout, c.kernel_size, c.n_groups, vb.pp("conv1"))?,
            cond: linear(cond_dim, if c.film_scale { 2 * cout } else { cout }, vb.pp("cond_encoder.1"))?,
            conv2: ConvBlock::new(cout, cout, c.kernel_size, c.n_groups, vb.pp("conv2"))?,
            residual: if cin != cout { Some(Conv1d::new(cin, cout, 1, 0, 1, vb.pp("residual_conv"))?) } else { None },
            out: cout,
            film_scale: c.film_scale,
        })
    }
    /// x `[B, Cin, T]`, cond `[B, cond_dim]` -> `[B, Cout, T]`.
    fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let h = self.conv1.forward(x)?;
        let film = self.cond.forward(&mish(cond)?)?.unsqueeze(D::Minus1)?;
        let h = if self.film_scale {
            let (scale, bias) = (film.narrow(1, 0, self.out)?, film.narrow(1, self.out, self.out)?);
            h.broadcast_mul(&scale)?.broadcast_add(&bias)?
        } else {
            h.broadcast_add(&film)?
        };
        let h = self.conv2.forward(&h)?;
        match &self.residual {
            Some(r) => h + r.forward(x)?,
            None => h + x,
        }
    }
}

/// ConvTranspose1d(C, C, kernel 4, stride 2, padding 1), with PyTorch's weight layout
/// `[in, out, k]`, computed by ops that have gradients.
struct Upsample {
    weight: Tensor,
    bias: Tensor,
}

impl Upsample {
    fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / ((c * 4) as f64).sqrt();
        Ok(Self {
            weight: vb.get_with_hints((c, c, 4), "weight", candle_nn::Init::Uniform { lo: -bound, up: bound })?,
            bias: vb.get_with_hints(c, "bias", candle_nn::Init::Uniform { lo: -bound, up: bound })?,
        })
    }
    /// `[B, C, L] -> [B, C, 2L]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, l) = x.dims3()?;
        // Insert one zero after every element (stride 2), drop the trailing one, pad k−1−p = 2.
        let stuffed = Tensor::stack(&[x, &x.zeros_like()?], 3)?.reshape((b, c, 2 * l))?.narrow(2, 0, 2 * l - 1)?;
        let padded = stuffed.pad_with_zeros(2, 2, 2)?;
        let flip = Tensor::new(&[3u32, 2, 1, 0], x.device())?;
        let kernel = self.weight.transpose(0, 1)?.contiguous()?.index_select(&flip, 2)?; // [out, in, k]
        conv1d(&padded, &kernel, &self.bias, 0, 1)
    }
}

enum Resample {
    Down(Conv1d),
    Up(Upsample),
    Identity,
}

impl Resample {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Down(c) => c.forward(x),
            Self::Up(u) => u.forward(x),
            Self::Identity => Ok(x.clone()),
        }
    }
}

/// The conditional U-Net.
pub struct ConditionalUnet1d {
    config: UnetConfig,
    step_fc1: Linear,
    step_fc2: Linear,
    down: Vec<(ResBlock, ResBlock, Resample)>,
    mid: Vec<ResBlock>,
    up: Vec<(ResBlock, ResBlock, Resample)>,
    final_block: ConvBlock,
    final_conv: Conv1d,
}

impl ConditionalUnet1d {
    /// The network at `vb` with LeRobot's parameter names.
    pub fn new(config: &UnetConfig, vb: VarBuilder) -> Result<Self> {
        let c = config;
        if let Err(e) = c.validate() {
            candle_core::bail!("U-Net: {e}");
        }
        let e = c.step_embed_dim;
        let cond_dim = e + c.global_cond_dim;
        let mut levels = vec![(c.action_dim, c.down_dims[0])];
        levels.extend(c.down_dims.windows(2).map(|w| (w[0], w[1])));
        let mut down = Vec::new();
        for (i, &(cin, cout)) in levels.iter().enumerate() {
            let v = vb.pp(format!("down_modules.{i}"));
            let last = i + 1 == levels.len();
            let resample = if last { Resample::Identity } else { Resample::Down(Conv1d::new(cout, cout, 3, 1, 2, v.pp("2"))?) };
            down.push((ResBlock::new(cin, cout, c, cond_dim, v.pp("0"))?, ResBlock::new(cout, cout, c, cond_dim, v.pp("1"))?, resample));
        }
        let deepest = *c.down_dims.last().unwrap_or(&1);
        let mid = (0..2).map(|j| ResBlock::new(deepest, deepest, c, cond_dim, vb.pp(format!("mid_modules.{j}")))).collect::<Result<_>>()?;
        let mut up = Vec::new();
        for (i, &(cout, cin)) in levels[1..].iter().rev().enumerate() {
            let v = vb.pp(format!("up_modules.{i}"));
            up.push((
                ResBlock::new(cin * 2, cout, c, cond_dim, v.pp("0"))?,
                ResBlock::new(cout, cout, c, cond_dim, v.pp("1"))?,
                Resample::Up(Upsample::new(cout, v.pp("2"))?),
            ));
        }
        Ok(Self {
            config: c.clone(),
            step_fc1: linear(e, 4 * e, vb.pp("diffusion_step_encoder.1"))?,
            step_fc2: linear(4 * e, e, vb.pp("diffusion_step_encoder.3"))?,
            down,
            mid,
            up,
            final_block: ConvBlock::new(c.down_dims[0], c.down_dims[0], c.kernel_size, c.n_groups, vb.pp("final_conv.0"))?,
            final_conv: Conv1d::new(c.down_dims[0], c.action_dim, 1, 0, 1, vb.pp("final_conv.1"))?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &UnetConfig {
        &self.config
    }

    /// Sinusoidal embedding of diffusion steps `[B]` -> `[B, E]` (`sin` half, then `cos`).
    fn step_embedding(&self, steps: &Tensor, dtype: candle_core::DType) -> Result<Tensor> {
        let half = self.config.step_embed_dim / 2;
        let scale = (10000f64).ln() / (half as f64 - 1.0).max(1.0);
        let freqs: Vec<f32> = (0..half).map(|i| (-(i as f64) * scale).exp() as f32).collect();
        let freqs = Tensor::from_vec(freqs, (1, half), steps.device())?.to_dtype(dtype)?;
        let angles = steps.to_dtype(dtype)?.unsqueeze(1)?.broadcast_mul(&freqs)?;
        Tensor::cat(&[angles.sin()?, angles.cos()?], 1)
    }

    /// Predicted noise: x `[B, T, A]`, diffusion steps `[B]`, global condition `[B, G]` ->
    /// `[B, T, A]`.
    pub fn forward(&self, x: &Tensor, steps: &Tensor, global_cond: &Tensor) -> Result<Tensor> {
        let (_, t, _) = x.dims3()?;
        if let Err(msg) = self.config.check_horizon(t) {
            candle_core::bail!("{msg}");
        }
        let e = self.step_fc2.forward(&mish(&self.step_fc1.forward(&self.step_embedding(steps, x.dtype())?)?)?)?;
        let cond = Tensor::cat(&[&e, global_cond], 1)?;
        let mut h = x.transpose(1, 2)?.contiguous()?;
        let mut skips = Vec::new();
        for (r1, r2, resample) in &self.down {
            h = r2.forward(&r1.forward(&h, &cond)?, &cond)?;
            skips.push(h.clone());
            h = resample.forward(&h)?;
        }
        for r in &self.mid {
            h = r.forward(&h, &cond)?;
        }
        for (r1, r2, resample) in &self.up {
            let skip = skips.pop().ok_or_else(|| candle_core::Error::Msg("U-Net skip stack empty".into()))?;
            h = Tensor::cat(&[&h, &skip], 1)?;
            h = resample.forward(&r2.forward(&r1.forward(&h, &cond)?, &cond)?)?;
        }
        let out = self.final_conv.forward(&self.final_block.forward(&h)?)?;
        out.transpose(1, 2)?.contiguous()
    }
}
