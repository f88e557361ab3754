//! The diffusion noise schedule of Diffusion Policy: DDPM training and sampling and DDIM
//! sampling, with the semantics of diffusers' `DDPMScheduler` and `DDIMScheduler`
//! (`squaredcos_cap_v2` betas, epsilon prediction, sample clipping, "leading" timestep spacing,
//! fixed-small variance, DDIM with eta 0 and `set_alpha_to_one`).
//!
//! Every step is an affine map `x_prev = a·x̂0 + b·x_t + σ·z` with `x̂0 = clip((x_t − √(1−ᾱ_t)·ε)/√ᾱ_t)`,
//! so tensor code needs only [`StepCoefficients`]. Checked against diffusers by the golden file
//! `data/golden/noise_scheduler.json` (made by `data/golden/make_noise_scheduler_golden.py`).

use serde::{Deserialize, Serialize};

use crate::core::error::{Error, Result};

/// Schedule parameters (Diffusion Policy's: 100 steps, `squaredcos_cap_v2`, clip at 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NoiseSchedulerConfig {
    /// Training diffusion steps T.
    pub num_train_timesteps: usize,
    /// Clip the predicted clean sample to [-clip_sample_range, clip_sample_range].
    pub clip_sample: bool,
    /// The clipping bound.
    pub clip_sample_range: f64,
}

impl Default for NoiseSchedulerConfig {
    fn default() -> Self {
        Self { num_train_timesteps: 100, clip_sample: true, clip_sample_range: 1.0 }
    }
}

/// How to sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampler {
    /// Ancestral DDPM sampling with fixed-small variance.
    Ddpm,
    /// Deterministic DDIM (eta = 0).
    Ddim,
}

/// `x_prev = a·x̂0 + b·x_t + sigma·z`, at one sampling step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepCoefficients {
    /// The timestep t this step starts from.
    pub t: usize,
    /// √ᾱ_t, to form x̂0.
    pub sqrt_alpha_prod: f64,
    /// √(1 − ᾱ_t), to form x̂0.
    pub sqrt_one_minus_alpha_prod: f64,
    /// Weight of x̂0.
    pub a: f64,
    /// Weight of x_t.
    pub b: f64,
    /// Weight of ε itself (DDIM keeps the model's ε; DDPM does not use it beyond x̂0).
    pub c: f64,
    /// Standard deviation of the added noise.
    pub sigma: f64,
}

/// A noise schedule.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseScheduler {
    config: NoiseSchedulerConfig,
    alphas_cumprod: Vec<f64>,
}

impl NoiseScheduler {
    /// The schedule of `config`.
    pub fn new(config: NoiseSchedulerConfig) -> Result<Self> {
        let n = config.num_train_timesteps;
        if n == 0 {
            return Err(Error::Config("noise scheduler: num_train_timesteps must be at least 1".into()));
        }
        // Nichol & Dhariwal's cosine schedule, betas capped at 0.999, as diffusers computes it
        // (in float32: the golden parity is to float32 precision).
        let alpha_bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let mut alphas_cumprod = Vec::with_capacity(n);
        let mut prod = 1.0f32;
        for i in 0..n {
            let beta = (1.0 - alpha_bar((i + 1) as f64 / n as f64) / alpha_bar(i as f64 / n as f64)).min(0.999) as f32;
            prod *= 1.0 - beta;
            alphas_cumprod.push(f64::from(prod));
        }
        Ok(Self { config, alphas_cumprod })
    }

    /// The configuration.
    pub fn config(&self) -> &NoiseSchedulerConfig {
        &self.config
    }

    /// ᾱ_t for t in 0..T.
    pub fn alphas_cumprod(&self) -> &[f64] {
        &self.alphas_cumprod
    }

    /// Forward process: `x_t = √ᾱ_t·x0 + √(1−ᾱ_t)·ε`, as (weight of x0, weight of ε).
    pub fn add_noise_coefficients(&self, t: usize) -> (f64, f64) {
        let a = self.alphas_cumprod[t.min(self.alphas_cumprod.len() - 1)];
        (a.sqrt(), (1.0 - a).sqrt())
    }

    /// The timesteps of an `steps`-step sampling run, descending ("leading" spacing).
    pub fn timesteps(&self, steps: usize) -> Result<Vec<usize>> {
        let n = self.config.num_train_timesteps;
        if steps == 0 || steps > n {
            return Err(Error::Config(format!("sampling steps must be in 1..={n}, got {steps}")));
        }
        let ratio = n / steps;
        Ok((0..steps).rev().map(|i| i * ratio).collect())
    }

    /// The coefficients of each step of an `steps`-step run of `sampler`, in order.
    pub fn plan(&self, sampler: Sampler, steps: usize) -> Result<Vec<StepCoefficients>> {
        let ratio = self.config.num_train_timesteps / steps.max(1);
        self.timesteps(steps)?
            .into_iter()
            .map(|t| {
                let alpha_prod = self.alphas_cumprod[t];
                let prev = t.checked_sub(ratio).map(|p| self.alphas_cumprod[p]);
                let alpha_prod_prev = prev.unwrap_or(1.0);
                let (beta_prod, beta_prod_prev) = (1.0 - alpha_prod, 1.0 - alpha_prod_prev);
                let base =
                    StepCoefficients { t, sqrt_alpha_prod: alpha_prod.sqrt(), sqrt_one_minus_alpha_prod: beta_prod.sqrt(), a: 0.0, b: 0.0, c: 0.0, sigma: 0.0 };
                Ok(match sampler {
                    Sampler::Ddpm => {
                        let current_alpha = alpha_prod / alpha_prod_prev;
                        let current_beta = 1.0 - current_alpha;
                        let variance = (beta_prod_prev / beta_prod * current_beta).max(1e-20);
                        StepCoefficients {
                            a: alpha_prod_prev.sqrt() * current_beta / beta_prod,
                            b: current_alpha.sqrt() * beta_prod_prev / beta_prod,
                            sigma: if t > 0 { variance.sqrt() } else { 0.0 },
                            ..base
                        }
                    }
                    Sampler::Ddim => StepCoefficients { a: alpha_prod_prev.sqrt(), c: beta_prod_prev.sqrt(), ..base },
                })
            })
            .collect()
    }

    /// One step on plain vectors: `x_t`, the model's ε and noise `z` (ignored where σ = 0).
    pub fn step(&self, k: &StepCoefficients, x: &[f32], eps: &[f32], z: &[f32]) -> Vec<f32> {
        let r = self.config.clip_sample_range;
        x.iter()
            .zip(eps)
            .enumerate()
            .map(|(i, (&x, &e))| {
                let (x, e) = (f64::from(x), f64::from(e));
                let mut x0 = (x - k.sqrt_one_minus_alpha_prod * e) / k.sqrt_alpha_prod;
                if self.config.clip_sample {
                    x0 = x0.clamp(-r, r);
                }
                let noise = if k.sigma > 0.0 { k.sigma * f64::from(z.get(i).copied().unwrap_or(0.0)) } else { 0.0 };
                (k.a * x0 + k.b * x + k.c * e + noise) as f32
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_is_monotone_and_ends_near_zero() {
        let s = NoiseScheduler::new(NoiseSchedulerConfig::default()).unwrap();
        let a = s.alphas_cumprod();
        assert!(a.windows(2).all(|w| w[1] < w[0]));
        assert!(a[0] > 0.999 && a[99] < 1e-3);
    }

    #[test]
    fn a_full_ddim_run_on_a_perfect_model_recovers_x0() {
        // With ε from the true x0, DDIM is exact: every x̂0 equals x0.
        let s = NoiseScheduler::new(NoiseSchedulerConfig::default()).unwrap();
        let x0 = [0.3f32, -0.7, 0.9];
        let eps = [0.5f32, -1.2, 0.1];
        let plan = s.plan(Sampler::Ddim, 10).unwrap();
        let (wx, we) = s.add_noise_coefficients(plan[0].t);
        let mut x: Vec<f32> = x0.iter().zip(&eps).map(|(a, e)| (wx * f64::from(*a) + we * f64::from(*e)) as f32).collect();
        for k in &plan {
            let e: Vec<f32> =
                x.iter().zip(&x0).map(|(xt, a)| ((f64::from(*xt) - k.sqrt_alpha_prod * f64::from(*a)) / k.sqrt_one_minus_alpha_prod) as f32).collect();
            x = s.step(k, &x, &e, &[]);
        }
        for (a, b) in x.iter().zip(&x0) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }

    #[test]
    fn step_counts_outside_the_schedule_are_refused() {
        let s = NoiseScheduler::new(NoiseSchedulerConfig::default()).unwrap();
        assert!(s.timesteps(0).is_err() && s.timesteps(101).is_err());
        assert_eq!(s.timesteps(4).unwrap(), vec![75, 50, 25, 0]);
    }
}
