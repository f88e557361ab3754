//! A fully connected layer, `y = x Wᵀ + b`, with candle-nn's `Linear` initialization and
//! checkpoint keys (`weight` `[out, in]`, `bias` `[out]`), and [`repeat_rows`], which both it
//! and the workspace model use to copy a learned parameter over many rows.
//!
//! # Shapes
//! `[.., in] -> [.., out]`: the leading dimensions are flattened into N rows, one matmul, and
//! restored.
//!
//! Why not `broadcast_add`: candle's backward of a broadcast sums the gradient over the
//! broadcast dimensions with a strided reduction. Here the parameter enters through a rank-one
//! matmul `1_N p`, whose backward is the matmul `1_Nᵀ g`. `cargo run --example
//! bias_gradient_timing` (the pooler's keys of one batch of 16 BalanceBar episodes, 2128
//! frames x 64 patches, a `[2128, 64, 64]` output): the whole backward 397-502 ms with
//! `broadcast_add`, 192-226 ms with `repeat_rows` (three runs each, a build beside them), the
//! rest being candle's bookkeeping of the output's own gradient. The forward values are the
//! same to the bit (each row is `1.0 * p`).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// `p` `[..]` repeated over `n` new leading rows: `[n, ..]`, gradient to `p` by one matmul.
pub fn repeat_rows(p: &Tensor, n: usize) -> Result<Tensor> {
    let ones = Tensor::ones((n, 1), p.dtype(), p.device())?;
    let mut shape = vec![n];
    shape.extend_from_slice(p.dims());
    ones.matmul(&p.reshape((1, p.elem_count()))?)?.reshape(shape)
}

/// A fully connected layer; see the module docs.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `[out, in]`.
    weight: Tensor,
    /// `[out]`.
    bias: Option<Tensor>,
}

/// `in_dim -> out_dim` with a bias at `vb` (`weight`, `bias`), initialized as candle-nn's
/// `linear`.
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let layer = candle_nn::linear(in_dim, out_dim, vb)?;
    Ok(Linear { weight: layer.weight().clone(), bias: layer.bias().cloned() })
}

/// `in_dim -> out_dim` without a bias at `vb` (`weight`), initialized as candle-nn's
/// `linear_no_bias`.
pub fn linear_no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let layer = candle_nn::linear_no_bias(in_dim, out_dim, vb)?;
    Ok(Linear { weight: layer.weight().clone(), bias: None })
}

impl Linear {
    /// The weight, `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias, `[out]`.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (out_dim, in_dim) = self.weight.dims2()?;
        let rows = x.elem_count() / in_dim.max(1);
        let y = x.reshape((rows, in_dim))?.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => (y + repeat_rows(b, rows)?)?,
            None => y,
        };
        let mut shape = x.dims().to_vec();
        if let Some(last) = shape.last_mut() {
            *last = out_dim;
        }
        y.reshape(shape)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    #[test]
    fn the_layer_and_its_gradients_equal_candle_nn_linear() {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
        let ours = linear(5, 3, vb.pp("l")).unwrap();
        let theirs = candle_nn::Linear::new(ours.weight.clone(), ours.bias.clone());
        let x = Var::randn(0f32, 1., (4, 6, 5), &dev).unwrap();
        // A non-contiguous input too: the layer copies it into rows.
        for input in [x.as_tensor().clone(), x.as_tensor().transpose(0, 1).unwrap()] {
            let (a, b) = (ours.forward(&input).unwrap(), theirs.forward(&input).unwrap());
            assert_eq!(a.dims(), b.dims());
            assert_eq!(a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            let weights = Tensor::randn(0f32, 1., a.dims(), &dev).unwrap();
            let (ga, gb) = ((&a * &weights).unwrap().sum_all().unwrap().backward().unwrap(), (&b * &weights).unwrap().sum_all().unwrap().backward().unwrap());
            for (name, var) in map.data().lock().unwrap().iter() {
                let diff = (ga.get(var.as_tensor()).unwrap() - gb.get(var.as_tensor()).unwrap())
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(diff < 1e-4, "{name}: gradients differ by {diff}");
            }
            let diff = (ga.get(x.as_tensor()).unwrap() - gb.get(x.as_tensor()).unwrap()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "input gradients differ by {diff}");
        }
    }

    #[test]
    fn repeated_rows_are_the_parameter() {
        let p = Tensor::new(&[[1.0f32, -2.0], [0.5, 3.0]], &Device::Cpu).unwrap();
        let r = repeat_rows(&p, 3).unwrap();
        assert_eq!(r.dims(), &[3, 2, 2]);
        for row in r.to_vec3::<f32>().unwrap() {
            assert_eq!(row, p.to_vec2::<f32>().unwrap());
        }
    }
}
