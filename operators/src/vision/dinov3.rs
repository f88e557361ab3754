//! DINOv3 (Siméoni et al. 2025) as a frozen backbone: a ViT with register tokens and 2D
//! rotary position embedding, loading a Hugging Face `transformers` `DINOv3ViTModel`
//! directory, with the model's own preprocessing. Golden-tested against `transformers` on a
//! tiny random model (`data/golden/make_dino_golden.py`).
//!
//! # Shapes
//! Frame -> preprocessed `[3, H, W]` -> patch embedding (`p x p` conv, stride `p`, p = 16 in
//! the released models) `[N, D]` -> `[CLS] + R registers + patches` -> layers whose attention
//! rotates the patch rows of queries and keys by RoPE (patch centres in [-1, 1], periods
//! `rope_theta^(4k / head_dim)`) -> final layer norm -> the patch rows `[N, D]`.
//!
//! # Checkpoint keys
//! `embeddings.{cls_token, register_tokens, patch_embeddings}`, `layer.{i}.{norm1,
//! attention.{q,k,v,o}_proj, layer_scale1.lambda1, norm2, mlp.{up,down}_proj,
//! layer_scale2.lambda1}`, `norm`.

use std::path::Path;

use candle_core::{D, Device, Module, Tensor};
use candle_nn::LayerNorm;
use serde::Deserialize;

use super::preprocess::Preprocessor;
use super::vit::{Layer, LayerKeys, check_sizes, load_dir, patch_grid, patch_tokens, weights};
use super::{Backbone, RgbImage, TokenGrid};
use crate::core::error::{Error, Location, Result};

/// The keys of a `DINOv3ViTModel` `config.json` the forward pass needs.
#[derive(Debug, Clone, Deserialize)]
struct Dinov3Config {
    hidden_size: usize,
    intermediate_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    hidden_act: String,
    layer_norm_eps: f64,
    rope_theta: f64,
    patch_size: usize,
    query_bias: bool,
    key_bias: bool,
    value_bias: bool,
    proj_bias: bool,
    mlp_bias: bool,
    #[serde(default)]
    use_gated_mlp: bool,
    #[serde(default)]
    num_register_tokens: usize,
}

/// The DINOv3 backbone; see the module docs.
pub struct Dinov3 {
    config: Dinov3Config,
    preprocess: Preprocessor,
    patch_embed: candle_nn::Conv2d,
    /// `[1, 1 + R, D]`: CLS and register tokens.
    prefix: Tensor,
    layers: Vec<Layer>,
    norm: LayerNorm,
}

impl Dinov3 {
    /// Loads a Hugging Face `DINOv3ViTModel` directory.
    pub fn load(dir: &Path) -> Result<Self> {
        let (config, vb, preprocess): (Dinov3Config, _, _) = load_dir(dir)?;
        let loc = || Location::file(dir.join("config.json"));
        if config.use_gated_mlp {
            return Err(Error::schema(loc(), "use_gated_mlp (the 7B model) is not supported"));
        }
        let sizes = [("hidden_size", config.hidden_size), ("num_attention_heads", config.num_attention_heads), ("patch_size", config.patch_size)];
        check_sizes(&dir.join("config.json"), &sizes)?;
        if config.hidden_act != "gelu" {
            return Err(Error::schema(loc(), format!("hidden_act '{}' is not supported (gelu)", config.hidden_act)));
        }
        if config.hidden_size % (4 * config.num_attention_heads) != 0 {
            return Err(Error::schema(loc(), "the head width must be a multiple of 4 (2D RoPE)"));
        }
        let err = weights(dir);
        let (d, p) = (config.hidden_size, config.patch_size);
        let e = vb.pp("embeddings");
        let conv = candle_nn::Conv2dConfig { stride: p, ..Default::default() };
        let patch_embed = candle_nn::conv2d(3, d, p, conv, e.pp("patch_embeddings")).map_err(&err)?;
        let cls = e.get((1, 1, d), "cls_token").map_err(&err)?;
        let prefix = if config.num_register_tokens > 0 {
            let registers = e.get((1, config.num_register_tokens, d), "register_tokens").map_err(&err)?;
            Tensor::cat(&[cls, registers], 1).map_err(&err)?
        } else {
            cls
        };
        let eps = config.layer_norm_eps;
        let layers = (0..config.num_hidden_layers)
            .map(|i| {
                let l = vb.pp(format!("layer.{i}"));
                let a = l.pp("attention");
                let keys = LayerKeys {
                    qkv: [a.pp("q_proj"), a.pp("k_proj"), a.pp("v_proj")],
                    qkv_bias: [config.query_bias, config.key_bias, config.value_bias],
                    out: a.pp("o_proj"),
                    out_bias: config.proj_bias,
                    up: l.pp("mlp.up_proj"),
                    down: l.pp("mlp.down_proj"),
                    mlp_bias: config.mlp_bias,
                };
                Layer::load(&l, keys, d, config.intermediate_size, eps)
            })
            .collect::<candle_core::Result<Vec<_>>>()
            .map_err(&err)?;
        let norm = candle_nn::layer_norm(d, eps, vb.pp("norm")).map_err(&err)?;
        Ok(Self { config, preprocess, patch_embed, prefix, layers, norm })
    }

    /// `cos` and `sin` `[N, head_dim]` of the RoPE angles for a `rows x cols` patch grid.
    fn rope_tables(&self, rows: usize, cols: usize) -> candle_core::Result<(Tensor, Tensor)> {
        let hd = self.config.hidden_size / self.config.num_attention_heads;
        let inv_freq: Vec<f64> = (0..hd / 4).map(|k| 1.0 / self.config.rope_theta.powf(4.0 * k as f64 / hd as f64)).collect();
        let centre = |i: usize, n: usize| 2.0 * ((i as f64 + 0.5) / n as f64) - 1.0;
        let (mut cos, mut sin) = (Vec::with_capacity(rows * cols * hd), Vec::with_capacity(rows * cols * hd));
        for r in 0..rows {
            for c in 0..cols {
                // (y frequencies, x frequencies), tiled twice: the rotate-half layout.
                let angles: Vec<f64> =
                    [centre(r, rows), centre(c, cols)].iter().flat_map(|&u| inv_freq.iter().map(move |f| 2.0 * std::f64::consts::PI * u * f)).collect();
                for _ in 0..2 {
                    cos.extend(angles.iter().map(|a| a.cos() as f32));
                    sin.extend(angles.iter().map(|a| a.sin() as f32));
                }
            }
        }
        Ok((Tensor::from_vec(cos, (rows * cols, hd), &Device::Cpu)?, Tensor::from_vec(sin, (rows * cols, hd), &Device::Cpu)?))
    }

    /// The last hidden state (after the final layer norm) for an input `[B, 3, H, W]`:
    /// `[B, 1 + R + N, D]`.
    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let (b, _, h, w) = pixels.dims4()?;
        let p = self.config.patch_size;
        let (gh, gw) = (h / p, w / p);
        let patches = self.patch_embed.forward(pixels)?.flatten_from(2)?.transpose(1, 2)?;
        let (_, prefix, d) = self.prefix.dims3()?;
        let mut x = Tensor::cat(&[self.prefix.expand((b, prefix, d))?, patches], 1)?;
        let (cos, sin) = self.rope_tables(gh, gw)?;
        let n = gh * gw;
        // Rotates the patch rows of `[B, heads, T, hd]`; the CLS and register rows stay.
        let rope = |t: &Tensor| -> candle_core::Result<Tensor> {
            let hd = t.dim(D::Minus1)?;
            let (head, rows) = (t.narrow(2, 0, prefix)?, t.narrow(2, prefix, n)?);
            let half = Tensor::cat(&[rows.narrow(D::Minus1, hd / 2, hd / 2)?.neg()?, rows.narrow(D::Minus1, 0, hd / 2)?], D::Minus1)?;
            let rotated = (rows.broadcast_mul(&cos)? + half.broadcast_mul(&sin)?)?;
            Tensor::cat(&[head, rotated], 2)
        };
        for layer in &self.layers {
            x = layer.forward(&x, self.config.num_attention_heads, Some(&rope))?;
        }
        self.norm.forward(&x)
    }
}

impl Backbone for Dinov3 {
    fn name(&self) -> &str {
        "dinov3"
    }
    fn dim(&self) -> usize {
        self.config.hidden_size
    }
    fn grid(&self, height: usize, width: usize) -> Result<TokenGrid> {
        let ([h, w], view) = self.preprocess.geometry(height, width)?;
        patch_grid(h, w, self.config.patch_size, view, "dinov3")
    }
    fn tokens(&self, images: &[RgbImage]) -> Result<Tensor> {
        patch_tokens(&self.preprocess, images, self.dim(), 1 + self.config.num_register_tokens, "dinov3", |pixels| self.forward(pixels))
    }
}
