//! Milliseconds per diffusion-policy training step (forward + loss, backward, AdamW) and per
//! DDIM replan, for the quick preset's U-Net on PointGoal-sized inputs.
//! `cargo run --example policy_step_timing -- [batch] [dims,comma,separated] [horizon] [action_dim] [cond_dim] [kernel] [step_embed]`
//! (defaults 64 32,64,128 8 1 6 3 32; the manipulation preset's U-Net on BalanceBar's
//! VanillaDP inputs: `64 64,128,256 8 10 20 5 64`)
use std::collections::HashMap;
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use wksp::operators::models::diffusion_policy::{DiffusionPolicy, DiffusionPolicyConfig};
use wksp::operators::models::noise_scheduler::{NoiseScheduler, NoiseSchedulerConfig, Sampler};
use wksp::operators::models::optim::{AdamW, AdamWConfig};
use wksp::operators::models::seeded_init::SeededVarMap;
use wksp::operators::models::unet::{ConditionalUnet1d, UnetConfig};

fn main() -> candle_core::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let b: usize = args.first().and_then(|s| s.parse().ok()).unwrap_or(64);
    let dims: Vec<usize> = args.get(1).map(|s| s.split(',').filter_map(|d| d.parse().ok()).collect()).unwrap_or(vec![32, 64, 128]);
    let t: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(8);
    let arg = |i: usize, default: usize| args.get(i).and_then(|s| s.parse().ok()).unwrap_or(default);
    let (a, g, kernel_size, step_embed_dim) = (arg(3, 1), arg(4, 6), arg(5, 3), arg(6, 32));
    let unet = UnetConfig { action_dim: a, global_cond_dim: g, step_embed_dim, down_dims: dims.clone(), kernel_size, n_groups: 8, film_scale: true };
    let config = DiffusionPolicyConfig {
        unet,
        scheduler: NoiseSchedulerConfig::default(),
        obs_horizon: 2,
        action_horizon: 4,
        pred_horizon: t,
        sampler: Sampler::Ddim,
        inference_steps: 10,
    };
    let map = VarMap::new();
    let policy = DiffusionPolicy {
        unet: ConditionalUnet1d::new(&config.unet, SeededVarMap::builder(&map, 0, &Device::Cpu))?,
        scheduler: NoiseScheduler::new(config.scheduler.clone()).map_err(candle_core::Error::wrap)?,
        config,
    };
    let named: HashMap<String, Var> = map.data().lock().unwrap().clone();
    let mut opt = AdamW::new(named, AdamWConfig::default())?;
    let actions = Tensor::zeros((b, t, a), candle_core::DType::F32, &Device::Cpu)?;
    let cond = Tensor::zeros((b, g), candle_core::DType::F32, &Device::Cpu)?;
    let (mut fwd, mut bwd, mut upd) = (0.0, 0.0, 0.0);
    let n = 20;
    for step in 0..n + 3 {
        let t0 = Instant::now();
        let loss = policy.loss(&actions, &cond, step)?;
        let t1 = Instant::now();
        let grads = loss.backward()?;
        let t2 = Instant::now();
        opt.step(&grads, 1e-3)?;
        let t3 = Instant::now();
        if step >= 3 {
            fwd += (t1 - t0).as_secs_f64();
            bwd += (t2 - t1).as_secs_f64();
            upd += (t3 - t2).as_secs_f64();
        }
    }
    let ms = |s: f64| 1e3 * s / n as f64;
    println!(
        "B {b} T {t} dims {dims:?}: train step {:.1} ms = forward+loss {:.1} + backward {:.1} + AdamW {:.1}",
        ms(fwd + bwd + upd),
        ms(fwd),
        ms(bwd),
        ms(upd)
    );
    let t0 = Instant::now();
    for i in 0..5 {
        policy.sample(&cond, i)?;
    }
    println!("DDIM replan (10 steps, batch {b}): {:.1} ms", 1e3 * t0.elapsed().as_secs_f64() / 5.0);
    Ok(())
}
