//! The workspace encoder's image pooler: one learned query attends over a frame's patch tokens,
//! computed without ever projecting the patches.
//!
//! # Definition
//! For a frame's patches `x_p` (`F` wide), `kv_p = W_p x_p + b_p` (`obs_proj`), the query
//! `q = W_q s + b_q` of the learned `s` (`pooler.query`), and per head h (width `d = D/H`)
//! `a_h = softmax_p(q_h · (W_k kv_p + b_k)_h / √d)`, the output is
//! `o(concat_h Σ_p a_{h,p} (W_v kv_p + b_v)_h)`: multi-head attention of one query over the
//! projected patches (`transformer::Attention` on `obs_proj`'s output).
//!
//! # Why it is computed differently
//! That reading materializes three `[N, P, D]` projections per batch and, in backward, their
//! gradients plus the gradient of the frozen patches themselves (candle differentiates every
//! input of an op, tracked or not): for a batch of 16 BalanceBar episodes, 2128 frames x 64
//! patches, most of an encoder step. Both maps are linear in `x_p`, so they fold:
//! - scores: `q_h · (W_k kv_p + b_k)_h = x_p · u_h + c_h` with `u_h = W_pᵀ W_{k,h}ᵀ q_h` and a
//!   `c_h` equal for every patch, which softmax cancels;
//! - values: the weights sum to one, so `Σ_p a_{h,p} (W_v kv_p + b_v)_h
//!   = W_{v,h} (W_p y_h + b_p) + b_{v,h}` with `y_h = Σ_p a_{h,p} x_p`.
//!
//! [`pool_patches`] computes `y` from `x` and `U = [u_1 .. u_H] / √d` in one fused pass each
//! way; everything after it is `[N, H, ·]`. The tests check values and gradients against the
//! projected reading.
//!
//! # Shapes and keys
//! `[N, P, F] -> [N, D]`. Keys (under the encoder's `VarBuilder`): `obs_proj.{weight,bias}`,
//! `pooler.query` `[1, 1, D]`, `pooler.attn.{q,v,o}.{weight,bias}`, `pooler.attn.k.weight`:
//! those of `transformer::Attention` but for the key bias, which softmax cancels (its gradient
//! is zero), so it is not a parameter; checkpoints that hold one load and ignore it.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;

use super::fused::f32_slice;
use super::linear::{Linear, linear, linear_no_bias, repeat_rows};

/// The pooler; see the module docs.
#[derive(Debug, Clone)]
pub struct AttentionPooler {
    proj: Linear,
    query: Tensor,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

impl AttentionPooler {
    /// Patches `patch_dim` wide pooled into one `dim`-wide token with `heads` heads, at the
    /// encoder's `vb` (keys in the module docs).
    pub fn new(patch_dim: usize, dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        if heads == 0 || !dim.is_multiple_of(heads) {
            candle_core::bail!("pooler width {dim} is not divisible by {heads} heads");
        }
        let attn = vb.pp("pooler.attn");
        Ok(Self {
            proj: linear(patch_dim, dim, vb.pp("obs_proj"))?,
            query: vb.get_with_hints((1, 1, dim), "pooler.query", Init::Randn { mean: 0.0, stdev: 0.02 })?,
            q: linear(dim, dim, attn.pp("q"))?,
            k: linear_no_bias(dim, dim, attn.pp("k"))?,
            v: linear(dim, dim, attn.pp("v"))?,
            o: linear(dim, dim, attn.pp("o"))?,
            heads,
        })
    }

    /// `U` `[F, H]`: column h is `W_pᵀ W_{k,h}ᵀ q_h / √d`.
    fn score_directions(&self) -> Result<Tensor> {
        let d = self.query.elem_count();
        let head = d / self.heads;
        let q = self.q.forward(&self.query.reshape((1, d))?)?.reshape((d, 1))?;
        // q placed block-diagonally: column h holds q_h in its head's rows, zeros elsewhere.
        let in_head: Vec<f32> = (0..d).flat_map(|i| (0..self.heads).map(move |h| if i / head == h { 1.0 } else { 0.0 })).collect();
        let blocks = Tensor::from_vec(in_head, (d, self.heads), q.device())?.broadcast_mul(&q)?;
        let kq = self.k.weight().t()?.matmul(&blocks)?; // [D, H]
        self.proj.weight().t()?.matmul(&kq)? / (head as f64).sqrt()
    }
}

impl Module for AttentionPooler {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, _, f) = x.dims3()?;
        let d = self.query.elem_count();
        let (h, head) = (self.heads, d / self.heads);
        let y = pool_patches(x, &self.score_directions()?)?; // [N, H, F]
        let kv = self.proj.forward(&y.reshape((n * h, f))?)?.reshape((n, h, d))?; // W_p y_h + b_p
        // Head h's value rows of W_v applied to head h's pooled patch: [H, N, D] x [H, D, d].
        let w_v = self.v.weight().reshape((h, head, d))?.transpose(1, 2)?.contiguous()?;
        let values = kv.transpose(0, 1)?.contiguous()?.matmul(&w_v)?.transpose(0, 1)?.reshape((n, d))?;
        let values = match self.v.bias() {
            Some(b) => (values + repeat_rows(b, n)?)?,
            None => values,
        };
        self.o.forward(&values)
    }
}

/// `y[n, h] = Σ_p softmax_p(x[n] u_h)_p x[n, p]`: patches `x` `[N, P, F]` pooled by the score
/// directions `u` `[F, H]` into `[N, H, F]` (f32, CPU), gradients to both inputs.
pub fn pool_patches(x: &Tensor, u: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&u.contiguous()?, PoolPatches)
}

struct PoolPatches;

/// Dimensions of a pooling: N frames, P patches, F patch width, H heads.
#[derive(Clone, Copy)]
struct Dims {
    n: usize,
    p: usize,
    f: usize,
    h: usize,
}

impl Dims {
    fn of(x: &Layout, u: &Layout) -> Result<Self> {
        let (n, p, f) = x.shape().dims3()?;
        let (fu, h) = u.shape().dims2()?;
        if fu != f || p == 0 {
            candle_core::bail!("pool_patches: patches {:?} against score directions {:?}", x.shape(), u.shape());
        }
        Ok(Self { n, p, f, h })
    }
}

/// The attention weights `a` `[P, H]` of one frame `x` `[P, F]`.
fn weights(x: &[f32], u: &[f32], dims: Dims) -> Vec<f32> {
    let Dims { p, f, h, .. } = dims;
    let mut a = vec![0f32; p * h];
    for (row, scores) in x.chunks(f).zip(a.chunks_mut(h)) {
        for (fi, &xv) in row.iter().enumerate() {
            for (s, &uv) in scores.iter_mut().zip(&u[fi * h..(fi + 1) * h]) {
                *s += xv * uv;
            }
        }
    }
    for head in 0..h {
        let max = (0..p).map(|i| a[i * h + head]).fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0;
        for i in 0..p {
            let e = (a[i * h + head] - max).exp();
            a[i * h + head] = e;
            sum += e;
        }
        for i in 0..p {
            a[i * h + head] /= sum;
        }
    }
    a
}

impl CustomOp2 for PoolPatches {
    fn name(&self) -> &'static str {
        "pool-patches"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = Dims::of(l1, l2)?;
        let Dims { n, p, f, h } = dims;
        let (x, u) = (f32_slice(s1, l1, "pool_patches")?, f32_slice(s2, l2, "pool_patches")?);
        let mut y = vec![0f32; n * h * f];
        y.par_chunks_mut(h * f).zip(x.par_chunks(p * f)).for_each(|(out, frame)| {
            let a = weights(frame, u, dims);
            for (row, a_row) in frame.chunks(f).zip(a.chunks(h)) {
                for (head, &w) in a_row.iter().enumerate() {
                    out[head * f..(head + 1) * f].iter_mut().zip(row).for_each(|(o, &xv)| *o += w * xv);
                }
            }
        });
        Ok((CpuStorage::F32(y), Shape::from((n, h, f))))
    }

    fn bwd(&self, x: &Tensor, u: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        // The frozen patches get no gradient unless something upstream of them trains.
        let dx = if x.track_op() { Some(x.apply_op3_no_bwd(u, &grad, &PoolPatchesBackward { to_patches: true })?) } else { None };
        let du = x.apply_op3_no_bwd(u, &grad, &PoolPatchesBackward { to_patches: false })?;
        Ok((dx, Some(du)))
    }
}

/// From (x, u, g = dL/dy): dL/dx `[N, P, F]` or dL/du `[F, H]`. With `dA[p, h] = g_h · x_p`
/// and `dS = a ⊙ (dA − Σ_p a dA)`: `dx_p = Σ_h a_{p,h} g_h + Σ_h dS_{p,h} u_h`,
/// `du_h = Σ_{n,p} dS_{p,h} x_p`.
struct PoolPatchesBackward {
    to_patches: bool,
}

impl CustomOp3 for PoolPatchesBackward {
    fn name(&self) -> &'static str {
        "pool-patches-backward"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = Dims::of(l1, l2)?;
        let Dims { n, p, f, h } = dims;
        let op = "pool_patches backward";
        let (x, u, g) = (f32_slice(s1, l1, op)?, f32_slice(s2, l2, op)?, f32_slice(s3, l3, op)?);
        if g.len() != n * h * f {
            candle_core::bail!("pool_patches backward: gradient {:?} for output [{n}, {h}, {f}]", l3.shape());
        }
        // dS of one frame, `[P, H]`, and its attention weights.
        let score_grad = |frame: &[f32], g: &[f32]| {
            let a = weights(frame, u, dims);
            let mut ds: Vec<f32> =
                frame.chunks(f).flat_map(|row| (0..h).map(move |head| row.iter().zip(&g[head * f..(head + 1) * f]).map(|(a, b)| a * b).sum::<f32>())).collect();
            for head in 0..h {
                let mean: f32 = (0..p).map(|i| a[i * h + head] * ds[i * h + head]).sum();
                for i in 0..p {
                    ds[i * h + head] = a[i * h + head] * (ds[i * h + head] - mean);
                }
            }
            (a, ds)
        };
        if self.to_patches {
            let mut dx = vec![0f32; n * p * f];
            dx.par_chunks_mut(p * f).zip(x.par_chunks(p * f)).zip(g.par_chunks(h * f)).for_each(|((out, frame), g)| {
                let (a, ds) = score_grad(frame, g);
                for (i, row) in out.chunks_mut(f).enumerate() {
                    for head in 0..h {
                        let (w, s) = (a[i * h + head], ds[i * h + head]);
                        for (fi, o) in row.iter_mut().enumerate() {
                            *o += w * g[head * f + fi] + s * u[fi * h + head];
                        }
                    }
                }
            });
            return Ok((CpuStorage::F32(dx), Shape::from((n, p, f))));
        }
        // Partial sums over blocks of a fixed number of frames, in parallel, then the blocks
        // added in order: the same bits on any number of threads (a rayon fold splits where
        // work stealing happens to, and float addition does not reassociate).
        const FRAMES_PER_BLOCK: usize = 8;
        let partials: Vec<Vec<f32>> = x
            .par_chunks(p * f * FRAMES_PER_BLOCK)
            .zip(g.par_chunks(h * f * FRAMES_PER_BLOCK))
            .map(|(frames, grads)| {
                let mut du = vec![0f32; f * h];
                for (frame, g) in frames.chunks(p * f).zip(grads.chunks(h * f)) {
                    let (_, ds) = score_grad(frame, g);
                    for (row, ds_row) in frame.chunks(f).zip(ds.chunks(h)) {
                        for (fi, &xv) in row.iter().enumerate() {
                            du[fi * h..(fi + 1) * h].iter_mut().zip(ds_row).for_each(|(o, &s)| *o += xv * s);
                        }
                    }
                }
                du
            })
            .collect();
        let mut du = vec![0f32; f * h];
        for part in partials {
            du.iter_mut().zip(part).for_each(|(a, b)| *a += b);
        }
        Ok((CpuStorage::F32(du), Shape::from((f, h))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::seeded_init::SeededVarMap;
    use crate::models::transformer::Attention;
    use candle_core::{Device, Var};
    use candle_nn::VarMap;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
    }

    #[test]
    fn the_folded_pooler_equals_attention_over_projected_patches_in_values_and_gradients() {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let vb = SeededVarMap::builder(&map, 3, &dev);
        let (f, d, heads) = (6, 8, 2);
        let pooler = AttentionPooler::new(f, d, heads, vb.clone()).unwrap();
        assert!(!map.data().lock().unwrap().contains_key("pooler.attn.k.bias"));
        // The projected reading over the same variables (the same keys, and a key bias).
        let proj = linear(f, d, vb.pp("obs_proj")).unwrap();
        let attn = Attention::new(d, heads, vb.pp("pooler.attn")).unwrap();
        let query = vb.get((1, 1, d), "pooler.query").unwrap();
        // A large query makes the attention far from uniform, so the scores matter.
        let query_var = map.data().lock().unwrap().get("pooler.query").unwrap().clone();
        query_var.set(&(query.clone() * 100.0).unwrap()).unwrap();
        let x = Var::randn(0f32, 1., (5, 7, f), &dev).unwrap();
        let n = 5;
        let projected = attn
            .forward(&repeat_rows(&query.reshape((1, d)).unwrap(), n).unwrap(), &proj.forward(x.as_tensor()).unwrap(), false)
            .unwrap()
            .reshape((n, d))
            .unwrap();
        let folded = pooler.forward(x.as_tensor()).unwrap();
        assert_eq!(folded.dims(), &[n, d]);
        assert!(max_diff(&folded, &projected) < 1e-4, "values differ by {}", max_diff(&folded, &projected));
        let weights = Tensor::randn(0f32, 1., (n, d), &dev).unwrap();
        let ga = (&folded * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (&projected * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, var) in map.data().lock().unwrap().iter() {
            let theirs = gb.get(var.as_tensor()).unwrap();
            match ga.get(var.as_tensor()) {
                Some(ours) => assert!(max_diff(ours, theirs) < 1e-3, "{name}: gradients differ by {}", max_diff(ours, theirs)),
                // Only the projected reading's key bias: softmax cancels it.
                None => {
                    assert_eq!(name, "pooler.attn.k.bias");
                    assert!(theirs.abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap() < 1e-3);
                }
            }
        }
        let (ours, theirs) = (ga.get(x.as_tensor()).unwrap(), gb.get(x.as_tensor()).unwrap());
        assert!(max_diff(ours, theirs) < 1e-3, "patch gradients differ by {}", max_diff(ours, theirs));
    }

    #[test]
    fn the_query_gradient_has_the_same_bits_on_any_number_of_threads() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (53, 6, 5), &dev).unwrap();
        let u = Var::randn(0f32, 1., (5, 2), &dev).unwrap();
        let w = Tensor::randn(0f32, 1., (53, 2, 5), &dev).unwrap();
        let gradient = |threads: usize| -> Vec<u32> {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let y = pool_patches(&x, u.as_tensor()).unwrap();
                let grads = (&y * &w).unwrap().sum_all().unwrap().backward().unwrap();
                grads.get(u.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect()
            })
        };
        let one = gradient(1);
        for threads in [2, 3, 4] {
            for _ in 0..5 {
                assert_eq!(gradient(threads), one, "{threads} threads");
            }
        }
    }

    #[test]
    fn frozen_patches_get_no_gradient() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (3, 4, 5), &dev).unwrap();
        let u = Var::randn(0f32, 1., (5, 2), &dev).unwrap();
        let grads = pool_patches(&x, u.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&x).is_none());
        assert_eq!(grads.get(u.as_tensor()).unwrap().dims(), &[5, 2]);
    }
}
