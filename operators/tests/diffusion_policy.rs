//! The diffusion policy learns a conditional, multimodal action distribution: under condition
//! "+" every action is +0.8, under "−" every action is −0.8, and under "?" half the
//! demonstrations go each way. Samples must follow the condition and, under "?", commit to one
//! mode instead of averaging to 0 (what a regression policy would do).

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use wksp_operators::models::diffusion_policy::{DiffusionPolicy, DiffusionPolicyConfig};
use wksp_operators::models::ema::{Ema, EmaConfig};
use wksp_operators::models::noise_scheduler::{NoiseScheduler, NoiseSchedulerConfig, Sampler};
use wksp_operators::models::optim::{AdamW, AdamWConfig, WarmupCosine};
use wksp_operators::models::seeded_init::SeededVarMap;
use wksp_operators::models::unet::{ConditionalUnet1d, UnetConfig};

const CONDS: [[f32; 2]; 3] = [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]];

fn batch(step: u64, b: usize, t: usize) -> (Tensor, Tensor) {
    let (mut cond, mut act) = (Vec::new(), Vec::new());
    for i in 0..b {
        let which = (i + step as usize) % 3;
        cond.extend(CONDS[which]);
        let sign = match which {
            0 => 1.0,
            1 => -1.0,
            _ => {
                if (i / 3 + step as usize).is_multiple_of(2) {
                    1.0
                } else {
                    -1.0
                }
            }
        };
        act.extend(std::iter::repeat_n(0.8f32 * sign, t));
    }
    (Tensor::from_vec(act, (b, t, 1), &Device::Cpu).unwrap(), Tensor::from_vec(cond, (b, 2), &Device::Cpu).unwrap())
}

#[test]
fn samples_follow_the_condition_and_keep_both_modes() {
    let unet = UnetConfig { action_dim: 1, global_cond_dim: 2, step_embed_dim: 16, down_dims: vec![16, 32], kernel_size: 3, n_groups: 8, film_scale: true };
    let config = DiffusionPolicyConfig {
        unet,
        scheduler: NoiseSchedulerConfig::default(),
        obs_horizon: 1,
        action_horizon: 4,
        pred_horizon: 8,
        sampler: Sampler::Ddim,
        inference_steps: 10,
    };
    config.validate().unwrap();
    let map = VarMap::new();
    let vb: VarBuilder = SeededVarMap::builder(&map, 1, &Device::Cpu);
    let policy = DiffusionPolicy {
        unet: ConditionalUnet1d::new(&config.unet, vb).unwrap(),
        scheduler: NoiseScheduler::new(config.scheduler.clone()).unwrap(),
        config: config.clone(),
    };
    let named: HashMap<String, Var> = map.data().lock().unwrap().clone();
    let vars: Vec<Var> = named.values().cloned().collect();
    let mut opt = AdamW::new(named, AdamWConfig { weight_decay: 1e-6, beta1: 0.95, ..Default::default() }).unwrap();
    let mut ema = Ema::new(&vars, EmaConfig::default()).unwrap();
    let schedule = WarmupCosine { base: 3e-3, warmup: 20, total: 600 };
    for step in 0..600 {
        let (actions, cond) = batch(step, 48, 8);
        let loss = policy.loss(&actions, &cond, step).unwrap();
        opt.step(&loss.backward().unwrap(), schedule.lr(step)).unwrap();
        ema.update().unwrap();
    }
    ema.swap().unwrap();
    let n = 30;
    let cond: Vec<f32> = CONDS.iter().flat_map(|c| std::iter::repeat_n(c.to_vec(), n).flatten()).collect();
    let cond = Tensor::from_vec(cond, (3 * n, 2), &Device::Cpu).unwrap();
    let samples = policy.sample(&cond, 99).unwrap().mean(1).unwrap().squeeze(1).unwrap().to_vec1::<f32>().unwrap();
    let (plus, minus, either) = (&samples[..n], &samples[n..2 * n], &samples[2 * n..]);
    let frac = |xs: &[f32], f: &dyn Fn(f32) -> bool| xs.iter().filter(|&&x| f(x)).count() as f64 / xs.len() as f64;
    eprintln!("'+': {plus:?}\n'-': {minus:?}\n'?': {either:?}");
    let mean = |xs: &[f32]| xs.iter().sum::<f32>() / xs.len() as f32;
    assert!(frac(plus, &|x| x > 0.0) > 0.95 && mean(plus) > 0.5, "'+' samples: {plus:?}");
    assert!(frac(minus, &|x| x < 0.0) > 0.95 && mean(minus) < -0.5, "'-' samples: {minus:?}");
    assert!(frac(either, &|x| x.abs() > 0.4) > 0.8, "'?' samples commit to a mode: {either:?}");
    assert!(frac(either, &|x| x > 0.4) > 0.15 && frac(either, &|x| x < -0.4) > 0.15, "'?' keeps both modes: {either:?}");
    let _ = DType::F32;
}
