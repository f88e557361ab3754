//! Training utilities candle lacks: AdamW with savable state, a linear-warmup cosine schedule,
//! and gradient clipping by global norm.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Tensor, Var};
use serde::{Deserialize, Serialize};

/// AdamW hyperparameters (PyTorch's defaults but for the learning rate).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamWConfig {
    /// β1.
    pub beta1: f64,
    /// β2.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// AdamW (Loshchilov & Hutter) over named variables, as `torch.optim.AdamW` updates them.
pub struct AdamW {
    config: AdamWConfig,
    vars: Vec<(String, Var)>,
    moments: HashMap<String, (Tensor, Tensor)>,
    step: u64,
}

impl AdamW {
    /// An optimizer over `vars` (sorted by name, so that its state is deterministic).
    pub fn new(vars: HashMap<String, Var>, config: AdamWConfig) -> Result<Self> {
        let mut vars: Vec<(String, Var)> = vars.into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let moments = vars.iter().map(|(n, v)| Ok((n.clone(), (v.zeros_like()?, v.zeros_like()?)))).collect::<Result<_>>()?;
        Ok(Self { config, vars, moments, step: 0 })
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// One update with learning rate `lr`; variables without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step_with(grads, lr, true)
    }

    /// [`AdamW::step`], with f32 variables updated by [`fused_update`] when `fused` (other
    /// dtypes, and f32 otherwise, take [`composed_update`]).
    fn step_with(&mut self, grads: &GradStore, lr: f64, fused: bool) -> Result<()> {
        self.step += 1;
        let c = self.config;
        let bias_corrections = [1.0 - c.beta1.powi(self.step as i32), 1.0 - c.beta2.powi(self.step as i32)];
        for (name, var) in &self.vars {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let (m, v) = self.moments.get_mut(name).ok_or_else(|| candle_core::Error::Msg(format!("no moments for {name}")))?;
            let update = if fused && var.dtype() == DType::F32 { fused_update } else { composed_update };
            let (new_m, new_v, new_p) = update(c, bias_corrections, lr, &g.contiguous()?, m, v, var.as_tensor())?;
            (*m, *v) = (new_m, new_v);
            var.set(&new_p)?;
        }
        Ok(())
    }

    /// Saves the moments (`m.<name>`, `v.<name>`) as safetensors; the step count goes with the
    /// caller's run state.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut tensors = HashMap::new();
        for (name, (m, v)) in &self.moments {
            tensors.insert(format!("m.{name}"), m.clone());
            tensors.insert(format!("v.{name}"), v.clone());
        }
        candle_core::safetensors::save(&tensors, path)
    }

    /// Restores moments saved by [`AdamW::save`] and the step count.
    pub fn load(&mut self, path: &Path, step: u64) -> Result<()> {
        let tensors = candle_core::safetensors::load(path, &candle_core::Device::Cpu)?;
        for (name, (m, v)) in self.moments.iter_mut() {
            let get = |k: String| tensors.get(&k).cloned().ok_or_else(|| candle_core::Error::Msg(format!("{}: optimizer state lacks {k}", path.display())));
            *m = get(format!("m.{name}"))?;
            *v = get(format!("v.{name}"))?;
        }
        self.step = step;
        Ok(())
    }
}

/// Linear warmup to `base` over `warmup` steps, then cosine decay to 0 at `total`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WarmupCosine {
    /// Peak learning rate.
    pub base: f64,
    /// Warmup steps.
    pub warmup: u64,
    /// Total steps.
    pub total: u64,
}

impl WarmupCosine {
    /// The learning rate of step `step` (0-based).
    pub fn lr(&self, step: u64) -> f64 {
        if step < self.warmup {
            return self.base * (step + 1) as f64 / self.warmup as f64;
        }
        let span = self.total.saturating_sub(self.warmup).max(1) as f64;
        let progress = ((step - self.warmup) as f64 / span).min(1.0);
        self.base * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

/// The settings every trainer shares, checked before a step runs: one line naming the first
/// that is out of range (NaN fails every check).
pub fn check_training(what: &str, lr: f64, grad_clip: f64, batch_size: usize, every: (&str, u64)) -> std::result::Result<(), String> {
    if !(lr.is_finite() && lr > 0.0) {
        return Err(format!("{what}: lr must be a positive number, got {lr}"));
    }
    if !(grad_clip.is_finite() && grad_clip > 0.0) {
        return Err(format!("{what}: grad_clip must be a positive number, got {grad_clip}"));
    }
    if batch_size == 0 {
        return Err(format!("{what}: batch_size must be at least 1"));
    }
    if every.1 == 0 {
        return Err(format!("{what}: {} must be at least 1", every.0));
    }
    Ok(())
}

/// A loss that must be finite to take the step: training stops at the first that is not, before
/// its update reaches the weights.
pub fn finite_loss(what: &str, step: u64, loss: f64) -> std::result::Result<f64, String> {
    if loss.is_finite() {
        Ok(loss)
    } else {
        Err(format!("{what}: the loss of step {} is {loss}; stopped before applying it (the last checkpoint is intact)", step + 1))
    }
}

/// Scales the gradients of `vars` so that their global L2 norm is at most `max_norm`; returns
/// the norm before clipping (as `torch.nn.utils.clip_grad_norm_`).
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    let mut total = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            total += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
        }
    }
    let norm = total.sqrt();
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// One AdamW update of variable `p` as tensor ops: `(m, v, p)` after it.
fn composed_update(c: AdamWConfig, [bc1, bc2]: [f64; 2], lr: f64, g: &Tensor, m: &Tensor, v: &Tensor, p: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
    // Detached, like the EMA: moments outlive the step and must not chain them.
    let m = ((m * c.beta1)? + (g * (1.0 - c.beta1))?)?.detach();
    let v = ((v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?.detach();
    let update = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + c.eps)?)?;
    let p = ((p * (1.0 - lr * c.weight_decay))? - (update * lr)?)?;
    Ok((m, v, p))
}

/// One AdamW update of an f32 variable `p` in one pass: `(m, v, p)` after it, new detached
/// tensors. The same f32 operations in the same order as [`composed_update`] (candle's
/// `t * s`, `t / s` and `t + s` are `t · s' + a'` with `s'` and `a'` rounded to f32), so the
/// two are bit-identical (test below); composed, it was twelve tensor ops, each a pass and a
/// buffer, per variable.
fn fused_update(c: AdamWConfig, [bc1, bc2]: [f64; 2], lr: f64, g: &Tensor, m: &Tensor, v: &Tensor, p: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
    let values = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
    let (g, mut m_out, mut v_out, mut p_out) = (values(g)?, values(m)?, values(v)?, values(p)?);
    if [m_out.len(), v_out.len(), p_out.len()] != [g.len(); 3] {
        candle_core::bail!("adamw: gradient of {} values for a variable of {}", g.len(), p_out.len());
    }
    let (b1, one_minus_b1, b2, one_minus_b2) = (c.beta1 as f32, (1.0 - c.beta1) as f32, c.beta2 as f32, (1.0 - c.beta2) as f32);
    let (inv_bc1, inv_bc2, eps) = ((1.0 / bc1) as f32, (1.0 / bc2) as f32, c.eps as f32);
    let (decay, lr32) = ((1.0 - lr * c.weight_decay) as f32, lr as f32);
    for (((m, v), p), &g) in m_out.iter_mut().zip(v_out.iter_mut()).zip(p_out.iter_mut()).zip(&g) {
        // `+ 0.0` where candle's affine adds its zero offset (it turns -0.0 into 0.0).
        *m = (*m * b1 + 0.0) + (g * one_minus_b1 + 0.0);
        *v = (*v * b2 + 0.0) + ((g * g) * one_minus_b2 + 0.0);
        let update = (*m * inv_bc1 + 0.0) / ((*v * inv_bc2 + 0.0).sqrt() * 1.0 + eps);
        *p = (*p * decay + 0.0) - (update * lr32 + 0.0);
    }
    let shape = p.shape();
    Ok((Tensor::from_vec(m_out, shape, p.device())?, Tensor::from_vec(v_out, shape, p.device())?, Tensor::from_vec(p_out, shape, p.device())?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn adamw_matches_the_closed_form_first_step() {
        // Step 1 of Adam moves each weight by lr · sign(g) (bias-corrected m/√v = g/|g|), after
        // decay by lr·wd.
        let w = Var::new(&[1.0f32, -2.0], &Device::Cpu).unwrap();
        let mut opt = AdamW::new(HashMap::from([("w".to_string(), w.clone())]), AdamWConfig { weight_decay: 0.1, ..Default::default() }).unwrap();
        let loss = (w.as_tensor() * Tensor::new(&[3.0f32, 0.5], &Device::Cpu).unwrap()).unwrap().sum_all().unwrap();
        opt.step(&loss.backward().unwrap(), 0.01).unwrap();
        let got = w.as_tensor().to_vec1::<f32>().unwrap();
        let want = [1.0 * (1.0 - 0.001) - 0.01, -2.0 * (1.0 - 0.001) - 0.01];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{g} vs {w}");
        }
    }

    #[test]
    fn schedule_warms_up_then_decays_to_zero() {
        let s = WarmupCosine { base: 1e-3, warmup: 10, total: 110 };
        assert!((s.lr(0) - 1e-4).abs() < 1e-12 && (s.lr(9) - 1e-3).abs() < 1e-12);
        assert!((s.lr(60) - 5e-4).abs() < 1e-12 && s.lr(110) < 1e-12);
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        let a = Var::new(&[3.0f32], &Device::Cpu).unwrap();
        let b = Var::new(&[4.0f32], &Device::Cpu).unwrap();
        let loss = ((a.as_tensor() * 3.0).unwrap() + (b.as_tensor() * 4.0).unwrap()).unwrap().sum_all().unwrap();
        let mut grads = loss.backward().unwrap();
        let norm = clip_grad_norm(&mut grads, &[a.clone(), b.clone()], 1.0).unwrap();
        assert!((norm - 5.0).abs() < 1e-6);
        let ga = grads.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap()[0];
        let gb = grads.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!(((ga * ga + gb * gb).sqrt() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn the_fused_update_is_bit_identical_to_the_composed_one() {
        let dev = Device::Cpu;
        let c = AdamWConfig { beta1: 0.95, beta2: 0.999, eps: 1e-8, weight_decay: 1e-6 };
        let start = Tensor::randn(0f32, 1.0, (40, 50), &dev).unwrap();
        let (fused, composed) = (Var::from_tensor(&start).unwrap(), Var::from_tensor(&start).unwrap());
        let mut a = AdamW::new(HashMap::from([("w".to_string(), fused.clone())]), c).unwrap();
        let mut b = AdamW::new(HashMap::from([("w".to_string(), composed.clone())]), c).unwrap();
        let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        let differing = |a: &Tensor, b: &Tensor| bits(a).iter().zip(bits(b)).filter(|(x, y)| *x != y).count();
        for step in 0..5 {
            // The same gradients for both, some exactly zero.
            let g = (Tensor::randn(0f32, 1.0, (40, 50), &dev).unwrap() * (step as f64 - 2.0)).unwrap().relu().unwrap();
            let grads = |w: &Var| (w.as_tensor() * &g).unwrap().sum_all().unwrap().backward().unwrap();
            a.step(&grads(&fused), 1e-3).unwrap();
            b.step_with(&grads(&composed), 1e-3, false).unwrap();
            assert_eq!(differing(fused.as_tensor(), composed.as_tensor()), 0, "weights after step {step}");
            let ((am, av), (bm, bv)) = (&a.moments["w"], &b.moments["w"]);
            assert_eq!((differing(am, bm), differing(av, bv)), (0, 0), "moments after step {step}");
        }
    }
}
