//! Exponential moving average of weights, as Diffusion Policy keeps it (its `EMAModel`:
//! `decay = 1 − (1 + step / inv_gamma)^(−power)`, clamped to [0, max_decay], 0 for the first
//! step).

use candle_core::{Result, Tensor, Var};
use serde::{Deserialize, Serialize};

/// EMA parameters (Diffusion Policy's defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EmaConfig {
    /// Warmup denominator.
    pub inv_gamma: f64,
    /// Warmup exponent.
    pub power: f64,
    /// Upper bound of the decay.
    pub max_decay: f64,
}

impl Default for EmaConfig {
    fn default() -> Self {
        Self { inv_gamma: 1.0, power: 0.75, max_decay: 0.9999 }
    }
}

impl EmaConfig {
    /// The decay used at optimization step `step` (1-based: the first update copies).
    pub fn decay(&self, step: u64) -> f64 {
        let s = step.saturating_sub(1) as f64;
        if s <= 0.0 {
            return 0.0;
        }
        (1.0 - (1.0 + s / self.inv_gamma).powf(-self.power)).clamp(0.0, self.max_decay)
    }
}

/// Averaged copies of a set of variables.
pub struct Ema {
    config: EmaConfig,
    shadow: Vec<(Var, Tensor)>,
    step: u64,
}

impl Ema {
    /// Starts averaging `vars` (the shadow starts as a copy).
    pub fn new(vars: &[Var], config: EmaConfig) -> Result<Self> {
        Ok(Self { config, shadow: vars.iter().map(|v| Ok((v.clone(), v.as_detached_tensor().copy()?))).collect::<Result<_>>()?, step: 0 })
    }

    /// Folds the current weights in (call after each optimizer step).
    pub fn update(&mut self) -> Result<()> {
        self.step += 1;
        let d = self.config.decay(self.step);
        for (var, avg) in &mut self.shadow {
            // Detached: a tracked average would record the previous one as its input, and every
            // step's average would stay alive through that chain.
            *avg = ((&*avg * d)? + (var.as_detached_tensor() * (1.0 - d))?)?.detach();
        }
        Ok(())
    }

    /// The averaged weights, in the order of the variables given to [`Ema::new`].
    pub fn averaged(&self) -> Vec<Tensor> {
        self.shadow.iter().map(|(_, t)| t.clone()).collect()
    }

    /// Updates folded in so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Restores the average and the update count of an interrupted run (tensors in the order
    /// of [`Ema::averaged`]).
    pub fn restore(&mut self, averaged: Vec<Tensor>, step: u64) -> Result<()> {
        if averaged.len() != self.shadow.len() {
            candle_core::bail!("EMA state holds {} tensors, the model {}", averaged.len(), self.shadow.len());
        }
        for ((_, avg), saved) in self.shadow.iter_mut().zip(averaged) {
            *avg = saved;
        }
        self.step = step;
        Ok(())
    }

    /// Swaps the averaged weights into the variables (and the live ones into the shadow), so
    /// that evaluation uses the average; call again to swap back.
    pub fn swap(&mut self) -> Result<()> {
        for (var, avg) in &mut self.shadow {
            let live = var.as_detached_tensor().copy()?;
            var.set(avg)?;
            *avg = live;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn decay_follows_the_warmup_formula() {
        let c = EmaConfig::default();
        assert_eq!(c.decay(1), 0.0);
        assert!((c.decay(2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
        assert!((c.decay(10_000_000) - 0.9999).abs() < 1e-12);
    }

    #[test]
    fn the_average_tracks_and_swaps() {
        let v = Var::new(&[0.0f32], &Device::Cpu).unwrap();
        let mut ema = Ema::new(std::slice::from_ref(&v), EmaConfig::default()).unwrap();
        v.set(&Tensor::new(&[1.0f32], &Device::Cpu).unwrap()).unwrap();
        ema.update().unwrap(); // decay 0: copy
        v.set(&Tensor::new(&[3.0f32], &Device::Cpu).unwrap()).unwrap();
        ema.update().unwrap();
        let d = EmaConfig::default().decay(2) as f32;
        let want = d * 1.0 + (1.0 - d) * 3.0;
        assert!((ema.averaged()[0].to_vec1::<f32>().unwrap()[0] - want).abs() < 1e-6);
        ema.swap().unwrap();
        assert!((v.as_tensor().to_vec1::<f32>().unwrap()[0] - want).abs() < 1e-6);
        ema.swap().unwrap();
        assert_eq!(v.as_tensor().to_vec1::<f32>().unwrap()[0], 3.0);
    }

    #[test]
    fn the_average_keeps_no_graph_across_steps() {
        // A tracked average records the previous one as its input: every step would stay alive.
        let v = Var::new(&[0.0f32, 1.0], &Device::Cpu).unwrap();
        let mut ema = Ema::new(std::slice::from_ref(&v), EmaConfig::default()).unwrap();
        assert!(!ema.averaged()[0].track_op());
        for step in 0..3 {
            v.set(&Tensor::new(&[step as f32, 2.0], &Device::Cpu).unwrap()).unwrap();
            ema.update().unwrap();
            assert!(!ema.averaged()[0].track_op(), "step {step}");
        }
        ema.swap().unwrap();
        assert!(!ema.averaged()[0].track_op());
    }
}
