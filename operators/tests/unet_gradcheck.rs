//! Finite-difference check of the U-Net's gradients through every parameter: our im2col
//! convolution (candle 0.11's `conv1d` has wrong kernel gradients, which this test caught), the
//! transposed convolution built from ops, GroupNorm, Mish and FiLM. In f64.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use wksp_operators::models::unet::{ConditionalUnet1d, UnetConfig};

#[test]
fn autograd_matches_central_differences() {
    let config = UnetConfig { action_dim: 1, global_cond_dim: 2, step_embed_dim: 8, down_dims: vec![8, 16], kernel_size: 3, n_groups: 8, film_scale: true };
    let map = VarMap::new();
    let net = ConditionalUnet1d::new(&config, VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu)).unwrap();
    let x = Tensor::randn(0f64, 1., (2, 8, 1), &Device::Cpu).unwrap();
    let steps = Tensor::new(&[3f64, 40.], &Device::Cpu).unwrap();
    let cond = Tensor::randn(0f64, 1., (2, 2), &Device::Cpu).unwrap();
    let target = Tensor::randn(0f64, 1., (2, 8, 1), &Device::Cpu).unwrap();
    let loss =
        |net: &ConditionalUnet1d| (net.forward(&x, &steps, &cond).unwrap() - &target).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap();
    let out = (net.forward(&x, &steps, &cond).unwrap() - &target).unwrap().sqr().unwrap().sum_all().unwrap();
    let grads = out.backward().unwrap();
    let vars: Vec<(String, Var)> = map.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    let mut worst = (0.0f64, String::new());
    for (name, var) in &vars {
        let g = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let base = var.as_tensor().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for i in [0, base.len() / 2, base.len() - 1] {
            let h = 1e-5;
            let shape = var.as_tensor().shape().clone();
            let mut p = base.clone();
            p[i] += h;
            var.set(&Tensor::from_vec(p.clone(), shape.clone(), &Device::Cpu).unwrap()).unwrap();
            let up = loss(&net);
            p[i] -= 2.0 * h;
            var.set(&Tensor::from_vec(p, shape.clone(), &Device::Cpu).unwrap()).unwrap();
            let down = loss(&net);
            var.set(&Tensor::from_vec(base.clone(), shape, &Device::Cpu).unwrap()).unwrap();
            let numeric = (up - down) / (2.0 * h);
            let err = (numeric - g[i]).abs() / (1.0 + numeric.abs());
            if err > worst.0 {
                worst = (err, format!("{name}[{i}]: autograd {} vs numeric {numeric}", g[i]));
            }
        }
    }
    assert!(worst.0 < 1e-4, "{}", worst.1);
}

#[test]
fn every_unet_parameter_receives_a_nonzero_gradient_in_f32() {
    // The f32 path is the fused one (Mish, GroupNorm); a parameter cut off from the loss would
    // train silently without moving.
    let config = UnetConfig { action_dim: 2, global_cond_dim: 3, step_embed_dim: 8, down_dims: vec![8, 16, 32], kernel_size: 3, n_groups: 4, film_scale: true };
    let map = VarMap::new();
    let net = ConditionalUnet1d::new(&config, VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu)).unwrap();
    let x = Tensor::randn(0f32, 1., (3, 8, 2), &Device::Cpu).unwrap();
    let steps = Tensor::new(&[3f32, 40., 99.], &Device::Cpu).unwrap();
    let cond = Tensor::randn(0f32, 1., (3, 3), &Device::Cpu).unwrap();
    let grads = net.forward(&x, &steps, &cond).unwrap().sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let vars = map.data().lock().unwrap().clone();
    assert!(vars.len() > 40, "{} parameters", vars.len());
    for (name, var) in vars {
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name} has no gradient"));
        let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(norm > 0.0 && norm.is_finite(), "{name}: gradient norm² {norm}");
    }
}
