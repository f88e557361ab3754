//! Diffusion Policy (Chi et al.; paper appendix B.1): ε-prediction with the conditional U-Net,
//! trained by DDPM, sampled by DDPM or DDIM, on actions normalized to [-1, 1].
//!
//! Shapes: B batch, T prediction horizon, A action width, G conditioning width (the flattened
//! observation history: observations, workspace tokens or keyframes, by method).
//!
//! ```text
//! obs horizon To = 2:        |o_{t-1} o_t|
//! prediction horizon T = 16: |a_{t-1} a_t a_{t+1} ... a_{t+14}|
//! executed Ta = 8:                 |a_t ... a_{t+7}|
//! ```

use candle_core::{Device, Result, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::noise_scheduler::{NoiseScheduler, NoiseSchedulerConfig, Sampler};
use super::seeded_init::normals;
use super::unet::{ConditionalUnet1d, UnetConfig};

/// Policy sizes and sampling (the paper's table: To 2, Ta 8, T 16).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionPolicyConfig {
    /// The noise-prediction network.
    pub unet: UnetConfig,
    /// The noise schedule.
    pub scheduler: NoiseSchedulerConfig,
    /// Observations conditioned on (To).
    pub obs_horizon: usize,
    /// Actions executed per prediction (Ta).
    pub action_horizon: usize,
    /// Actions predicted (T).
    pub pred_horizon: usize,
    /// Sampler at inference.
    pub sampler: Sampler,
    /// Denoising steps at inference.
    pub inference_steps: usize,
}

impl DiffusionPolicyConfig {
    /// Checks horizons against each other and against the U-Net's down-sampling.
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.unet.validate()?;
        self.unet.check_horizon(self.pred_horizon)?;
        if self.obs_horizon == 0 || self.action_horizon == 0 {
            return Err(format!("obs_horizon and action_horizon must be at least 1 (got {} and {})", self.obs_horizon, self.action_horizon));
        }
        if self.obs_horizon + self.action_horizon - 1 > self.pred_horizon {
            return Err(format!(
                "need obs_horizon + action_horizon - 1 <= pred_horizon (got {} + {} - 1 > {})",
                self.obs_horizon, self.action_horizon, self.pred_horizon
            ));
        }
        if self.inference_steps == 0 || self.inference_steps > self.scheduler.num_train_timesteps {
            return Err(format!("inference_steps must be in 1..={}", self.scheduler.num_train_timesteps));
        }
        Ok(())
    }
}

/// Min-max normalization of each component to [-1, 1] (a component with no range maps to 0).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MinMax {
    /// Minimum per component.
    pub min: Vec<f32>,
    /// Maximum per component.
    pub max: Vec<f32>,
}

impl MinMax {
    /// From per-component minima and maxima (as `stats.json` holds them).
    pub fn new(min: Vec<f32>, max: Vec<f32>) -> Self {
        Self { min, max }
    }
    fn scale(&self, i: usize) -> f32 {
        let r = self.max[i] - self.min[i];
        if r.abs() < 1e-8 { 0.0 } else { 2.0 / r }
    }
    /// Row-major values with `self.min.len()` components each, to [-1, 1].
    pub fn normalize(&self, values: &[f32]) -> Vec<f32> {
        let d = self.min.len();
        values.iter().enumerate().map(|(k, &v)| (v - self.min[k % d]) * self.scale(k % d) - if self.scale(k % d) == 0.0 { 0.0 } else { 1.0 }).collect()
    }
    /// The inverse of [`MinMax::normalize`].
    pub fn denormalize(&self, values: &[f32]) -> Vec<f32> {
        let d = self.min.len();
        values
            .iter()
            .enumerate()
            .map(|(k, &v)| if self.scale(k % d) == 0.0 { self.min[k % d] } else { (v + 1.0) / self.scale(k % d) + self.min[k % d] })
            .collect()
    }
}

/// The policy: network and schedule.
pub struct DiffusionPolicy {
    /// ε_θ.
    pub unet: ConditionalUnet1d,
    /// The schedule.
    pub scheduler: NoiseScheduler,
    /// The configuration.
    pub config: DiffusionPolicyConfig,
}

impl DiffusionPolicy {
    /// The DDPM training loss on normalized actions `[B, T, A]` under condition `[B, G]`:
    /// `MSE(ε, ε_θ(√ᾱ_k·a + √(1−ᾱ_k)·ε, k, cond))` with k uniform and ε ~ N(0, I) drawn from
    /// `seed`.
    pub fn loss(&self, actions: &Tensor, cond: &Tensor, seed: u64) -> Result<Tensor> {
        let (b, t, a) = actions.dims3()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let steps: Vec<usize> = (0..b).map(|_| rng.random_range(0..self.config.scheduler.num_train_timesteps)).collect();
        let eps = Tensor::from_vec(normals(&mut rng, b * t * a), (b, t, a), actions.device())?;
        let (wx, we): (Vec<f32>, Vec<f32>) = steps.iter().map(|&k| self.scheduler.add_noise_coefficients(k)).map(|(x, e)| (x as f32, e as f32)).unzip();
        let wx = Tensor::from_vec(wx, (b, 1, 1), actions.device())?;
        let we = Tensor::from_vec(we, (b, 1, 1), actions.device())?;
        let noisy = (actions.broadcast_mul(&wx)? + eps.broadcast_mul(&we)?)?;
        let k = Tensor::from_vec(steps.iter().map(|&k| k as f32).collect::<Vec<_>>(), b, actions.device())?;
        let pred = self.unet.forward(&noisy, &k, cond)?;
        (pred - eps)?.sqr()?.mean_all()
    }

    /// Samples normalized action sequences `[B, T, A]` for conditions `[B, G]`, all noise
    /// drawn from one stream seeded with `seed`.
    pub fn sample(&self, cond: &Tensor, seed: u64) -> Result<Tensor> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.sample_with(cond, |n| normals(&mut rng, n))
    }

    /// As [`Self::sample`], row `i`'s noise from its own stream seeded with `seeds[i]`: a row's
    /// draws do not depend on which other rows share its batch.
    pub fn sample_rows(&self, cond: &Tensor, seeds: &[u64]) -> Result<Tensor> {
        if seeds.len() != cond.dim(0)? {
            candle_core::bail!("{} seeds for {} conditions", seeds.len(), cond.dim(0)?);
        }
        let mut rngs: Vec<ChaCha8Rng> = seeds.iter().map(|&s| ChaCha8Rng::seed_from_u64(s)).collect();
        self.sample_with(cond, |n| {
            let per_row = n / rngs.len().max(1);
            rngs.iter_mut().flat_map(|rng| normals(rng, per_row)).collect()
        })
    }

    /// As [`Self::sample`] from the given initial noise `[B, T, A]` (row-major): the DDIM
    /// sampler then draws nothing more, which is how another implementation's samples are
    /// compared with ours (`wksp export-policy --lerobot`).
    pub fn sample_from_noise(&self, cond: &Tensor, noise: Vec<f32>) -> Result<Tensor> {
        let want = cond.dim(0)? * self.config.pred_horizon * self.config.unet.action_dim;
        if noise.len() != want || self.config.sampler != Sampler::Ddim {
            candle_core::bail!("{} noise values for {want}, or a sampler other than DDIM (which draws more noise)", noise.len());
        }
        let mut noise = Some(noise);
        self.sample_with(cond, |_| noise.take().unwrap_or_default())
    }

    /// The sampling loop; `noise(n)` draws `n = B * T * A` standard normals, row-major.
    fn sample_with(&self, cond: &Tensor, mut noise: impl FnMut(usize) -> Vec<f32>) -> Result<Tensor> {
        let b = cond.dim(0)?;
        let (t, a) = (self.config.pred_horizon, self.config.unet.action_dim);
        let device: &Device = cond.device();
        let mut x = Tensor::from_vec(noise(b * t * a), (b, t, a), device)?;
        let plan = self.scheduler.plan(self.config.sampler, self.config.inference_steps).map_err(candle_core::Error::wrap)?;
        let range = self.scheduler.config().clip_sample_range;
        for k in &plan {
            let steps = Tensor::from_vec(vec![k.t as f32; b], b, device)?;
            let eps = self.unet.forward(&x, &steps, cond)?;
            let mut x0 = ((&x - (&eps * k.sqrt_one_minus_alpha_prod)?)? / k.sqrt_alpha_prod)?;
            if self.scheduler.config().clip_sample {
                x0 = x0.clamp(-range, range)?;
            }
            let mut next = ((x0 * k.a)? + (&x * k.b)?)?;
            if k.c != 0.0 {
                next = (next + (&eps * k.c)?)?;
            }
            if k.sigma > 0.0 {
                next = (next + (Tensor::from_vec(noise(b * t * a), (b, t, a), device)? * k.sigma)?)?;
            }
            // Detached: only the last sample is needed, not the graph of every denoising pass.
            x = next.detach();
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_max_round_trips_and_maps_to_the_unit_interval() {
        let n = MinMax::new(vec![0.0, -2.0, 5.0], vec![4.0, 2.0, 5.0]);
        let x = [1.0, 0.0, 5.0, 4.0, -2.0, 5.0];
        let y = n.normalize(&x);
        assert_eq!(y, vec![-0.5, 0.0, 0.0, 1.0, -1.0, 0.0]);
        assert_eq!(n.denormalize(&y), x.to_vec());
    }

    #[test]
    fn bad_horizons_are_named() {
        let unet =
            UnetConfig { action_dim: 1, global_cond_dim: 2, step_embed_dim: 16, down_dims: vec![16, 32, 64], kernel_size: 5, n_groups: 8, film_scale: true };
        let c = DiffusionPolicyConfig {
            unet,
            scheduler: Default::default(),
            obs_horizon: 2,
            action_horizon: 8,
            pred_horizon: 18,
            sampler: Sampler::Ddim,
            inference_steps: 10,
        };
        assert!(c.validate().unwrap_err().contains("multiple of 4"));
        let c = DiffusionPolicyConfig { pred_horizon: 8, ..c };
        assert!(c.validate().unwrap_err().contains("obs_horizon + action_horizon"));
        assert!(DiffusionPolicyConfig { pred_horizon: 16, ..c }.validate().is_ok());
    }
}
