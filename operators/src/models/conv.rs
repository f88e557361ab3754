//! 1D convolution whose gradients are right: im2col (the shifted windows of the padded input
//! as one matrix) and a matmul.
//!
//! On f32 the im2col is one fused op (the windows written straight into the matrix, and in
//! backward summed straight back, col2im); composed from candle ops it was a zero pad, K
//! narrows, a stack and a permute forward, and as many zero-padded gradients added up in
//! backward, most of a U-Net step's copying. The fused op sums the K window gradients in the
//! order candle's graph did, so gradients are bit-identical to the composed form (test below),
//! which other dtypes (the f64 gradient checks) still take.
//!
//! candle 0.11's `conv1d` computes correct outputs and input gradients, but wrong kernel
//! gradients (checked by central differences in `operators/tests/unet_gradcheck.rs`), so a
//! network trained with it does not learn. This layer keeps PyTorch's `weight [out, in, k]` and
//! `bias [out]` names, so `Conv1d` checkpoints load unchanged.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder};

/// `y[b, o, l] = bias[o] + Σ_{c, j} weight[o, c, j] · x_pad[b, c, l·stride + j]`.
#[derive(Debug, Clone)]
pub struct Conv1d {
    weight: Tensor,
    bias: Tensor,
    padding: usize,
    stride: usize,
}

impl Conv1d {
    /// `cin -> cout` with kernel `k`, PyTorch's default initialization, at `vb` (`weight`,
    /// `bias`).
    pub fn new(cin: usize, cout: usize, k: usize, padding: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / ((cin * k) as f64).sqrt();
        let weight = vb.get_with_hints((cout, cin, k), "weight", Init::Uniform { lo: -bound, up: bound })?;
        let bias = vb.get_with_hints(cout, "bias", Init::Uniform { lo: -bound, up: bound })?;
        Ok(Self { weight, bias, padding, stride: stride.max(1) })
    }

    /// `[B, Cin, L] -> [B, Cout, (L + 2p − k) / stride + 1]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        conv1d(x, &self.weight, &self.bias, self.padding, self.stride)
    }
}

/// The convolution of [`Conv1d`] with an explicit kernel `[O, C, K]` and bias `[O]`.
pub fn conv1d(x: &Tensor, weight: &Tensor, bias: &Tensor, padding: usize, stride: usize) -> Result<Tensor> {
    conv1d_with(x, weight, bias, padding, stride, x.dtype() == DType::F32)
}

fn conv1d_with(x: &Tensor, weight: &Tensor, bias: &Tensor, padding: usize, stride: usize, fused: bool) -> Result<Tensor> {
    let (b, c, _) = x.dims3()?;
    let (o, c_w, k) = weight.dims3()?;
    if c != c_w {
        candle_core::bail!("conv1d: input has {c} channels, kernel expects {c_w}");
    }
    let (l, stride) = (x.dim(2)? + 2 * padding, stride.max(1));
    if l < k {
        candle_core::bail!("conv1d: padded length {l} is shorter than the kernel {k}");
    }
    let n = (l - k) / stride + 1;
    let cols = if fused { x.contiguous()?.apply_op1(Im2col { k, padding, stride })? } else { im2col_composed(x, k, padding, stride)? };
    // One [O, C·K] x [C·K, B·N] product rather than B small ones: the batched form with a
    // broadcast kernel is several times slower, mostly in its backward.
    let y = weight.reshape((o, c * k))?.matmul(&cols)?.broadcast_add(&bias.reshape((o, 1))?)?;
    y.reshape((o, b, n))?.transpose(0, 1)?.contiguous()
}

/// `[B, C, L] -> [C·K, B·N]`, row `c·K + j`, column `b·N + n` holding `x_pad[b, c, n·stride + j]`,
/// composed from candle ops.
fn im2col_composed(x: &Tensor, k: usize, padding: usize, stride: usize) -> Result<Tensor> {
    let (b, c, _) = x.dims3()?;
    let x = if padding > 0 { x.pad_with_zeros(2, padding, padding)? } else { x.clone() };
    let full = x.dim(2)? - k + 1; // outputs at stride 1
    // [B, C, K, full]: the K shifted windows.
    let cols = Tensor::stack(&(0..k).map(|j| x.narrow(2, j, full)).collect::<Result<Vec<_>>>()?, 2)?;
    let cols = if stride > 1 {
        let keep: Vec<u32> = (0..full).step_by(stride).map(|i| i as u32).collect();
        cols.contiguous()?.index_select(&Tensor::new(keep.as_slice(), x.device())?, 3)?
    } else {
        cols
    };
    let n = cols.dim(3)?;
    cols.permute((1, 2, 0, 3))?.reshape((c * k, b * n))
}

/// The im2col of [`im2col_composed`] as one f32 op.
#[derive(Debug, Clone, Copy)]
struct Im2col {
    k: usize,
    padding: usize,
    stride: usize,
}

impl Im2col {
    /// (B, C, L, N) of an input layout.
    fn dims(&self, layout: &Layout) -> Result<(usize, usize, usize, usize)> {
        let (b, c, l) = layout.shape().dims3()?;
        Ok((b, c, l, (l + 2 * self.padding - self.k) / self.stride + 1))
    }
    /// The output columns whose window `j` reads inside the unpadded input (length `l`; `n`
    /// columns): column `col` reads `col · stride + j − padding`.
    fn valid(&self, l: usize, n: usize, j: usize) -> std::ops::Range<usize> {
        let first = self.padding.saturating_sub(j).div_ceil(self.stride);
        // The last column with col · stride + j − padding < l.
        let end = (l + self.padding).saturating_sub(j).div_ceil(self.stride).min(n);
        first.min(end)..end
    }
}

impl CustomOp1 for Im2col {
    fn name(&self) -> &'static str {
        "im2col"
    }
    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = super::fused::f32_slice(storage, layout, "im2col")?;
        let (b, c, l, n) = self.dims(layout)?;
        let k = self.k;
        let mut cols = vec![0f32; c * k * b * n];
        for (row, out) in cols.chunks_mut(b * n).enumerate() {
            let (ch, j) = (row / k, row % k);
            let valid = self.valid(l, n, j);
            if valid.is_empty() {
                continue; // this window reads only padding (inputs shorter than the kernel)
            }
            for bi in 0..b {
                let input = &x[(bi * c + ch) * l..(bi * c + ch + 1) * l];
                let out = &mut out[bi * n..(bi + 1) * n];
                if self.stride == 1 {
                    // Column n reads input n + j - padding: one contiguous copy.
                    let first = valid.start + j - self.padding;
                    out[valid.clone()].copy_from_slice(&input[first..first + valid.len()]);
                } else {
                    for col in valid.clone() {
                        out[col] = input[col * self.stride + j - self.padding];
                    }
                }
            }
        }
        Ok((CpuStorage::F32(cols), Shape::from((c * k, b * n))))
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        if !arg.track_op() {
            return Ok(None);
        }
        let (b, c, l) = arg.dims3()?;
        Ok(Some(grad_res.contiguous()?.apply_op1_no_bwd(&Col2im { conv: *self, shape: (b, c, l) })?))
    }
}

/// The gradient of [`Im2col`]: `dx[b, c, i]` sums the column gradients of every window that
/// read `x[b, c, i]`, window `K − 1` first, as candle's backward of the stacked narrows adds
/// them (so the sum is bit-identical to it).
struct Col2im {
    conv: Im2col,
    shape: (usize, usize, usize),
}

impl CustomOp1 for Col2im {
    fn name(&self) -> &'static str {
        "col2im"
    }
    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = super::fused::f32_slice(storage, layout, "col2im")?;
        let (b, c, l) = self.shape;
        let k = self.conv.k;
        let n = (l + 2 * self.conv.padding - k) / self.conv.stride + 1;
        if g.len() != c * k * b * n {
            candle_core::bail!("col2im: gradient {:?} for columns [{}, {}]", layout.shape(), c * k, b * n);
        }
        let mut dx = vec![0f32; b * c * l];
        for (plane, out) in dx.chunks_mut(l).enumerate() {
            let (bi, ch) = (plane / c, plane % c);
            for j in (0..k).rev() {
                let row = &g[(ch * k + j) * b * n + bi * n..(ch * k + j) * b * n + (bi + 1) * n];
                let valid = self.conv.valid(l, n, j);
                if valid.is_empty() {
                    continue;
                }
                if self.conv.stride == 1 {
                    let first = valid.start + j - self.conv.padding;
                    out[first..first + valid.len()].iter_mut().zip(&row[valid]).for_each(|(o, &v)| *o += v);
                } else {
                    for col in valid {
                        out[col * self.conv.stride + j - self.conv.padding] += row[col];
                    }
                }
            }
        }
        Ok((CpuStorage::F32(dx), Shape::from(self.shape)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn the_fused_im2col_is_bit_identical_to_the_composed_one_values_and_gradients() {
        let dev = Device::Cpu;
        for (k, padding, stride, l) in [(5, 2, 1, 9), (5, 2, 1, 2), (5, 2, 1, 1), (3, 1, 2, 8), (3, 1, 2, 7), (3, 1, 2, 1), (1, 0, 1, 6), (4, 0, 1, 11)] {
            let (b, c, o) = (3, 4, 5);
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, c, l), &dev).unwrap()).unwrap();
            let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (o, c, k), &dev).unwrap()).unwrap();
            let bias = Var::from_tensor(&Tensor::randn(0f32, 1.0, o, &dev).unwrap()).unwrap();
            // A downstream weighting that makes every window's gradient differ.
            let mix = Tensor::randn(0f32, 1.0, (b, o, (l + 2 * padding - k) / stride + 1), &dev).unwrap();
            let run = |fused: bool| {
                let y = conv1d_with(x.as_tensor(), w.as_tensor(), bias.as_tensor(), padding, stride, fused).unwrap();
                let grads = (&y * &mix).unwrap().sum_all().unwrap().backward().unwrap();
                let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                [flat(&y), flat(grads.get(&x).unwrap()), flat(grads.get(&w).unwrap()), flat(grads.get(&bias).unwrap())]
            };
            let (fused, composed) = (run(true), run(false));
            for (name, (a, e)) in ["values", "d/dx", "d/dweight", "d/dbias"].iter().zip(fused.iter().zip(&composed)) {
                assert_eq!(a.len(), e.len(), "k {k} p {padding} s {stride}: {name}");
                let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(a), bits(e), "k {k} p {padding} s {stride}: {name}");
            }
        }
    }

    #[test]
    fn an_untracked_input_gets_no_gradient_pass() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 8), &dev).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 3, 3), &dev).unwrap()).unwrap();
        let bias = Var::zeros(4, DType::F32, &dev).unwrap();
        let grads = conv1d(&x, w.as_tensor(), bias.as_tensor(), 1, 1).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&x).is_none() && grads.get(&w).is_some());
    }
}
