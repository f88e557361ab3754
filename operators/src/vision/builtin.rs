//! The built-in backbone: a seeded, frozen convolutional patch encoder that needs no
//! downloaded weights. Random convolutional features keep what a patch looks like (a random
//! projection of its pixels preserves distances) and, through a 3x3 mixing layer, a little of
//! its neighbourhood; that is enough for a workspace model to reconstruct which patch it saw.
//!
//! # Shapes
//! Frames `[B, H, W, 3]` u8 -> normalized `[B, 3, H, W]` -> patch embedding (a `p x p`
//! convolution with stride `p`, as a matmul over patchified pixels) `[B, P, D]` -> GELU ->
//! `h + GELU(conv3x3(h))` on the `H/p x W/p` grid -> per-token layer norm (no affine) ->
//! `+ pe(row, col)` and layer norm again (with `position`): `[B, P, D]`, `P = (H/p) (W/p)`.
//!
//! `pe` is a fixed 2D sinusoidal embedding (the first D/2 components encode the patch's row,
//! the others its column, at geometric frequencies). Without it a token says what a patch looks
//! like but not where it is, so a workspace model taught to reconstruct an object's patch need
//! not learn which patch held it; DINO's tokens carry their position through learned position
//! embeddings. (It is patch-coarse: on BalanceBar it did not tell the workspace token where
//! the bar lies along its axis; README, "Why Wksp does not remember on BalanceBar", item 9.)
//!
//! Weights are drawn from (seed, layer name) by `models::seeded_init`, so the same config
//! gives the same tokens on every machine.

use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::VarMap;
use candle_nn::init::Init;
use serde::{Deserialize, Serialize};

use super::{Backbone, RgbImage, TokenGrid, candle};
use crate::core::error::{Error, Result};
use crate::models::seeded_init::SeededVarMap;

/// Built-in backbone parameters.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BuiltinConfig {
    /// Patch side in pixels (frames must be a multiple of it).
    pub patch_size: usize,
    /// Token width.
    pub dim: usize,
    /// Seed of the frozen weights.
    pub seed: u64,
    /// Add the position embedding (false: none, what a config written before it reads as).
    #[serde(default)]
    pub position: bool,
}

impl Default for BuiltinConfig {
    fn default() -> Self {
        Self { patch_size: 8, dim: 64, seed: 0, position: true }
    }
}

/// The built-in backbone; see the module docs.
pub struct BuiltinBackbone {
    config: BuiltinConfig,
    /// `[3 p p, D]`, rows in (channel, dy, dx) order.
    embed: Tensor,
    /// `[D, D, 3, 3]`.
    mix: candle_nn::Conv2d,
}

/// Per-channel normalization of [0, 1] pixels (ImageNet's statistics).
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

impl BuiltinBackbone {
    /// Draws the frozen weights.
    pub fn new(config: BuiltinConfig) -> Result<Self> {
        if config.patch_size == 0 || config.dim == 0 {
            return Err(Error::Config("builtin backbone: patch_size and dim must be at least 1".into()));
        }
        if config.position && config.dim < 4 {
            return Err(Error::Config(format!("builtin backbone: the position embedding needs dim >= 4, got {}", config.dim)));
        }
        let (p, d) = (config.patch_size, config.dim);
        let vb = SeededVarMap::builder(&VarMap::new(), config.seed, &Device::Cpu);
        let normal = |fan_in: usize| Init::Randn { mean: 0.0, stdev: (1.0 / fan_in as f64).sqrt() };
        let err = candle("builtin backbone weights");
        // Frozen: detached, so tokens carry no graph back to the weights.
        let embed = vb.get_with_hints((3 * p * p, d), "embed", normal(3 * p * p)).map_err(&err)?.detach();
        let mix_weight = vb.get_with_hints((d, d, 3, 3), "mix", normal(9 * d)).map_err(&err)?.detach();
        let mix = candle_nn::Conv2d::new(mix_weight, None, candle_nn::Conv2dConfig { padding: 1, ..Default::default() });
        Ok(Self { config, embed, mix })
    }

    /// Patchified, normalized pixels `[B * P, 3 p p]` in (channel, dy, dx) order.
    fn patches(&self, images: &[RgbImage], grid: &TokenGrid) -> Vec<f32> {
        let p = self.config.patch_size;
        let [rows, cols] = grid.grid;
        let width = images[0].width;
        let mut out = Vec::with_capacity(images.len() * rows * cols * 3 * p * p);
        for image in images {
            for r in 0..rows {
                for c in 0..cols {
                    for ch in 0..3 {
                        for dy in 0..p {
                            let row = (r * p + dy) * width;
                            for dx in 0..p {
                                let v = f32::from(image.pixels[(row + c * p + dx) * 3 + ch]) / 255.0;
                                out.push((v - MEAN[ch]) / STD[ch]);
                            }
                        }
                    }
                }
            }
        }
        out
    }
}

impl Backbone for BuiltinBackbone {
    fn name(&self) -> &str {
        "builtin"
    }
    fn dim(&self) -> usize {
        self.config.dim
    }
    fn grid(&self, height: usize, width: usize) -> Result<TokenGrid> {
        let p = self.config.patch_size;
        if height == 0 || width == 0 || !height.is_multiple_of(p) || !width.is_multiple_of(p) {
            return Err(Error::Config(format!(
                "builtin backbone: a {height}x{width} frame is not a whole number of {p}x{p} patches (set patch_size to a divisor of both)"
            )));
        }
        Ok(TokenGrid::full([height / p, width / p]))
    }
    fn tokens(&self, images: &[RgbImage]) -> Result<Tensor> {
        let Some(first) = images.first() else {
            return Tensor::zeros((0, 0, self.config.dim), DType::F32, &Device::Cpu).map_err(candle("builtin backbone"));
        };
        let grid = self.grid(first.height, first.width)?;
        let [rows, cols] = grid.grid;
        let (b, p, d) = (images.len(), self.config.patch_size, self.config.dim);
        let err = candle("builtin backbone");
        let pixels = Tensor::from_vec(self.patches(images, &grid), (b * rows * cols, 3 * p * p), &Device::Cpu).map_err(&err)?;
        let h = pixels.matmul(&self.embed).and_then(|h| h.gelu_erf()).map_err(&err)?;
        // [B P, D] -> [B, D, rows, cols] for the 3x3 mixing.
        let grid_major = h.reshape((b, rows, cols, d)).and_then(|h| h.permute((0, 3, 1, 2))).and_then(|h| h.contiguous()).map_err(&err)?;
        let mixed = self.mix.forward(&grid_major).and_then(|m| m.gelu_erf()).and_then(|m| m + &grid_major).map_err(&err)?;
        let tokens = mixed.permute((0, 2, 3, 1)).and_then(|t| t.reshape((b, rows * cols, d))).map_err(&err)?;
        let tokens = layer_norm(&tokens).map_err(&err)?;
        if !self.config.position {
            return Ok(tokens);
        }
        let pe = Tensor::from_vec(position_embedding(rows, cols, d), (1, rows * cols, d), &Device::Cpu).map_err(&err)?;
        tokens.broadcast_add(&pe).and_then(|t| layer_norm(&t)).map_err(err)
    }
}

/// `[rows · cols, d]`: row r, column c of the grid as `sin(r ω_k), cos(r ω_k)` in the first
/// half and the same of c in the second, `ω_k = 10000^(-4k/d)` (the transformer's sinusoids,
/// per axis as 2D ViT embeddings do).
fn position_embedding(rows: usize, cols: usize, d: usize) -> Vec<f32> {
    let half = d / 2;
    let axis = |v: usize, out: &mut Vec<f32>, width: usize| {
        for k in 0..width / 2 {
            let w = 10000f64.powf(-(2.0 * k as f64) / width as f64);
            out.push((v as f64 * w).sin() as f32);
            out.push((v as f64 * w).cos() as f32);
        }
        if width % 2 == 1 {
            out.push(0.0);
        }
    };
    let mut pe = Vec::with_capacity(rows * cols * d);
    for r in 0..rows {
        for c in 0..cols {
            axis(r, &mut pe, half);
            axis(c, &mut pe, d - half);
        }
    }
    pe
}

/// Layer norm over the last axis without affine parameters.
fn layer_norm(x: &Tensor) -> candle_core::Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred.broadcast_div(&(var + 1e-6)?.sqrt()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(width: usize, height: usize, f: impl Fn(usize, usize, usize) -> u8) -> RgbImage {
        let mut pixels = Vec::new();
        for y in 0..height {
            for x in 0..width {
                for c in 0..3 {
                    pixels.push(f(x, y, c));
                }
            }
        }
        RgbImage { pixels, width, height }
    }

    #[test]
    fn tokens_are_seeded_local_and_normalized() {
        let b = BuiltinBackbone::new(BuiltinConfig::default()).unwrap();
        let plain = image(32, 16, |_, _, c| [200, 30, 30][c]);
        // A bright square inside patch (row 1, col 2) only.
        let marked = image(32, 16, |x, y, c| if (16..24).contains(&x) && (8..16).contains(&y) { 255 } else { [200, 30, 30][c] });
        let t = b.tokens(&[plain.clone(), marked]).unwrap();
        assert_eq!(t.dims(), &[2, 8, 64]);
        let t: Vec<Vec<Vec<f32>>> = t.to_vec3().unwrap();
        let moved: Vec<usize> = (0..8).filter(|&i| t[0][i].iter().zip(&t[1][i]).any(|(a, b)| (a - b).abs() > 1e-4)).collect();
        // The marked patch (index 1 * 4 + 2 = 6) and, through the 3x3 mix, its grid neighbours.
        assert!(moved.contains(&6), "{moved:?}");
        assert!(moved.iter().all(|&i| [1, 2, 3, 5, 6, 7].contains(&i)), "{moved:?}");
        let row = &t[0][0];
        let mean = row.iter().sum::<f32>() / 64.0;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 64.0;
        assert!(mean.abs() < 1e-4 && (var - 1.0).abs() < 1e-3, "{mean} {var}");
        let again = BuiltinBackbone::new(BuiltinConfig::default()).unwrap().tokens(std::slice::from_ref(&plain)).unwrap().to_vec3::<f32>().unwrap();
        assert_eq!(again[0], t[0]);
        let other = BuiltinBackbone::new(BuiltinConfig { seed: 1, ..Default::default() }).unwrap().tokens(&[plain]).unwrap().to_vec3::<f32>().unwrap();
        assert_ne!(other[0], t[0]);
        assert!(b.grid(30, 32).unwrap_err().to_string().contains("30x32"));
    }

    #[test]
    fn position_tells_identical_patches_apart_and_old_configs_read_without_it() {
        let plain = image(32, 16, |_, _, c| [200, 30, 30][c]);
        let tokens = |position: bool| {
            let b = BuiltinBackbone::new(BuiltinConfig { position, ..Default::default() }).unwrap();
            b.tokens(std::slice::from_ref(&plain)).unwrap().to_vec3::<f32>().unwrap().remove(0)
        };
        let gap = |t: &[Vec<f32>], i: usize, j: usize| t[i].iter().zip(&t[j]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        // Patches 5 and 6 (row 1, columns 1 and 2) see the same pixels and neighbours.
        let (without, with) = (tokens(false), tokens(true));
        assert!(gap(&without, 5, 6) < 1e-4, "{}", gap(&without, 5, 6));
        assert!(gap(&with, 5, 6) > 0.1, "{}", gap(&with, 5, 6));
        let old: BuiltinConfig = serde_json::from_str(r#"{"patch_size": 8, "dim": 64, "seed": 0}"#).unwrap();
        assert!(!old.position && BuiltinConfig::default().position);
        assert!(BuiltinBackbone::new(BuiltinConfig { dim: 2, ..Default::default() }).is_err());
    }
}
