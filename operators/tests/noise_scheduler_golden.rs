//! wksp's noise scheduler against diffusers' DDPMScheduler and DDIMScheduler: the golden file
//! `data/golden/noise_scheduler.json`, made by `data/golden/make_noise_scheduler_golden.py`.

use serde_json::Value;
use wksp_operators::models::noise_scheduler::{NoiseScheduler, NoiseSchedulerConfig, Sampler};

fn golden() -> Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../data/golden/noise_scheduler.json");
    serde_json::from_str(&std::fs::read_to_string(path).expect("golden file")).unwrap()
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol * (1.0 + w.abs()), "{what}[{i}]: {g} vs diffusers {w}");
    }
}

#[test]
fn schedule_and_forward_process_match_diffusers() {
    let g = golden();
    let s = NoiseScheduler::new(NoiseSchedulerConfig::default()).unwrap();
    let ours: Vec<f32> = s.alphas_cumprod().iter().map(|&a| a as f32).collect();
    assert_close(&ours, &floats(&g["alphas_cumprod"]), 1e-6, "alphas_cumprod");
    let (x, e) = (floats(&g["sample"]), floats(&g["model_output"]));
    let (wx, we) = s.add_noise_coefficients(37);
    let noisy: Vec<f32> = x.iter().zip(&e).map(|(x, e)| (wx * f64::from(*x) + we * f64::from(*e)) as f32).collect();
    assert_close(&noisy, &floats(&g["add_noise_t37"]), 1e-5, "add_noise");
}

#[test]
fn ddpm_and_ddim_steps_match_diffusers() {
    let g = golden();
    let s = NoiseScheduler::new(NoiseSchedulerConfig::default()).unwrap();
    let (x, e) = (floats(&g["sample"]), floats(&g["model_output"]));
    for (sampler, name, steps) in [(Sampler::Ddpm, "ddpm", 100), (Sampler::Ddpm, "ddpm", 10), (Sampler::Ddim, "ddim", 10), (Sampler::Ddim, "ddim", 16)] {
        let want: Vec<usize> = g[format!("{name}_{steps}_timesteps")].as_array().unwrap().iter().map(|t| t.as_u64().unwrap() as usize).collect();
        assert_eq!(s.timesteps(steps).unwrap(), want, "{name} {steps} timesteps");
        let plan = s.plan(sampler, steps).unwrap();
        let mut checked = 0;
        for k in &plan {
            let key = match sampler {
                Sampler::Ddpm => format!("ddpm_{steps}_t{}_prev_sample", k.t),
                Sampler::Ddim => format!("ddim_{steps}_t{}_prev_sample", k.t),
            };
            let Some(want) = g.get(&key) else { continue };
            let noise = g.get(format!("ddpm_{steps}_t{}_noise", k.t)).map(floats).unwrap_or_default();
            assert_close(&s.step(k, &x, &e, &noise), &floats(want), 1e-5, &key);
            checked += 1;
        }
        assert_eq!(checked, 3, "{name} {steps}: three steps in the golden file");
    }
}
