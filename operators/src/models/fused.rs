//! Fused ops with their own backward pass, for the hot paths on CPU: Mish (the U-Net's
//! activation), softmax over the last dimension (plain, and attention's: scaled and causal
//! in one op, which attention itself no longer calls: `flash_attention` never forms the scores;
//! it stays as that kernel's composed reference) and layer norm (the transformers').
//!
//! Composed from candle ops, each is five to nine kernels forward and as many temporaries in
//! backward (candle's own fused `softmax_last_dim` and `LayerNorm` have no backward at all);
//! fused, each is one pass each way. Checked against the composed definitions, values and
//! gradients, in the tests below. The kernels are f32; other dtypes (the f64 gradient checks)
//! take the composed definitions.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, D, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::linear::repeat_rows;

/// `mish(x) = x · tanh(softplus(x))` (f32), with gradient
/// `tanh(sp) + x · (1 − tanh²(sp)) · sigmoid(x)`.
pub fn mish(x: &Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 {
        let softplus = (x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
        return x * softplus.tanh()?;
    }
    x.apply_op1(Mish)
}

/// `(tanh(softplus(x)), sigmoid(x))` from one exponential: with `e = exp(x)` and
/// `n = e·(e + 2)`, `tanh(ln(1 + e)) = n / (n + 2)` (libm's tanh and log1p cost several times
/// more, and Mish runs on every U-Net activation).
fn tanh_softplus_and_sigmoid(x: f32) -> (f32, f32) {
    if x > 20.0 {
        return (1.0, 1.0);
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    (n / (n + 2.0), e / (1.0 + e))
}

/// The values of a contiguous f32 tensor's storage, or an error naming `op`.
pub(super) fn f32_slice<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(values) = storage else { candle_core::bail!("{op}: only f32 is supported") };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&values[start..end]),
        None => candle_core::bail!("{op}: the input must be contiguous"),
    }
}

/// `f` of every element of a contiguous f32 tensor.
fn per_element(storage: &CpuStorage, layout: &Layout, op: &str, f: impl Fn(f32) -> f32) -> Result<(CpuStorage, Shape)> {
    let x = f32_slice(storage, layout, op)?;
    Ok((CpuStorage::F32(x.iter().map(|&v| f(v)).collect()), layout.shape().clone()))
}

struct Mish;

impl CustomOp1 for Mish {
    fn name(&self) -> &'static str {
        "mish"
    }
    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        per_element(storage, layout, "mish", |v| v * tanh_softplus_and_sigmoid(v).0)
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let derivative = arg.contiguous()?.apply_op1_no_bwd(&MishDerivative)?;
        Ok(Some(grad_res.mul(&derivative)?))
    }
}

struct MishDerivative;

impl CustomOp1 for MishDerivative {
    fn name(&self) -> &'static str {
        "mish-derivative"
    }
    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        per_element(storage, layout, "mish-derivative", |v| {
            let (t, sigmoid) = tanh_softplus_and_sigmoid(v);
            t + v * (1.0 - t * t) * sigmoid
        })
    }
}

/// Softmax over the last dimension (f32), with gradient `y ⊙ (g − Σ g ⊙ y)`.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 {
        return candle_nn::ops::softmax(x, D::Minus1);
    }
    x.contiguous()?.apply_op1(Softmax { causal: false, scale: None })
}

/// Attention weights from raw scores `[.., Tq, Tk]` (Tq ≤ Tk): `softmax(scores · scale)` over
/// the last dimension, and with `causal` query i sees keys `0..=Tk − Tq + i` (the cached ones
/// and the new ones up to itself; the others get weight 0 and gradient 0). One op in place of
/// scaling the scores and adding a `[Tq, Tk]` mask of −inf, each another scores-sized tensor
/// in each direction; the same bits as those ops (the scale is applied as candle's affine
/// applies `scores / √d`, `v · (1/√d)` in f32, forward and backward).
pub fn attention_softmax(scores: &Tensor, scale: f64, causal: bool) -> Result<Tensor> {
    let (tq, tk) = (scores.dim(D::Minus2)?, scores.dim(D::Minus1)?);
    if causal && tq > tk {
        candle_core::bail!("causal softmax: {tq} queries over {tk} keys");
    }
    if scores.dtype() != DType::F32 {
        let scaled = (scores * scale)?;
        if !causal {
            return candle_nn::ops::softmax(&scaled, D::Minus1);
        }
        let mask: Vec<f32> = (0..tq).flat_map(|i| (0..tk).map(move |j| if j <= tk - tq + i { 0.0 } else { f32::NEG_INFINITY })).collect();
        let mask = Tensor::from_vec(mask, (tq, tk), scores.device())?.to_dtype(scores.dtype())?;
        return candle_nn::ops::softmax(&scaled.broadcast_add(&mask)?, D::Minus1);
    }
    scores.contiguous()?.apply_op1(Softmax { causal, scale: Some(scale as f32) })
}

/// Layer norm over the last dimension: `(x − mean) / √(var + eps) · weight + bias` (f32).
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f32) -> Result<Tensor> {
    if x.dtype() != DType::F32 {
        return candle_nn::ops::layer_norm_slow(x, weight, bias, eps);
    }
    // The affine part over rows through `repeat_rows`: its gradient to weight and bias is a
    // matmul, not candle's strided reduction of a broadcast (see `models::linear`).
    let normalized = x.contiguous()?.apply_op1(Normalize { eps })?;
    let d = weight.elem_count();
    let rows = normalized.elem_count() / d.max(1);
    let flat = normalized.reshape((rows, d))?;
    ((flat * repeat_rows(weight, rows)?)? + repeat_rows(bias, rows)?)?.reshape(normalized.shape())
}

/// `(x − mean) / √(var + eps)` over the last dimension, without an affine part (GroupNorm's
/// core once groups are rows).
pub fn normalize_last_dim(x: &Tensor, eps: f32) -> Result<Tensor> {
    if x.dtype() != DType::F32 {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centered = x.broadcast_sub(&mean)?;
        let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
        return centered.broadcast_div(&(var + f64::from(eps))?.sqrt()?);
    }
    x.contiguous()?.apply_op1(Normalize { eps })
}

/// Runs `kernel(i, row, out)` over each last-dimension row of a contiguous f32 tensor, `i`
/// being the row's index.
fn per_row(storage: &CpuStorage, layout: &Layout, op: &str, kernel: impl Fn(usize, &[f32], &mut [f32]) + Sync) -> Result<(CpuStorage, Shape)> {
    let x = f32_slice(storage, layout, op)?;
    let n = row_len(layout, op)?;
    let mut y = vec![0f32; x.len()];
    if x.len() < PARALLEL_FROM {
        x.chunks(n).zip(y.chunks_mut(n)).enumerate().for_each(|(i, (row, out))| kernel(i, row, out));
    } else {
        x.par_chunks(n).zip(y.par_chunks_mut(n)).enumerate().for_each(|(i, (row, out))| kernel(i, row, out));
    }
    Ok((CpuStorage::F32(y), layout.shape().clone()))
}

/// Tensors with at least this many elements are split over rayon's threads by rows (attention
/// scores of whole episodes are tens of millions); smaller ones are not worth the fork.
const PARALLEL_FROM: usize = 1 << 16;

/// Runs `kernel(a_row, b_row, out)` over the rows of two contiguous f32 tensors of one shape.
fn per_row_pair(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    op: &str,
    kernel: impl Fn(&[f32], &[f32], &mut [f32]) + Sync,
) -> Result<(CpuStorage, Shape)> {
    if l1.shape() != l2.shape() {
        candle_core::bail!("{op}: shapes {:?} and {:?} differ", l1.shape(), l2.shape());
    }
    let (a, b) = (f32_slice(s1, l1, op)?, f32_slice(s2, l2, op)?);
    let n = row_len(l1, op)?;
    let mut y = vec![0f32; a.len()];
    if a.len() < PARALLEL_FROM {
        a.chunks(n).zip(b.chunks(n)).zip(y.chunks_mut(n)).for_each(|((a, b), out)| kernel(a, b, out));
    } else {
        a.par_chunks(n).zip(b.par_chunks(n)).zip(y.par_chunks_mut(n)).for_each(|((a, b), out)| kernel(a, b, out));
    }
    Ok((CpuStorage::F32(y), l1.shape().clone()))
}

fn row_len(layout: &Layout, op: &str) -> Result<usize> {
    layout.shape().dims().last().copied().filter(|&n| n > 0).ok_or_else(|| candle_core::Error::Msg(format!("{op}: empty last dimension")))
}

/// Softmax over rows of `v · scale` (or of `v`), all entries or (causal) the first
/// `Tk − Tq + i + 1` of row i of each `[Tq, Tk]` matrix. The backward needs no mask: masked
/// entries have y = 0.
struct Softmax {
    causal: bool,
    scale: Option<f32>,
}

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        if self.causal { "causal-softmax-last-dim" } else { "softmax-last-dim" }
    }
    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = layout.shape().dims();
        let (tq, tk) = (dims.len().checked_sub(2).map_or(1, |i| dims[i]), dims.last().copied().unwrap_or(0));
        per_row(storage, layout, "softmax", |i, row, out| {
            let seen = if self.causal { (tk + 1 + i % tq.max(1)).saturating_sub(tq).min(row.len()) } else { row.len() };
            let (row, out) = (&row[..seen], &mut out[..seen]);
            // `+ 0.0` as in candle's affine, so the scaled scores are the same bits.
            let scaled = |v: f32| self.scale.map_or(v, |s| v * s + 0.0);
            let max = row.iter().map(|&v| scaled(v)).fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0.0;
            for (o, &v) in out.iter_mut().zip(row) {
                *o = (scaled(v) - max).exp();
                sum += *o;
            }
            out.iter_mut().for_each(|o| *o /= sum);
        })
    }
    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad_res.contiguous()?.apply_op2_no_bwd(res, &SoftmaxBackward { scale: self.scale })?))
    }
}

/// `dx = y ⊙ (g − Σ g ⊙ y)` per row, from (g, y), times the forward's scale.
struct SoftmaxBackward {
    scale: Option<f32>,
}

impl CustomOp2 for SoftmaxBackward {
    fn name(&self) -> &'static str {
        "softmax-last-dim-backward"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        per_row_pair(s1, l1, s2, l2, "softmax backward", |g, y, out| {
            let dot: f32 = g.iter().zip(y).map(|(a, b)| a * b).sum();
            for ((o, &gi), &yi) in out.iter_mut().zip(g).zip(y) {
                let d = yi * (gi - dot);
                *o = self.scale.map_or(d, |s| d * s + 0.0);
            }
        })
    }
}

/// `x̂ = (x − mean) / √(var + eps)` per row of the last dimension.
struct Normalize {
    eps: f32,
}

fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp1 for Normalize {
    fn name(&self) -> &'static str {
        "layer-norm"
    }
    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        per_row(storage, layout, "layer norm", |_, row, out| {
            let (mean, inv) = moments(row, self.eps);
            for (o, &v) in out.iter_mut().zip(row) {
                *o = (v - mean) * inv;
            }
        })
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad_res.contiguous()?.apply_op2_no_bwd(&arg.contiguous()?, &NormalizeBackward { eps: self.eps })?))
    }
}

/// `dx = inv_std · (g − mean(g) − x̂ · mean(g ⊙ x̂))` per row, from (g, x).
struct NormalizeBackward {
    eps: f32,
}

impl CustomOp2 for NormalizeBackward {
    fn name(&self) -> &'static str {
        "layer-norm-backward"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        per_row_pair(s1, l1, s2, l2, "layer norm backward", |g, x, out| {
            let (mean, inv) = moments(x, self.eps);
            let n = g.len() as f32;
            let (mut g_mean, mut gx_mean) = (0.0, 0.0);
            for (&gi, &xi) in g.iter().zip(x) {
                g_mean += gi;
                gx_mean += gi * (xi - mean) * inv;
            }
            g_mean /= n;
            gx_mean /= n;
            for ((o, &gi), &xi) in out.iter_mut().zip(g).zip(x) {
                *o = inv * (gi - g_mean - (xi - mean) * inv * gx_mean);
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn composed(x: &Tensor) -> Result<Tensor> {
        // The dtype switch of `mish` itself: the composed path in f64, back to f32.
        mish(&x.to_dtype(DType::F64)?)?.to_dtype(DType::F32)
    }

    #[test]
    fn mish_matches_its_composed_definition_in_value_and_gradient() {
        let values: Vec<f32> = (0..200).map(|i| (i as f32 - 100.0) / 9.0).collect();
        let x = Var::new(values.as_slice(), &Device::Cpu).unwrap();
        let weights = Tensor::new((0..200).map(|i| (i % 7) as f32 - 3.0).collect::<Vec<_>>().as_slice(), &Device::Cpu).unwrap();
        let fused = mish(x.as_tensor()).unwrap();
        let reference = composed(x.as_tensor()).unwrap();
        let gap = (&fused - &reference).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(gap < 1e-5, "values differ by {gap}");
        let g_fused = (fused * &weights).unwrap().sum_all().unwrap().backward().unwrap().get(x.as_tensor()).unwrap().clone();
        let g_ref = (reference * &weights).unwrap().sum_all().unwrap().backward().unwrap().get(x.as_tensor()).unwrap().clone();
        let gap = (g_fused - g_ref).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(gap < 1e-5, "gradients differ by {gap}");
    }

    fn max_gap(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    /// Values and the gradients of `Σ w ⊙ f(x)` for a fused and a composed `f`.
    fn compare(fused: impl Fn(&Tensor) -> Result<Tensor>, composed: impl Fn(&Tensor) -> Result<Tensor>, x: &Var, w: &Tensor) -> (f32, f32) {
        let (a, b) = (fused(x.as_tensor()).unwrap(), composed(x.as_tensor()).unwrap());
        let ga = (&a * w).unwrap().sum_all().unwrap().backward().unwrap().get(x.as_tensor()).unwrap().clone();
        let gb = (&b * w).unwrap().sum_all().unwrap().backward().unwrap().get(x.as_tensor()).unwrap().clone();
        (max_gap(&a, &b), max_gap(&ga, &gb))
    }

    fn inputs(rows: usize, n: usize) -> (Var, Tensor) {
        let values: Vec<f32> = (0..rows * n).map(|i| ((i * 37 % 101) as f32 - 50.0) / 13.0).collect();
        let weights: Vec<f32> = (0..rows * n).map(|i| ((i * 53 % 17) as f32 - 8.0) / 5.0).collect();
        (Var::from_vec(values, (rows, n), &Device::Cpu).unwrap(), Tensor::from_vec(weights, (rows, n), &Device::Cpu).unwrap())
    }

    #[test]
    fn softmax_matches_candle_in_value_and_gradient_with_masked_entries() {
        let (x, w) = inputs(6, 9);
        // A causal-style mask: −inf entries must get probability 0 and gradient 0.
        let mask: Vec<f32> = (0..54).map(|i| if i % 9 > i / 9 + 2 { f32::NEG_INFINITY } else { 0.0 }).collect();
        let mask = Tensor::from_vec(mask, (6, 9), &Device::Cpu).unwrap();
        let (v, g) =
            compare(|t| softmax_last_dim(&t.broadcast_add(&mask)?), |t| candle_nn::ops::softmax(&t.broadcast_add(&mask)?, candle_core::D::Minus1), &x, &w);
        assert!(v < 1e-6 && g < 1e-5, "value gap {v}, gradient gap {g}");
    }

    #[test]
    fn attention_softmax_is_bit_identical_to_scaling_masking_and_softmax() {
        // The last size runs on rayon's threads.
        for (tq, tk) in [(7, 7), (3, 8), (1, 5), (250, 260)] {
            let values: Vec<f32> = (0..2 * tq * tk).map(|i| ((i * 37 % 101) as f32 - 50.0) / 13.0).collect();
            let x = Var::from_vec(values, (2, tq, tk), &Device::Cpu).unwrap();
            let w = Tensor::from_vec((0..2 * tq * tk).map(|i| ((i * 53 % 17) as f32 - 8.0) / 5.0).collect::<Vec<_>>(), (2, tq, tk), &Device::Cpu).unwrap();
            let mask: Vec<f32> = (0..tq).flat_map(|i| (0..tk).map(move |j| if j <= tk - tq + i { 0.0 } else { f32::NEG_INFINITY })).collect();
            let mask = Tensor::from_vec(mask, (tq, tk), &Device::Cpu).unwrap();
            let scale = 1.0 / 8f64.sqrt();
            // What attention did before: scores / √d, + mask, then the fused softmax.
            let composed = |t: &Tensor| softmax_last_dim(&(t / 8f64.sqrt())?.broadcast_add(&mask)?);
            let (v, g) = compare(|t| attention_softmax(t, scale, true), composed, &x, &w);
            assert!(v == 0.0 && g == 0.0, "{tq} x {tk}: value gap {v}, gradient gap {g}");
            let (v, g) = compare(|t| attention_softmax(t, scale, false), |t| softmax_last_dim(&(t / 8f64.sqrt())?), &x, &w);
            assert!(v == 0.0 && g == 0.0, "{tq} x {tk}, not causal: value gap {v}, gradient gap {g}");
            let (v, g) = compare(
                |t| attention_softmax(t, scale, true),
                |t| candle_nn::ops::softmax(&(t * scale)?.broadcast_add(&mask)?, candle_core::D::Minus1),
                &x,
                &w,
            );
            assert!(v < 1e-6 && g < 1e-5, "{tq} x {tk} against candle: value gap {v}, gradient gap {g}");
            // The f64 path builds the mask itself.
            let x64 = x.as_tensor().to_dtype(DType::F64).unwrap();
            let gap =
                max_gap(&attention_softmax(&x64, scale, true).unwrap().to_dtype(DType::F32).unwrap(), &attention_softmax(x.as_tensor(), scale, true).unwrap());
            assert!(gap < 1e-6, "{tq} x {tk}: f64 path differs by {gap}");
        }
        let x = Tensor::zeros((4, 3), DType::F32, &Device::Cpu).unwrap();
        assert!(attention_softmax(&x, 1.0, true).is_err(), "more queries than keys");
    }

    #[test]
    fn large_inputs_split_over_threads_give_the_same_rows() {
        // Above PARALLEL_FROM elements the rows run on rayon's threads.
        let (x, w) = inputs(300, 257);
        const { assert!(300 * 257 >= PARALLEL_FROM) };
        let (v, g) = compare(softmax_last_dim, |t| candle_nn::ops::softmax(t, candle_core::D::Minus1), &x, &w);
        assert!(v < 1e-6 && g < 1e-5, "softmax: value gap {v}, gradient gap {g}");
        let (weight, bias) = (Tensor::ones(257, DType::F32, &Device::Cpu).unwrap(), Tensor::zeros(257, DType::F32, &Device::Cpu).unwrap());
        let (v, g) = compare(|t| layer_norm(t, &weight, &bias, 1e-5), |t| candle_nn::ops::layer_norm_slow(t, &weight, &bias, 1e-5), &x, &w);
        assert!(v < 1e-5 && g < 1e-4, "layer norm: value gap {v}, gradient gap {g}");
    }

    #[test]
    fn layer_norm_matches_candle_in_value_and_gradient() {
        let (x, w) = inputs(5, 12);
        let weight = Tensor::from_vec((0..12).map(|i| 0.5 + i as f32 / 10.0).collect::<Vec<_>>(), 12, &Device::Cpu).unwrap();
        let bias = Tensor::from_vec((0..12).map(|i| i as f32 / 7.0 - 0.5).collect::<Vec<_>>(), 12, &Device::Cpu).unwrap();
        let (v, g) = compare(|t| layer_norm(t, &weight, &bias, 1e-5), |t| candle_nn::ops::layer_norm_slow(t, &weight, &bias, 1e-5), &x, &w);
        assert!(v < 1e-5 && g < 1e-4, "value gap {v}, gradient gap {g}");
    }
}
