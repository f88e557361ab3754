//! Reproducible parameter initialization: a `VarBuilder` backend that fills a `VarMap` following
//! each parameter's `Init` hint from a generator seeded by (seed, parameter name), and seeded
//! normal draws for everything else. candle's own random tensors come from a global RNG that
//! cannot be seeded on CPU.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::{Init, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Fills `map` with parameters drawn from (seed, name).
pub struct SeededVarMap {
    map: VarMap,
    seed: u64,
}

impl SeededVarMap {
    /// A `VarBuilder` over `map` whose new parameters are seeded by `seed`.
    pub fn builder(map: &VarMap, seed: u64, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(Self { map: map.clone(), seed }), DType::F32, device.clone())
    }
}

/// A standard normal from a seeded generator (Box–Muller).
pub fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    let (u, v): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random());
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// `n` standard normals as f32 (slots, diffusion noise).
pub fn normals(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| standard_normal(rng) as f32).collect()
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, shape: Shape, name: &str, init: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.map.data().lock().map_err(|_| candle_core::Error::Msg("var map poisoned".into()))?;
        if let Some(v) = data.get(name) {
            if v.shape() != &shape {
                candle_core::bail!("parameter {name} has shape {:?}, asked for {shape:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let mut rng =
            ChaCha8Rng::seed_from_u64(crate::stages::label::mix(self.seed, u64::from_str_radix(&crate::dataset::fingerprint(&[name]), 16).unwrap_or(0), 7));
        let n = shape.elem_count();
        let values: Vec<f32> = match init {
            Init::Const(c) => vec![c as f32; n],
            Init::Uniform { lo, up } => (0..n).map(|_| rng.random_range(lo..up) as f32).collect(),
            Init::Randn { mean, stdev } => (0..n).map(|_| (mean + stdev * standard_normal(&mut rng)) as f32).collect(),
            Init::Kaiming { dist, fan, non_linearity } => {
                let std = non_linearity.gain() / (fan.for_shape(&shape) as f64).sqrt();
                match dist {
                    NormalOrUniform::Uniform => {
                        let bound = 3f64.sqrt() * std;
                        (0..n).map(|_| rng.random_range(-bound..bound) as f32).collect()
                    }
                    NormalOrUniform::Normal => (0..n).map(|_| (std * standard_normal(&mut rng)) as f32).collect(),
                }
            }
        };
        let var = Var::from_tensor(&Tensor::from_vec(values, shape, dev)?.to_dtype(dtype)?)?;
        let tensor = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(tensor)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("parameter {name} needs a shape to be created")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map.data().lock().map(|d| d.contains_key(name)).unwrap_or(false)
    }
}
