//! Scaled dot-product attention that never materializes the score matrix, forward and backward
//! (the algorithm of FlashAttention-2 and of PyTorch's CPU flash attention, at the granularity
//! of one query row).
//!
//! # Definition
//! For queries `q` `[B, H, Tq, d]`, keys and values `k`, `v` `[B, H, Tk, d]` and a scale `s`:
//! `out_i = Σ_j p_ij v_j` with `p_ij = softmax_j(s · q_i · k_j)`, over every key, or with
//! `causal` over keys `0..=Tk − Tq + i` (the cached ones and the new ones up to itself).
//!
//! # Why it is computed this way
//! Composed from candle ops, attention keeps `[B, H, Tq, Tk]` scores and probabilities alive
//! for backward and allocates as many again for their gradients: quadratic in the episode
//! length (a batch of 32 five-cube CubeDrop episodes, 3T = 1437 tokens and 4 heads, holds over
//! a gigabyte per layer and tensor). Here each query row's scores live in a scratch row of
//! `Tk` values while it is computed; forward saves only the output and each row's log-sum-exp
//! `lse_i = log Σ_j exp(s · q_i · k_j)`, and backward recomputes `p_ij = exp(s · q_i · k_j −
//! lse_i)` row by row, with `D_i = dO_i · out_i`:
//! `dS_ij = p_ij (dO_i · v_j − D_i)`, `dq_i = s Σ_j dS_ij k_j`, `dk_j = s Σ_i dS_ij q_i`,
//! `dv_j = Σ_i p_ij dO_i`. Masked keys are never visited. Memory is linear in T.
//!
//! Heads run on rayon's threads (each head's gradients are its own, so backward needs no
//! atomics); within a head the order of every sum is fixed, so results do not depend on the
//! thread count. f32 and f64 (the central-difference check); both contiguous.
//!
//! # Shapes
//! `q [B, H, Tq, d]`, `k`, `v [B, H, Tk, d]` -> `[B, H, Tq, d]`; with `causal`, `Tq ≤ Tk`.

use std::sync::OnceLock;

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor, WithDType};
use rayon::prelude::*;

/// Attention of `q` over `k` and `v` with scores scaled by `scale` (see the module docs).
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, causal: bool) -> Result<Tensor> {
    let dims = Dims::new(q.dims(), k.dims(), v.dims(), causal)?;
    if !matches!(q.dtype(), DType::F32 | DType::F64) || k.dtype() != q.dtype() || v.dtype() != q.dtype() {
        candle_core::bail!("attention: q, k and v must all be f32 or all f64, got {:?}, {:?}, {:?}", q.dtype(), k.dtype(), v.dtype());
    }
    q.contiguous()?.apply_op3(&k.contiguous()?, &v.contiguous()?, FlashAttention { dims, scale, causal, lse: OnceLock::new() })
}

/// Sizes: `heads` is B·H, every (batch item, head) pair.
#[derive(Debug, Clone, Copy)]
struct Dims {
    heads: usize,
    tq: usize,
    tk: usize,
    d: usize,
}

impl Dims {
    fn new(q: &[usize], k: &[usize], v: &[usize], causal: bool) -> Result<Self> {
        let [b, h, tq, d] = four(q, "queries")?;
        let [kb, kh, tk, kd] = four(k, "keys")?;
        if [kb, kh, kd] != [b, h, d] || v != k {
            candle_core::bail!("attention: queries {q:?}, keys {k:?} and values {v:?} do not fit ([B, H, Tq, d], [B, H, Tk, d] twice)");
        }
        if tq == 0 || tk == 0 || d == 0 {
            candle_core::bail!("attention: no queries, no keys or zero width (queries {q:?}, keys {k:?})");
        }
        if causal && tq > tk {
            candle_core::bail!("causal attention: {tq} queries over {tk} keys");
        }
        Ok(Self { heads: b * h, tq, tk, d })
    }

    /// Keys query row `i` sees.
    fn seen(&self, i: usize, causal: bool) -> usize {
        if causal { self.tk - self.tq + i + 1 } else { self.tk }
    }

    /// Whether the work is worth rayon's threads (a whole-episode batch is; a decoder's or a
    /// single replan's few small heads are not).
    fn parallel(&self) -> bool {
        self.heads > 1 && self.heads * self.tq * self.tk * self.d >= 1 << 16
    }
}

fn four(dims: &[usize], what: &str) -> Result<[usize; 4]> {
    dims.try_into().map_err(|_| candle_core::Error::Msg(format!("attention: {what} must be [B, H, T, d], got {dims:?}")))
}

/// The float types the kernel runs in (`max` comes from candle's `VecOps`).
trait Real: WithDType {
    const NEG_INFINITY: Self;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
}

impl Real for f32 {
    const NEG_INFINITY: Self = f32::NEG_INFINITY;
    fn exp(self) -> Self {
        f32::exp(self)
    }
    fn ln(self) -> Self {
        f32::ln(self)
    }
}

impl Real for f64 {
    const NEG_INFINITY: Self = f64::NEG_INFINITY;
    fn exp(self) -> Self {
        f64::exp(self)
    }
    fn ln(self) -> Self {
        f64::ln(self)
    }
}

/// The op: forward computes the output and keeps each row's log-sum-exp for backward.
struct FlashAttention {
    dims: Dims,
    scale: f64,
    causal: bool,
    lse: OnceLock<CpuStorage>,
}

impl CustomOp3 for FlashAttention {
    fn name(&self) -> &'static str {
        if self.causal { "causal-flash-attention" } else { "flash-attention" }
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (out, lse) = match s1 {
            CpuStorage::F32(_) => {
                let (o, lse) = forward::<f32>(self, slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
                (CpuStorage::F32(o), CpuStorage::F32(lse))
            }
            CpuStorage::F64(_) => {
                let (o, lse) = forward::<f64>(self, slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
                (CpuStorage::F64(o), CpuStorage::F64(lse))
            }
            _ => candle_core::bail!("attention: only f32 and f64 are supported"),
        };
        if self.lse.set(lse).is_err() {
            candle_core::bail!("attention: the op ran forward twice");
        }
        Ok((out, l1.shape().clone()))
    }

    fn bwd(&self, q: &Tensor, k: &Tensor, v: &Tensor, out: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let Some(lse) = self.lse.get() else { candle_core::bail!("attention: backward before forward") };
        let grad = grad.contiguous()?;
        // Read guards of all five at once: fine as long as nothing writes to them in place
        // meanwhile (candle's backward does not; aliased inputs, `attention(&x, &x, &x)`, take
        // a shared lock twice, which only a waiting writer could block).
        let read = [q, k, v, out, &grad].map(|t| t.storage_and_layout());
        let [dq, dk, dv] = match lse {
            CpuStorage::F32(lse) => tensors(backward::<f32>(self, &read, lse)?, [q, k, v])?,
            CpuStorage::F64(lse) => tensors(backward::<f64>(self, &read, lse)?, [q, k, v])?,
            _ => candle_core::bail!("attention: only f32 and f64 are supported"),
        };
        Ok((Some(dq), Some(dk), Some(dv)))
    }
}

/// Gradients as tensors of their inputs' shapes.
fn tensors<T: WithDType>(grads: [Vec<T>; 3], like: [&Tensor; 3]) -> Result<[Tensor; 3]> {
    let [dq, dk, dv] = grads;
    Ok([
        Tensor::from_vec(dq, like[0].shape(), like[0].device())?,
        Tensor::from_vec(dk, like[1].shape(), like[1].device())?,
        Tensor::from_vec(dv, like[2].shape(), like[2].device())?,
    ])
}

/// The values of a contiguous tensor's storage.
fn slice<'a, T: WithDType>(storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&storage.as_slice::<T>()?[start..end]),
        None => candle_core::bail!("attention: the inputs must be contiguous"),
    }
}

/// `kt [d, n]` from the first `n` rows of `x [_, d]`, so a query's scores over keys are `d`
/// passes over contiguous rows (vectorized), not `n` dot products of `d` numbers.
fn transpose_into<T: Real>(x: &[T], n: usize, d: usize, kt: &mut Vec<T>) {
    kt.clear();
    kt.resize(n * d, T::zero());
    for (j, row) in x.chunks_exact(d).take(n).enumerate() {
        for (c, &value) in row.iter().enumerate() {
            kt[c * n + j] = value;
        }
    }
}

/// `s[j] = scale · Σ_c x[c] · kt[c, j]` for the first `s.len()` of the `n` keys.
fn scores<T: Real>(x: &[T], kt: &[T], n: usize, scale: T, s: &mut [T]) {
    s.iter_mut().for_each(|v| *v = T::zero());
    for (&xc, column) in x.iter().zip(kt.chunks_exact(n)) {
        for (v, &k) in s.iter_mut().zip(column) {
            *v += xc * k;
        }
    }
    s.iter_mut().for_each(|v| *v *= scale);
}

/// `y += a · x`.
fn axpy<T: Real>(a: T, x: &[T], y: &mut [T]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += a * x;
    }
}

/// Runs `f(head, scratch, outputs…)` over every head, on rayon's threads when it pays.
fn per_head<T: Real, O: Send>(dims: Dims, outputs: Vec<O>, f: impl Fn(usize, &mut Scratch<T>, O) + Sync) {
    if dims.parallel() {
        outputs.into_par_iter().enumerate().for_each_init(Scratch::default, |scratch, (h, o)| f(h, scratch, o));
    } else {
        let mut scratch = Scratch::default();
        outputs.into_iter().enumerate().for_each(|(h, o)| f(h, &mut scratch, o));
    }
}

/// One thread's rows: transposed keys and values, and a query's scores and score gradients.
struct Scratch<T> {
    kt: Vec<T>,
    vt: Vec<T>,
    s: Vec<T>,
    ds: Vec<T>,
}

impl<T> Default for Scratch<T> {
    fn default() -> Self {
        Self { kt: Vec::new(), vt: Vec::new(), s: Vec::new(), ds: Vec::new() }
    }
}

/// Output `[heads, Tq, d]` and log-sum-exp `[heads, Tq]`.
fn forward<T: Real>(op: &FlashAttention, q: &[T], k: &[T], v: &[T]) -> (Vec<T>, Vec<T>) {
    let Dims { tq, tk, d, heads } = op.dims;
    let scale = T::from_f64(op.scale);
    let mut out = vec![T::zero(); heads * tq * d];
    let mut lse = vec![T::zero(); heads * tq];
    let outputs: Vec<(&mut [T], &mut [T])> = out.chunks_mut(tq * d).zip(lse.chunks_mut(tq)).collect();
    per_head(op.dims, outputs, |h, scratch: &mut Scratch<T>, (out, lse)| {
        let (q, k, v) = (&q[h * tq * d..][..tq * d], &k[h * tk * d..][..tk * d], &v[h * tk * d..][..tk * d]);
        transpose_into(k, tk, d, &mut scratch.kt);
        scratch.s.resize(tk, T::zero());
        for (i, (qi, oi)) in q.chunks_exact(d).zip(out.chunks_exact_mut(d)).enumerate() {
            let s = &mut scratch.s[..op.dims.seen(i, op.causal)];
            scores(qi, &scratch.kt, tk, scale, s);
            let max = s.iter().fold(T::NEG_INFINITY, |m, &x| m.max(x));
            let mut sum = T::zero();
            for (p, vj) in s.iter_mut().zip(v.chunks_exact(d)) {
                *p = (*p - max).exp();
                sum += *p;
                axpy(*p, vj, oi);
            }
            oi.iter_mut().for_each(|o| *o /= sum);
            lse[i] = max + sum.ln();
        }
    });
    (out, lse)
}

/// `[dq, dk, dv]` from the read-locked `[q, k, v, out, dout]` and the forward's log-sum-exp.
fn backward<T: Real>(op: &FlashAttention, read: &[(candle_core::StorageRef<'_>, &Layout); 5], lse: &[T]) -> Result<[Vec<T>; 3]> {
    let mut inputs = Vec::with_capacity(5);
    for (storage, layout) in read {
        let Storage::Cpu(cpu) = &**storage else { candle_core::bail!("attention: only the CPU is supported") };
        inputs.push(slice::<T>(cpu, layout)?);
    }
    let [q, k, v, out, dout] = inputs[..] else { unreachable!() };
    let Dims { tq, tk, d, heads } = op.dims;
    if out.len() != heads * tq * d || dout.len() != out.len() {
        candle_core::bail!("attention backward: output or gradient of {} values for [{heads}, {tq}, {d}]", dout.len());
    }
    let scale = T::from_f64(op.scale);
    let (mut dq, mut dk, mut dv) = (vec![T::zero(); heads * tq * d], vec![T::zero(); heads * tk * d], vec![T::zero(); heads * tk * d]);
    let outputs: Vec<_> = dq.chunks_mut(tq * d).zip(dk.chunks_mut(tk * d)).zip(dv.chunks_mut(tk * d)).collect();
    per_head(op.dims, outputs, |h, scratch: &mut Scratch<T>, ((dq, dk), dv)| {
        let (q, k, v) = (&q[h * tq * d..][..tq * d], &k[h * tk * d..][..tk * d], &v[h * tk * d..][..tk * d]);
        let (out, dout, lse) = (&out[h * tq * d..][..tq * d], &dout[h * tq * d..][..tq * d], &lse[h * tq..][..tq]);
        transpose_into(k, tk, d, &mut scratch.kt);
        transpose_into(v, tk, d, &mut scratch.vt);
        scratch.s.resize(tk, T::zero());
        scratch.ds.resize(tk, T::zero());
        for (i, (qi, dqi)) in q.chunks_exact(d).zip(dq.chunks_exact_mut(d)).enumerate() {
            let n = op.dims.seen(i, op.causal);
            let (doi, oi) = (&dout[i * d..][..d], &out[i * d..][..d]);
            let (p, dp) = (&mut scratch.s[..n], &mut scratch.ds[..n]);
            scores(qi, &scratch.kt, tk, scale, p);
            p.iter_mut().for_each(|p| *p = (*p - lse[i]).exp());
            scores(doi, &scratch.vt, tk, T::one(), dp);
            let di = doi.iter().zip(oi).fold(T::zero(), |acc, (&g, &o)| acc + g * o);
            for (j, (&pj, &dpj)) in p.iter().zip(dp.iter()).enumerate() {
                // The score's gradient, times the scale the score was multiplied by.
                let ds = pj * (dpj - di) * scale;
                axpy(ds, &k[j * d..][..d], dqi);
                axpy(ds, qi, &mut dk[j * d..][..d]);
                axpy(pj, doi, &mut dv[j * d..][..d]);
            }
        }
    });
    Ok([dq, dk, dv])
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;

    /// Deterministic values in about [-2, 2].
    fn values(n: usize, salt: usize) -> Vec<f64> {
        (0..n).map(|i| (((i * 37 + salt * 11) % 101) as f64 - 50.0) / 25.0 + ((i * 7 + salt) % 13) as f64 / 50.0).collect()
    }

    fn var(shape: (usize, usize, usize, usize), salt: usize, dtype: DType) -> Var {
        let n = shape.0 * shape.1 * shape.2 * shape.3;
        Var::from_tensor(&Tensor::from_vec(values(n, salt), shape, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()).unwrap()
    }

    /// The composed definition: scores, the fused softmax (scale and mask inside), values.
    fn composed(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, causal: bool) -> Result<Tensor> {
        super::super::fused::attention_softmax(&q.matmul(&k.t()?)?, scale, causal)?.matmul(v)
    }

    fn max_gap(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }

    /// Values and the gradients of `Σ w ⊙ attention` against the composed definition (f32).
    #[test]
    fn values_and_gradients_equal_the_composed_definition() {
        // Self-attention, a KV-cached step (fewer queries than keys), cross-attention, and a
        // batch large enough for rayon's threads.
        for (b, h, tq, tk, d, causal) in [(2, 3, 7, 7, 4, true), (1, 2, 3, 9, 8, true), (2, 2, 5, 6, 4, false), (4, 4, 60, 60, 16, true)] {
            let (q, k, v) = (var((b, h, tq, d), 1, DType::F32), var((b, h, tk, d), 2, DType::F32), var((b, h, tk, d), 3, DType::F32));
            let w = var((b, h, tq, d), 4, DType::F32);
            let scale = 1.0 / (d as f64).sqrt();
            let flash = attention(&q, &k, &v, scale, causal).unwrap();
            let reference = composed(&q, &k, &v, scale, causal).unwrap();
            let gap = max_gap(&flash, &reference);
            assert!(gap < 1e-5, "{b}x{h}x{tq}x{tk}x{d} causal {causal}: values differ by {gap}");
            let g_flash = (&flash * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
            let g_ref = (&reference * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, x) in [("q", &q), ("k", &k), ("v", &v)] {
                let gap = max_gap(g_flash.get(x).unwrap(), g_ref.get(x).unwrap());
                assert!(gap < 1e-4, "{b}x{h}x{tq}x{tk}x{d} causal {causal}: d{name} differs by {gap}");
            }
        }
    }

    /// Every gradient against central differences of `Σ w ⊙ attention` in f64.
    #[test]
    fn gradients_equal_central_differences_in_f64() {
        for (tq, tk, causal) in [(4, 4, true), (2, 5, true), (3, 4, false)] {
            let (q, k, v) = (var((1, 2, tq, 3), 5, DType::F64), var((1, 2, tk, 3), 6, DType::F64), var((1, 2, tk, 3), 7, DType::F64));
            let w = var((1, 2, tq, 3), 8, DType::F64);
            let loss = |q: &Tensor, k: &Tensor, v: &Tensor| {
                (attention(q, k, v, 0.7, causal).unwrap() * w.as_tensor()).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
            };
            let grads = (attention(&q, &k, &v, 0.7, causal).unwrap() * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
            for which in 0..3 {
                let x = [&q, &k, &v][which];
                let analytic = grads.get(x).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
                let base = x.as_tensor().flatten_all().unwrap().to_vec1::<f64>().unwrap();
                for (i, &a) in analytic.iter().enumerate() {
                    let moved = |delta: f64| {
                        let mut values = base.clone();
                        values[i] += delta;
                        let t = Tensor::from_vec(values, x.shape(), &Device::Cpu).unwrap();
                        let mut args = [q.as_tensor().clone(), k.as_tensor().clone(), v.as_tensor().clone()];
                        args[which] = t;
                        loss(&args[0], &args[1], &args[2])
                    };
                    let numeric = (moved(1e-6) - moved(-1e-6)) / 2e-6;
                    assert!((a - numeric).abs() < 1e-7, "{tq}x{tk} causal {causal}: input {which} element {i}: {a} vs {numeric}");
                }
            }
        }
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let (q, k, v) = (var((4, 4, 60, 16), 1, DType::F32), var((4, 4, 60, 16), 2, DType::F32), var((4, 4, 60, 16), 3, DType::F32));
        let w = var((4, 4, 60, 16), 4, DType::F32);
        let run = || {
            let out = attention(&q, &k, &v, 0.25, true).unwrap();
            let grads = (&out * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
            [out, grads.get(&q).unwrap().clone(), grads.get(&k).unwrap().clone(), grads.get(&v).unwrap().clone()]
                .map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
        };
        let on = |threads: usize| rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(run);
        assert!(Dims::new(q.dims(), k.dims(), v.dims(), true).unwrap().parallel());
        assert_eq!(on(1), on(3), "one thread and three");
    }

    #[test]
    fn shapes_that_do_not_fit_are_refused() {
        let t = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &Device::Cpu).unwrap();
        let (q, k) = (t(&[1, 2, 3, 4]), t(&[1, 2, 5, 4]));
        assert!(attention(&q, &k, &k, 1.0, true).is_ok());
        assert!(attention(&k, &q, &q, 1.0, true).is_err(), "more queries than keys, causally");
        assert!(attention(&k, &q, &q, 1.0, false).is_ok());
        assert!(attention(&q, &t(&[1, 2, 5, 3]), &t(&[1, 2, 5, 3]), 1.0, false).is_err(), "widths differ");
        assert!(attention(&q, &k, &t(&[1, 2, 4, 4]), 1.0, false).is_err(), "keys and values differ");
        assert!(attention(&t(&[2, 3, 4]), &k, &k, 1.0, false).is_err(), "not four dimensions");
        assert!(attention(&q, &t(&[1, 2, 0, 4]), &t(&[1, 2, 0, 4]), 1.0, false).is_err(), "no keys");
        assert!(attention(&t(&[1, 2, 0, 4]), &k, &k, 1.0, false).is_err(), "no queries");
    }
}
