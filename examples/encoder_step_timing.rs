//! Where one workspace-encoder training step spends its time, at the `quick` preset's sizes on
//! PointGoal (batch 32 episodes, L = 32, width 64), or on patch tokens (`PATCHES DIM`, e.g.
//! `16 133 64 64`: a BalanceBar batch of 16 episodes of 133 frames of 8x8 built-in tokens, with
//! 8 decoder slots): prints milliseconds per phase, averaged over a few steps.
//! `cargo run --example encoder_step_timing [-- BATCH HORIZON [PATCHES DIM]]`. `wksp` keeps
//! freed memory in the heap (`mallopt` in main.rs); for the same allocator here, run it with
//! `MALLOC_MMAP_THRESHOLD_=2147483647 MALLOC_TRIM_THRESHOLD_=2147483647` (glibc's variables),
//! or page faults on every fresh buffer add a third to a patch-token step.

use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use wksp::operators::models::optim::{AdamW, AdamWConfig, clip_grad_norm};
use wksp::operators::models::seeded_init::SeededVarMap;
use wksp::operators::models::workspace::{ObservationInput, SetDecoder, SetLossConfig, WorkspaceEncoder, WorkspaceModelConfig, set_loss};

fn main() -> candle_core::Result<()> {
    let args: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let (b, t) = (args.first().copied().unwrap_or(32), args.get(1).copied().unwrap_or(32));
    let (patches, dim) = (args.get(2).copied().unwrap_or(0), args.get(3).copied().unwrap_or(3));
    let config = if patches > 0 {
        WorkspaceModelConfig {
            observation: ObservationInput::Patches { patches, dim },
            proprio_dim: 10,
            slots: 8,
            feature_dim: dim,
            ..WorkspaceModelConfig::state(dim, 10)
        }
    } else {
        WorkspaceModelConfig::state(3, 1)
    };
    let map = VarMap::new();
    let vb = SeededVarMap::builder(&map, 0, &Device::Cpu);
    let encoder = WorkspaceEncoder::new(&config, vb.pp("encoder"))?;
    let decoder = SetDecoder::new(&config, vb.pp("decoder"))?;
    let named = map.data().lock().map_err(|_| candle_core::Error::Msg("poisoned".into()))?.clone();
    let vars: Vec<Var> = named.values().cloned().collect();
    let mut opt = AdamW::new(named, AdamWConfig::default())?;
    let obs = if patches > 0 { Tensor::randn(0f32, 1., (b, t, patches, dim), &Device::Cpu)? } else { Tensor::randn(0f32, 1., (b, t, 3), &Device::Cpu)? };
    let proprio = Tensor::randn(0f32, 1., (b, t, config.proprio_dim), &Device::Cpu)?;
    let z = encoder.slot_inputs(b, t, |_| unreachable!("the presets' slot is learned"))?;
    let member: Vec<f32> = (0..config.feature_dim).map(|i| i as f32 / config.feature_dim as f32).collect();
    let targets: Vec<Vec<Vec<f32>>> = (0..b * t).map(|i| if i % t > t / 2 { vec![member.clone(), member.clone()] } else { vec![] }).collect();
    let phases = ["encoder forward", "decoder forward", "set loss (matching on CPU)", "backward", "clip + AdamW"];
    let mut ms = [0f64; 5];
    let steps = 5;
    for step in 0..=steps {
        let mut lap = Instant::now();
        let mut mark = |i: usize, ms: &mut [f64; 5]| {
            if step > 0 {
                ms[i] += lap.elapsed().as_secs_f64() * 1e3 / steps as f64;
            }
            lap = Instant::now();
        };
        let w = encoder.forward(&obs, &proprio, &z, true)?;
        mark(0, &mut ms);
        let (features, logits) = decoder.forward(&w.reshape((b * t, config.hidden))?, true)?;
        mark(1, &mut ms);
        let loss = set_loss(&features, &logits, &targets, &SetLossConfig::default())?;
        mark(2, &mut ms);
        let mut grads = loss.total.backward()?;
        mark(3, &mut ms);
        clip_grad_norm(&mut grads, &vars, 1.0)?;
        opt.step(&grads, 1e-3)?;
        mark(4, &mut ms);
    }
    println!("encoder training step, batch {b}, L {t}, patches {patches}, width {}: {:.1} ms", config.hidden, ms.iter().sum::<f64>());
    for (p, m) in phases.iter().zip(ms) {
        println!("  {p:<28} {m:8.1} ms");
    }
    Ok(())
}
