//! DINOv2 (Oquab et al. 2023) as a frozen backbone: a ViT loading a Hugging Face
//! `transformers` `Dinov2Model` directory (`config.json`, `model.safetensors`,
//! `preprocessor_config.json`), with the model's own preprocessing. Golden-tested against
//! `transformers` on a tiny random model (`data/golden/make_dino_golden.py`).
//!
//! # Shapes
//! Frame -> preprocessed `[3, H, W]` -> patch embedding (`p x p` conv, stride `p`)
//! `[N, D]`, `N = (H/p)(W/p)` -> `[CLS] + patches` plus position embeddings (the trained
//! grid bicubically interpolated to `H/p x W/p`, as `transformers` does) -> layers
//! `x + ls1 * attn(ln1(x))`, `x + ls2 * mlp(ln2(x))` -> final layer norm -> the patch rows
//! `[N, D]` (the CLS row dropped).
//!
//! # Checkpoint keys
//! As the Hugging Face hub stores them: `embeddings.{cls_token, position_embeddings,
//! patch_embeddings.projection}`, `encoder.layer.{i}.{norm1, attention.attention.{query, key,
//! value}, attention.output.dense, layer_scale1.lambda1, norm2, mlp.{fc1, fc2},
//! layer_scale2.lambda1}`, `layernorm`.

use std::path::Path;

use candle_core::{Module, Tensor};
use candle_nn::LayerNorm;
use serde::Deserialize;

use super::preprocess::Preprocessor;
use super::vit::{Layer, LayerKeys, check_sizes, load_dir, patch_grid, patch_tokens, weights};
use super::{Backbone, RgbImage, TokenGrid};
use crate::core::error::{Error, Location, Result};

/// The keys of a `Dinov2Model` `config.json` the forward pass needs.
#[derive(Debug, Clone, Deserialize)]
struct Dinov2Config {
    hidden_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    mlp_ratio: f64,
    patch_size: usize,
    layer_norm_eps: f64,
    hidden_act: String,
    #[serde(default)]
    use_swiglu_ffn: bool,
    #[serde(default = "yes")]
    qkv_bias: bool,
}

fn yes() -> bool {
    true
}

/// The DINOv2 backbone; see the module docs.
pub struct Dinov2 {
    config: Dinov2Config,
    preprocess: Preprocessor,
    patch_embed: candle_nn::Conv2d,
    cls: Tensor,
    /// `[P, D]`: the trained position grid (without the CLS row), P a square.
    positions: Tensor,
    cls_position: Tensor,
    layers: Vec<Layer>,
    norm: LayerNorm,
}

impl Dinov2 {
    /// Loads a Hugging Face `Dinov2Model` directory.
    pub fn load(dir: &Path) -> Result<Self> {
        let (config, vb, preprocess): (Dinov2Config, _, _) = load_dir(dir)?;
        let loc = || Location::file(dir.join("config.json"));
        if config.use_swiglu_ffn {
            return Err(Error::schema(loc(), "use_swiglu_ffn (ViT-g) is not supported"));
        }
        let sizes = [("hidden_size", config.hidden_size), ("num_attention_heads", config.num_attention_heads), ("patch_size", config.patch_size)];
        check_sizes(&dir.join("config.json"), &sizes)?;
        if config.hidden_act != "gelu" {
            return Err(Error::schema(loc(), format!("hidden_act '{}' is not supported (gelu)", config.hidden_act)));
        }
        if config.hidden_size % config.num_attention_heads != 0 {
            return Err(Error::schema(loc(), "hidden_size must be a multiple of num_attention_heads"));
        }
        let err = weights(dir);
        let (d, p) = (config.hidden_size, config.patch_size);
        let e = vb.pp("embeddings");
        let conv = candle_nn::Conv2dConfig { stride: p, ..Default::default() };
        let patch_embed = candle_nn::conv2d(3, d, p, conv, e.pp("patch_embeddings.projection")).map_err(&err)?;
        let cls = e.get((1, 1, d), "cls_token").map_err(&err)?;
        let all = e.get_unchecked("position_embeddings").map_err(&err)?;
        let n = match all.dims() {
            [1, rows, width] if *rows > 1 && *width == d => rows - 1,
            dims => {
                let at = Location::file(dir.join("model.safetensors")).column("embeddings.position_embeddings");
                return Err(Error::schema(at, format!("shape {dims:?}, expected [1, 1 + positions, {d}] with at least one position")));
            }
        };
        let cls_position = all.narrow(1, 0, 1).map_err(&err)?;
        let positions = all.narrow(1, 1, n).and_then(|t| t.reshape((n, d))).map_err(&err)?;
        let eps = config.layer_norm_eps;
        let hidden = (d as f64 * config.mlp_ratio) as usize;
        let layers = (0..config.num_hidden_layers)
            .map(|i| {
                let l = vb.pp(format!("encoder.layer.{i}"));
                let a = l.pp("attention.attention");
                let keys = LayerKeys {
                    qkv: [a.pp("query"), a.pp("key"), a.pp("value")],
                    qkv_bias: [config.qkv_bias; 3],
                    out: l.pp("attention.output.dense"),
                    out_bias: true,
                    up: l.pp("mlp.fc1"),
                    down: l.pp("mlp.fc2"),
                    mlp_bias: true,
                };
                Layer::load(&l, keys, d, hidden, eps)
            })
            .collect::<candle_core::Result<Vec<_>>>()
            .map_err(&err)?;
        let norm = candle_nn::layer_norm(d, eps, vb.pp("layernorm")).map_err(&err)?;
        Ok(Self { config, preprocess, patch_embed, cls, positions, cls_position, layers, norm })
    }

    /// The model's last hidden state (after the final layer norm) for an input `[B, 3, H, W]`:
    /// `[B, 1 + N, D]`.
    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let (b, _, h, w) = pixels.dims4()?;
        let (p, d) = (self.config.patch_size, self.config.hidden_size);
        let (gh, gw) = (h / p, w / p);
        let patches = self.patch_embed.forward(pixels)?.flatten_from(2)?.transpose(1, 2)?;
        let positions = Tensor::cat(&[self.cls_position.clone(), interpolate_grid(&self.positions, gh, gw)?.unsqueeze(0)?], 1)?;
        let mut x = Tensor::cat(&[self.cls.expand((b, 1, d))?, patches], 1)?.broadcast_add(&positions)?;
        for layer in &self.layers {
            x = layer.forward(&x, self.config.num_attention_heads, None)?;
        }
        self.norm.forward(&x)
    }
}

/// PyTorch's `interpolate(mode="bicubic", align_corners=False)` (a = -0.75, borders clamped)
/// of a square `[P, D]` grid of embeddings to `rows x cols`; the grid itself when it fits.
fn interpolate_grid(grid: &Tensor, rows: usize, cols: usize) -> candle_core::Result<Tensor> {
    let (n, d) = grid.dims2()?;
    let side = (n as f64).sqrt().round() as usize;
    if side * side != n {
        candle_core::bail!("position embeddings: {n} positions are not a square grid");
    }
    if rows == side && cols == side {
        return Ok(grid.clone());
    }
    let values: Vec<f32> = grid.flatten_all()?.to_vec1()?;
    let taps = |out: usize| -> Vec<([usize; 4], [f64; 4])> {
        let scale = side as f64 / out as f64;
        (0..out)
            .map(|i| {
                let src = (i as f64 + 0.5) * scale - 0.5;
                let x0 = src.floor();
                let t = src - x0;
                let a = -0.75;
                let near = |x: f64| ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
                let far = |x: f64| ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
                let w = [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)];
                let idx = [-1.0, 0.0, 1.0, 2.0].map(|o| (x0 + o).clamp(0.0, side as f64 - 1.0) as usize);
                (idx, w)
            })
            .collect()
    };
    let (ty, tx) = (taps(rows), taps(cols));
    let mut out = vec![0f32; rows * cols * d];
    for (r, (iy, wy)) in ty.iter().enumerate() {
        for (c, (ix, wx)) in tx.iter().enumerate() {
            for ch in 0..d {
                let mut v = 0.0f64;
                for (a, &y) in iy.iter().enumerate() {
                    for (b, &x) in ix.iter().enumerate() {
                        v += wy[a] * wx[b] * f64::from(values[(y * side + x) * d + ch]);
                    }
                }
                out[(r * cols + c) * d + ch] = v as f32;
            }
        }
    }
    Tensor::from_vec(out, (rows * cols, d), grid.device())
}

impl Backbone for Dinov2 {
    fn name(&self) -> &str {
        "dinov2"
    }
    fn dim(&self) -> usize {
        self.config.hidden_size
    }
    fn grid(&self, height: usize, width: usize) -> Result<TokenGrid> {
        let ([h, w], view) = self.preprocess.geometry(height, width)?;
        patch_grid(h, w, self.config.patch_size, view, "dinov2")
    }
    fn tokens(&self, images: &[RgbImage]) -> Result<Tensor> {
        patch_tokens(&self.preprocess, images, self.dim(), 1, "dinov2", |pixels| self.forward(pixels))
    }
}
