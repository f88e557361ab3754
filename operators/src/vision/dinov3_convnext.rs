//! DINOv3's ConvNeXt (Siméoni et al. 2025; the paper's backbone for CubeDrop, DrawerRecall and
//! BalanceBar: ConvNeXt-tiny, 7 x 7 = 49 tokens of 768 at 224 x 224) as a frozen backbone,
//! loading a Hugging Face `transformers` `DINOv3ConvNextModel` directory, with the model's own
//! preprocessing. Golden-tested against `transformers` on a tiny random model
//! (`data/golden/make_dino_golden.py`).
//!
//! # Shapes
//! Frame -> preprocessed `[B, 3, H, W]` -> stage 0: a 4 x 4 stride-4 convolution, then a
//! channel layer norm; stage s > 0: a channel layer norm, then a 2 x 2 stride-2 convolution;
//! each stage then `depths[s]` blocks `x + gamma * W2 gelu(W1 ln(dwconv7x7(x)))` (the
//! depthwise convolution over `[B, C, H, W]`, the rest per position) -> `[B, C, H / 32, W / 32]`
//! with four stages -> the positions as rows, after their mean (the pooled token) ->
//! final layer norm -> the position rows `[N, C]`.
//!
//! # Checkpoint keys
//! `stages.{s}.downsample_layers.{0, 1}`, `stages.{s}.layers.{i}.{depthwise_conv, layer_norm,
//! pointwise_conv1, pointwise_conv2, gamma}`, `layer_norm` (optionally under `model.`).

use std::path::Path;

use candle_core::{Device, Module, Tensor};
use candle_nn::{Conv2d, LayerNorm, Linear, VarBuilder};
use rayon::prelude::*;
use serde::Deserialize;

use super::preprocess::Preprocessor;
use super::vit::{check_sizes, load_dir, patch_grid, patch_tokens, weights};
use super::{Backbone, RgbImage, TokenGrid};
use crate::core::error::{Error, Location, Result};

/// The keys of a `DINOv3ConvNextModel` `config.json` the forward pass needs.
#[derive(Debug, Clone, Deserialize)]
struct ConvNextConfig {
    hidden_sizes: Vec<usize>,
    depths: Vec<usize>,
    hidden_act: String,
    layer_norm_eps: f64,
    #[serde(default = "three")]
    num_channels: usize,
}

fn three() -> usize {
    3
}

impl ConvNextConfig {
    /// The total stride: 4 for the stem, 2 for each later stage.
    fn stride(&self) -> usize {
        4 << self.hidden_sizes.len().saturating_sub(1)
    }
}

/// One ConvNeXt block.
struct Block {
    /// Depthwise 7 x 7 kernels `[C, 49]` and their biases `[C]`.
    depthwise: (Vec<f32>, Vec<f32>),
    norm: LayerNorm,
    up: Linear,
    down: Linear,
    /// Layer scale `[C]`.
    gamma: Tensor,
}

impl Block {
    fn load(vb: &VarBuilder, c: usize, eps: f64) -> candle_core::Result<Self> {
        let dw = vb.pp("depthwise_conv");
        let kernels = dw.get((c, 1, 7, 7), "weight")?.flatten_all()?.to_vec1::<f32>()?;
        let biases = dw.get(c, "bias")?.to_vec1::<f32>()?;
        Ok(Self {
            depthwise: (kernels, biases),
            norm: candle_nn::layer_norm(c, eps, vb.pp("layer_norm"))?,
            up: candle_nn::linear(c, 4 * c, vb.pp("pointwise_conv1"))?,
            down: candle_nn::linear(4 * c, c, vb.pp("pointwise_conv2"))?,
            gamma: vb.get(c, "gamma")?,
        })
    }

    /// `[B, C, H, W] -> [B, C, H, W]`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        // Positions as the rows of one matrix: one large matmul per pointwise layer (candle
        // runs a 4-D input's matmul as one small matmul per leading index).
        let rows = depthwise_conv7(x, &self.depthwise.0, &self.depthwise.1)?.permute((0, 2, 3, 1))?.reshape((b * h * w, c))?;
        let rows = self.down.forward(&self.up.forward(&self.norm.forward(&rows)?)?.gelu_erf()?)?.broadcast_mul(&self.gamma)?;
        x + rows.reshape((b, h, w, c))?.permute((0, 3, 1, 2))?
    }
}

/// A stage's downsampling: the stem (convolution, then norm) or a later stage's (norm, then
/// convolution).
struct Stage {
    conv: Conv2d,
    norm: LayerNorm,
    stem: bool,
    blocks: Vec<Block>,
}

impl Stage {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = if self.stem { channel_norm(&self.norm, &self.conv.forward(x)?)? } else { self.conv.forward(&channel_norm(&self.norm, x)?)? };
        for block in &self.blocks {
            x = block.forward(&x)?;
        }
        Ok(x)
    }
}

/// Layer norm over the channels of `[B, C, H, W]`.
fn channel_norm(norm: &LayerNorm, x: &Tensor) -> candle_core::Result<Tensor> {
    norm.forward(&x.permute((0, 2, 3, 1))?)?.permute((0, 3, 1, 2))?.contiguous()
}

/// The depthwise 7 x 7 convolution with zero padding 3 of `[B, C, H, W]`: channel c convolved
/// with `kernels[c]` (row-major 7 x 7) plus `biases[c]`, channels in parallel. (candle's grouped
/// convolution runs one convolution per channel, hundreds of them per block.)
pub fn depthwise_conv7(x: &Tensor, kernels: &[f32], biases: &[f32]) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if kernels.len() != c * 49 || biases.len() != c {
        candle_core::bail!("depthwise_conv7: {} kernel values and {} biases for {c} channels", kernels.len(), biases.len());
    }
    let input = x.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
    let mut out = vec![0f32; input.len()];
    out.par_chunks_mut(h * w).zip(input.par_chunks(h * w)).enumerate().for_each(|(plane, (out, inp))| {
        let ch = plane % c;
        let k = &kernels[ch * 49..ch * 49 + 49];
        out.fill(biases[ch]);
        for ky in 0..7 {
            for kx in 0..7 {
                let weight = k[ky * 7 + kx];
                // Output rows y whose input row y + ky - 3 lies inside the plane; likewise columns.
                let (y0, y1) = (3usize.saturating_sub(ky), (h + 3).saturating_sub(ky).min(h));
                let (x0, x1) = (3usize.saturating_sub(kx), (w + 3).saturating_sub(kx).min(w));
                for y in y0..y1 {
                    let src = &inp[(y + ky - 3) * w..][..w];
                    let dst = &mut out[y * w..][..w];
                    for xx in x0..x1 {
                        dst[xx] += weight * src[xx + kx - 3];
                    }
                }
            }
        }
    });
    Tensor::from_vec(out, (b, c, h, w), &Device::Cpu)
}

/// The DINOv3 ConvNeXt backbone; see the module docs.
pub struct Dinov3ConvNext {
    config: ConvNextConfig,
    preprocess: Preprocessor,
    stages: Vec<Stage>,
    norm: LayerNorm,
}

impl Dinov3ConvNext {
    /// Loads a Hugging Face `DINOv3ConvNextModel` directory.
    pub fn load(dir: &Path) -> Result<Self> {
        let (config, vb, preprocess): (ConvNextConfig, VarBuilder, _) = load_dir(dir)?;
        let config_path = dir.join("config.json");
        let loc = || Location::file(&config_path);
        if config.hidden_sizes.is_empty() || config.hidden_sizes.len() != config.depths.len() {
            return Err(Error::schema(loc(), format!("hidden_sizes {:?} and depths {:?} must name the same stages", config.hidden_sizes, config.depths)));
        }
        let sizes: Vec<(&str, usize)> = config.hidden_sizes.iter().map(|&s| ("hidden_sizes", s)).chain([("num_channels", config.num_channels)]).collect();
        check_sizes(&config_path, &sizes)?;
        if config.hidden_act != "gelu" {
            return Err(Error::schema(loc(), format!("hidden_act '{}' is not supported (gelu)", config.hidden_act)));
        }
        let err = weights(dir);
        // `save_pretrained` writes the encoder's keys at the top; accept them under `model.` too.
        let encoder = if vb.contains_tensor("model.stages.0.downsample_layers.0.weight") { vb.pp("model") } else { vb.clone() };
        let eps = config.layer_norm_eps;
        let mut stages = Vec::new();
        for (s, (&out, &depth)) in config.hidden_sizes.iter().zip(&config.depths).enumerate() {
            let st = encoder.pp(format!("stages.{s}"));
            let d = st.pp("downsample_layers");
            let (input, kernel) = if s == 0 { (config.num_channels, 4) } else { (config.hidden_sizes[s - 1], 2) };
            let conv_config = candle_nn::Conv2dConfig { stride: kernel, ..Default::default() };
            let (conv, norm) = if s == 0 {
                (candle_nn::conv2d(input, out, kernel, conv_config, d.pp("0")), candle_nn::layer_norm(out, eps, d.pp("1")))
            } else {
                (candle_nn::conv2d(input, out, kernel, conv_config, d.pp("1")), candle_nn::layer_norm(input, eps, d.pp("0")))
            };
            let blocks = (0..depth).map(|i| Block::load(&st.pp(format!("layers.{i}")), out, eps)).collect::<candle_core::Result<_>>().map_err(&err)?;
            stages.push(Stage { conv: conv.map_err(&err)?, norm: norm.map_err(&err)?, stem: s == 0, blocks });
        }
        let last = *config.hidden_sizes.last().unwrap_or(&1);
        let norm = candle_nn::layer_norm(last, eps, vb.pp("layer_norm")).map_err(&err)?;
        Ok(Self { config, preprocess, stages, norm })
    }

    /// The last hidden state for an input `[B, 3, H, W]`: `[B, 1 + N, C]`, the pooled token
    /// first, then the N = (H / 32) (W / 32) positions row by row.
    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = pixels.clone();
        for stage in &self.stages {
            x = stage.forward(&x)?;
        }
        let positions = x.flatten_from(2)?.transpose(1, 2)?; // [B, N, C]
        let pooled = positions.mean_keepdim(1)?;
        self.norm.forward(&Tensor::cat(&[&pooled, &positions], 1)?.contiguous()?)
    }
}

/// The token shape of a ConvNeXt directory for frames of `height x width`, from its configs.
pub(crate) fn token_shape(dir: &Path, height: usize, width: usize) -> Result<(TokenGrid, usize)> {
    let config_path = dir.join("config.json");
    let text = std::fs::read_to_string(&config_path).map_err(|e| Error::io(&config_path, e))?;
    let config: ConvNextConfig =
        serde_json::from_str(&text).map_err(|e| Error::schema(Location::file(&config_path), format!("not a config this backbone reads: {e}")))?;
    let dim = *config.hidden_sizes.last().ok_or_else(|| Error::schema(Location::file(&config_path), "hidden_sizes is empty"))?;
    check_sizes(&config_path, &[("hidden_sizes", dim)])?;
    let ([h, w], view) = Preprocessor::load(dir)?.geometry(height, width)?;
    Ok((patch_grid(h, w, config.stride(), view, "dinov3-convnext")?, dim))
}

impl Backbone for Dinov3ConvNext {
    fn name(&self) -> &str {
        "dinov3-convnext"
    }
    fn dim(&self) -> usize {
        *self.config.hidden_sizes.last().unwrap_or(&0)
    }
    fn grid(&self, height: usize, width: usize) -> Result<TokenGrid> {
        let ([h, w], view) = self.preprocess.geometry(height, width)?;
        patch_grid(h, w, self.config.stride(), view, "dinov3-convnext")
    }
    fn tokens(&self, images: &[RgbImage]) -> Result<Tensor> {
        patch_tokens(&self.preprocess, images, self.dim(), 1, "dinov3-convnext", |pixels| self.forward(pixels))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_depthwise_kernel_is_candles_grouped_convolution() {
        let (b, c, h, w) = (2, 3, 5, 9);
        let x = Tensor::randn(0f32, 1., (b, c, h, w), &Device::Cpu).unwrap();
        let k = Tensor::randn(0f32, 1., (c, 1, 7, 7), &Device::Cpu).unwrap();
        let bias = Tensor::randn(0f32, 1., c, &Device::Cpu).unwrap();
        let ours = depthwise_conv7(&x, &k.flatten_all().unwrap().to_vec1().unwrap(), &bias.to_vec1().unwrap()).unwrap();
        let oracle = x.conv2d(&k, 3, 1, 1, c).unwrap().broadcast_add(&bias.reshape((1, c, 1, 1)).unwrap()).unwrap();
        let diff = (ours - oracle).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5, "{diff}");
    }
}
