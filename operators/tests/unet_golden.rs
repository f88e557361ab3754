//! wksp's conditional U-Net against LeRobot's `DiffusionConditionalUnet1d`: the golden file
//! `data/golden/unet.safetensors` (weights as its state_dict names them, inputs, output), made
//! by `data/golden/make_unet_golden.py`. Also: every parameter gets a gradient, and horizons
//! the down-sampling cannot take are refused with a clear error.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use wksp_operators::models::unet::{ConditionalUnet1d, UnetConfig};

fn config() -> UnetConfig {
    UnetConfig { action_dim: 2, global_cond_dim: 6, step_embed_dim: 16, down_dims: vec![16, 32, 64], kernel_size: 5, n_groups: 8, film_scale: true }
}

#[test]
fn matches_lerobot_to_1e_4() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../data/golden/unet.safetensors");
    let tensors = candle_core::safetensors::load(path, &Device::Cpu).unwrap();
    let vb = VarBuilder::from_tensors(tensors.clone(), DType::F32, &Device::Cpu);
    let net = ConditionalUnet1d::new(&config(), vb.pp("net")).unwrap();
    let out = net.forward(&tensors["input.x"], &tensors["input.timestep"], &tensors["input.cond"]).unwrap();
    let diff = (out - &tensors["output"]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff < 1e-4, "max |wksp - lerobot| = {diff}");
}

#[test]
fn every_parameter_receives_a_gradient_and_bad_horizons_are_named() {
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let net = ConditionalUnet1d::new(&config(), vb).unwrap();
    let x = Tensor::randn(0f32, 1., (2, 16, 2), &Device::Cpu).unwrap();
    let steps = Tensor::new(&[3f32, 50.], &Device::Cpu).unwrap();
    let cond = Tensor::randn(0f32, 1., (2, 6), &Device::Cpu).unwrap();
    let loss = net.forward(&x, &steps, &cond).unwrap().sqr().unwrap().mean_all().unwrap();
    let grads = loss.backward().unwrap();
    for (name, var) in map.data().lock().unwrap().iter() {
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient"));
        let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(norm > 0.0 && norm.is_finite(), "{name}: gradient norm {norm}");
    }
    let err = net
        .forward(&Tensor::zeros((1, 6, 2), DType::F32, &Device::Cpu).unwrap(), &steps.narrow(0, 0, 1).unwrap(), &cond.narrow(0, 0, 1).unwrap())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("horizon 6") && err.contains("multiple of 4"), "{err}");
}
