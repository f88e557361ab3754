//! What the DINOv2 and DINOv3 backbones share: reading a Hugging Face model directory, and the
//! pre-norm ViT layer `x + ls1 * attn(ln1(x))`, `x + ls2 * mlp(ln2(x))` (exact-erf GELU MLP)
//! with an optional rotation of queries and keys (DINOv3's RoPE), and the patch tokens of the
//! last hidden state (without its class and register tokens).
//!
//! # Shapes
//! A layer maps `[B, T, D]` to `[B, T, D]`; attention splits D into `heads` heads of `D /
//! heads`.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{LayerNorm, Linear, VarBuilder};

use super::preprocess::Preprocessor;
use super::{RgbImage, TokenGrid, candle};
use crate::core::error::{Error, Location, Result};

/// Reads a model directory's `config.json`, `model.safetensors` (as a `VarBuilder`) and
/// `preprocessor_config.json`.
pub(crate) fn load_dir<C: serde::de::DeserializeOwned>(dir: &Path) -> Result<(C, VarBuilder<'static>, Preprocessor)> {
    let config_path = dir.join("config.json");
    let text = std::fs::read_to_string(&config_path).map_err(|e| Error::io(&config_path, e))?;
    let config: C = serde_json::from_str(&text).map_err(|e| Error::schema(Location::file(&config_path), format!("not a config this backbone reads: {e}")))?;
    let weights: PathBuf = dir.join("model.safetensors");
    let tensors = candle_core::safetensors::load(&weights, &Device::Cpu).map_err(|e| Error::model(&weights, e))?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    Ok((config, vb, Preprocessor::load(dir)?))
}

/// The patch grid and token width (`hidden_size`) of a ViT model directory for frames of
/// `height x width`, from `config.json` and `preprocessor_config.json` alone.
pub(crate) fn token_shape(dir: &Path, height: usize, width: usize, name: &str) -> Result<(TokenGrid, usize)> {
    #[derive(serde::Deserialize)]
    struct Shape {
        hidden_size: usize,
        patch_size: usize,
    }
    let config_path = dir.join("config.json");
    let text = std::fs::read_to_string(&config_path).map_err(|e| Error::io(&config_path, e))?;
    let shape: Shape =
        serde_json::from_str(&text).map_err(|e| Error::schema(Location::file(&config_path), format!("not a config this backbone reads: {e}")))?;
    check_sizes(&config_path, &[("hidden_size", shape.hidden_size), ("patch_size", shape.patch_size)])?;
    let ([h, w], view) = Preprocessor::load(dir)?.geometry(height, width)?;
    Ok((patch_grid(h, w, shape.patch_size, view, name)?, shape.hidden_size))
}

/// Checks the sizes a ViT config must give as at least 1 (a zero would divide by zero or
/// build empty layers), naming the first that does not.
pub(crate) fn check_sizes(config_path: &Path, sizes: &[(&str, usize)]) -> Result<()> {
    match sizes.iter().find(|(_, v)| *v == 0) {
        Some((key, _)) => Err(Error::schema(Location::file(config_path), format!("{key} must be at least 1"))),
        None => Ok(()),
    }
}

/// A weight-loading error naming the directory and the missing or misshapen key.
pub(crate) fn weights(dir: &Path) -> impl Fn(candle_core::Error) -> Error + '_ {
    move |e| Error::schema(Location::file(dir.join("model.safetensors")), e.to_string())
}

/// The model input `[B, 3, H, W]` of a batch of frames of one size.
pub(crate) fn model_input(preprocess: &Preprocessor, images: &[RgbImage], name: &str) -> Result<Tensor> {
    let ([h, w], _) = preprocess.geometry(images[0].height, images[0].width)?;
    let mut values = Vec::with_capacity(images.len() * 3 * h * w);
    for image in images {
        values.extend(preprocess.pixels(image)?);
    }
    Tensor::from_vec(values, (images.len(), 3, h, w), &Device::Cpu).map_err(|e| Error::Internal(format!("{name} input: {e}")))
}

/// The patch tokens `[B, patches, dim]` of a batch of frames: `forward` (the model, input
/// `[B, 3, H, W]` to last hidden state `[B, prefix + patches, dim]`) less the `prefix` class and
/// register tokens; `[0, 0, dim]` for no frames.
pub(crate) fn patch_tokens(
    preprocess: &Preprocessor,
    images: &[RgbImage],
    dim: usize,
    prefix: usize,
    name: &str,
    forward: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
) -> Result<Tensor> {
    if images.is_empty() {
        return Tensor::zeros((0, 0, dim), DType::F32, &Device::Cpu).map_err(candle(name));
    }
    let hidden = forward(&model_input(preprocess, images, name)?).map_err(candle(&format!("{name} forward")))?;
    let t = hidden.dim(1).map_err(candle(name))?;
    hidden.narrow(1, prefix, t - prefix).map_err(candle(name))
}

/// The patch grid of an `h x w` model input with patch `p`, over the frame region `view` the
/// input covers: the stride-p convolution drops a remainder, so the grid covers `(h / p) p`
/// rows of it.
pub(crate) fn patch_grid(h: usize, w: usize, p: usize, view: [f64; 4], name: &str) -> Result<TokenGrid> {
    if h < p || w < p {
        return Err(Error::Config(format!("{name}: a {h}x{w} model input is smaller than one {p}x{p} patch")));
    }
    let (gh, gw) = (h / p, w / p);
    let [x0, y0, x1, y1] = view;
    let view = [x0, y0, x0 + (x1 - x0) * (gw * p) as f64 / w as f64, y0 + (y1 - y0) * (gh * p) as f64 / h as f64];
    Ok(TokenGrid { grid: [gh, gw], view })
}

/// Where one layer's weights are: the q, k, v projections (and which have a bias), the output
/// projection, the MLP's up and down projections, and which have biases.
pub(crate) struct LayerKeys<'a> {
    pub qkv: [VarBuilder<'a>; 3],
    pub qkv_bias: [bool; 3],
    pub out: VarBuilder<'a>,
    pub out_bias: bool,
    pub up: VarBuilder<'a>,
    pub down: VarBuilder<'a>,
    pub mlp_bias: bool,
}

/// One pre-norm ViT layer with layer scale.
pub(crate) struct Layer {
    norm1: LayerNorm,
    qkv: [Linear; 3],
    out: Linear,
    scale1: Tensor,
    norm2: LayerNorm,
    up: Linear,
    down: Linear,
    scale2: Tensor,
}

/// A linear layer `input -> output`, with or without a bias.
fn linear(input: usize, output: usize, bias: bool, vb: VarBuilder) -> candle_core::Result<Linear> {
    if bias { candle_nn::linear(input, output, vb) } else { candle_nn::linear_no_bias(input, output, vb) }
}

impl Layer {
    /// Loads a layer: `norm1`, `norm2` and `layer_scale{1,2}.lambda1` under `layer`, the
    /// projections where `keys` says.
    pub fn load(layer: &VarBuilder, keys: LayerKeys, d: usize, hidden: usize, eps: f64) -> candle_core::Result<Self> {
        let [q, k, v] = keys.qkv;
        let [qb, kb, vb] = keys.qkv_bias;
        Ok(Self {
            norm1: candle_nn::layer_norm(d, eps, layer.pp("norm1"))?,
            qkv: [linear(d, d, qb, q)?, linear(d, d, kb, k)?, linear(d, d, vb, v)?],
            out: linear(d, d, keys.out_bias, keys.out)?,
            scale1: layer.get(d, "layer_scale1.lambda1")?,
            norm2: candle_nn::layer_norm(d, eps, layer.pp("norm2"))?,
            up: linear(d, hidden, keys.mlp_bias, keys.up)?,
            down: linear(hidden, d, keys.mlp_bias, keys.down)?,
            scale2: layer.get(d, "layer_scale2.lambda1")?,
        })
    }

    /// `[B, T, D] -> [B, T, D]`; `rope` rotates queries and keys `[B, heads, T, D / heads]`.
    pub fn forward(&self, x: &Tensor, heads: usize, rope: Option<Rope>) -> candle_core::Result<Tensor> {
        let a = attention(&self.norm1.forward(x)?, &self.qkv, &self.out, heads, rope)?;
        let x = (x + a.broadcast_mul(&self.scale1)?)?;
        let m = self.down.forward(&self.up.forward(&self.norm2.forward(&x)?)?.gelu_erf()?)?;
        x + m.broadcast_mul(&self.scale2)?
    }
}

/// A rotation of queries and keys `[B, heads, T, D / heads]` (DINOv3's 2D RoPE).
pub type Rope<'a> = &'a dyn Fn(&Tensor) -> candle_core::Result<Tensor>;

/// Multi-head self-attention of `x` `[B, T, D]` with `q, k, v` projections and an output
/// projection; `rope` rotates queries and keys (DINOv3) when given.
fn attention(x: &Tensor, qkv: &[Linear; 3], out: &Linear, heads: usize, rope: Option<Rope>) -> candle_core::Result<Tensor> {
    let (b, t, d) = x.dims3()?;
    let hd = d / heads;
    let split = |l: &Linear| l.forward(x)?.reshape((b, t, heads, hd))?.transpose(1, 2)?.contiguous();
    let (mut q, mut k, v) = (split(&qkv[0])?, split(&qkv[1])?, split(&qkv[2])?);
    if let Some(rope) = rope {
        q = rope(&q)?;
        k = rope(&k)?;
    }
    let scores = (q.matmul(&k.t()?)? * (hd as f64).powf(-0.5))?;
    let weights = candle_nn::ops::softmax_last_dim(&scores)?;
    out.forward(&weights.matmul(&v)?.transpose(1, 2)?.reshape((b, t, d))?)
}
