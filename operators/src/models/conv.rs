//! 1D convolution whose gradients are right: im2col (shifted views of the padded input) and a
//! matmul, all ops with correct backward passes.
//!
//! candle 0.11's `conv1d` computes correct outputs and input gradients, but wrong kernel
//! gradients (checked by central differences in `operators/tests/unet_gradcheck.rs`), so a
//! network trained with it does not learn. This layer keeps PyTorch's `weight [out, in, k]` and
//! `bias [out]` names, so `Conv1d` checkpoints load unchanged.

use candle_core::{Result, Tensor};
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
    let (b, c, _) = x.dims3()?;
    let (o, c_w, k) = weight.dims3()?;
    if c != c_w {
        candle_core::bail!("conv1d: input has {c} channels, kernel expects {c_w}");
    }
    let x = if padding > 0 { x.pad_with_zeros(2, padding, padding)? } else { x.clone() };
    let l = x.dim(2)?;
    if l < k {
        candle_core::bail!("conv1d: padded length {l} is shorter than the kernel {k}");
    }
    let full = l - k + 1; // outputs at stride 1
    // [B, C, K, full]: the K shifted windows.
    let cols = Tensor::stack(&(0..k).map(|j| x.narrow(2, j, full)).collect::<Result<Vec<_>>>()?, 2)?;
    let cols = if stride > 1 {
        let keep: Vec<u32> = (0..full).step_by(stride).map(|i| i as u32).collect();
        cols.contiguous()?.index_select(&Tensor::new(keep.as_slice(), x.device())?, 3)?
    } else {
        cols
    };
    let n = cols.dim(3)?;
    // One [O, C·K] x [C·K, B·N] product rather than B small ones: the batched form with a
    // broadcast kernel is several times slower, mostly in its backward.
    let cols = cols.permute((1, 2, 0, 3))?.reshape((c * k, b * n))?;
    let y = weight.reshape((o, c * k))?.matmul(&cols)?.broadcast_add(&bias.reshape((o, 1))?)?;
    y.reshape((o, b, n))?.transpose(0, 1)?.contiguous()
}
