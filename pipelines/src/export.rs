//! `wksp export-policy RUN --lerobot OUT`: a VanillaDP policy on state observations as a
//! LeRobot `pretrained_model` directory, which `DiffusionPolicy.from_pretrained(OUT)` and
//! `PolicyProcessorPipeline.from_pretrained(OUT, ...)` load (LeRobot 0.4.4).
//!
//! # Out
//! | file | what |
//! |---|---|
//! | `config.json` | LeRobot's `DiffusionConfig` (`"type": "diffusion"`): horizons, U-Net sizes, DDIM or DDPM schedule |
//! | `model.safetensors` | the U-Net's weights under LeRobot's names, `diffusion.unet.<wksp name>` (wksp's U-Net keys are LeRobot's) |
//! | `policy_preprocessor.json`, `policy_postprocessor.json` and their `*_normalizer_processor.safetensors` | the min-max normalization of the training data |
//! | `wksp_reference.safetensors` | `global_cond` `[2, G]`, `noise` `[2, T, A]` and wksp's DDIM `sample` `[2, T, A]` from them; a `raw_observation` with wksp's `normalized_observation`, and the `denormalized_action` of the sample's first action: for a check with LeRobot's code (`tests/interop/lerobot_policy.py`) |
//!
//! LeRobot's diffusion policy needs an image or an environment state beside the robot state,
//! so the observation is declared as `observation.state` (its first `robot_state_dims`
//! components) and `observation.environment_state` (the rest). LeRobot concatenates them per
//! step and flattens the `n_obs_steps` steps, which is wksp's condition vector exactly.
//!
//! Normalization: LeRobot's min-max maps an observation component with no range (max = min)
//! to -1, wksp's to 0; such a component is exported with min - 1 and max + 1, which LeRobot maps
//! to 0 as well. An action component with no range is exported as it is: both then unnormalize
//! it to its one value (LeRobot would normalize it to -1 for training, wksp to 0).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand::distr::{Distribution, Uniform};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use wksp_operators::dataset::writer::write_json;
use wksp_operators::learn::policy::Method;
use wksp_operators::learn::policy::train::TrainedPolicy;
use wksp_operators::models::diffusion_policy::MinMax;
use wksp_operators::models::noise_scheduler::Sampler;
use wksp_operators::{Error, Result};

/// What was exported.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportSummary {
    /// The directory written.
    pub out: PathBuf,
    /// Tensors in `model.safetensors`.
    pub tensors: usize,
    /// (robot state, environment state) widths.
    pub split: (usize, usize),
}

/// Exports the policy run `run` to `out` (see the module docs); `robot_state_dims` is how many
/// leading observation components are LeRobot's `observation.state` (default: all but the last).
pub fn export_lerobot_policy(run: &Path, out: &Path, robot_state_dims: Option<usize>) -> Result<ExportSummary> {
    let policy = TrainedPolicy::load(run)?;
    let rc = &policy.run;
    let refuse = |why: String| Error::Config(format!("{}: {why}", run.display()));
    if !matches!(rc.conditioning.method, Method::VanillaDp(_)) {
        return Err(refuse(format!("a {} policy has no LeRobot counterpart; only vanilla-dp on state observations exports", rc.conditioning.method.name())));
    }
    if rc.training.image.is_some() || rc.normalizers.image.is_some() {
        return Err(refuse("the policy observes image features, which LeRobot's diffusion policy computes with its own encoder".into()));
    }
    let obs_dim = rc.conditioning.obs_dim;
    let robot = robot_state_dims.unwrap_or(obs_dim.saturating_sub(1));
    if robot == 0 || robot >= obs_dim {
        return Err(refuse(format!(
            "--robot-state-dims {robot}: LeRobot needs a robot state and an environment state, so 1 to {} of the {obs_dim} observation components",
            obs_dim.saturating_sub(1)
        )));
    }
    let config = &rc.training.policy;
    let scheduler = match config.sampler {
        Sampler::Ddim => "DDIM",
        Sampler::Ddpm => "DDPM",
    };
    let action_dim = config.unet.action_dim;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;

    let feature = |kind: &str, n: usize| json!({ "type": kind, "shape": [n] });
    let inputs = json!({ "observation.state": feature("STATE", robot), "observation.environment_state": feature("ENV", obs_dim - robot) });
    let outputs = json!({ "action": feature("ACTION", action_dim) });
    let norm_map = json!({ "VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ENV": "MIN_MAX", "ACTION": "MIN_MAX" });
    let lerobot_config = json!({
        "type": "diffusion",
        "n_obs_steps": config.obs_horizon,
        "input_features": inputs,
        "output_features": outputs,
        "device": "cpu",
        "horizon": config.pred_horizon,
        "n_action_steps": config.action_horizon,
        "normalization_mapping": norm_map,
        "drop_n_last_frames": config.pred_horizon - config.action_horizon - config.obs_horizon + 1,
        "down_dims": config.unet.down_dims,
        "kernel_size": config.unet.kernel_size,
        "n_groups": config.unet.n_groups,
        "diffusion_step_embed_dim": config.unet.step_embed_dim,
        "use_film_scale_modulation": config.unet.film_scale,
        "noise_scheduler_type": scheduler,
        "num_train_timesteps": config.scheduler.num_train_timesteps,
        "beta_schedule": "squaredcos_cap_v2",
        "beta_start": 0.0001,
        "beta_end": 0.02,
        "prediction_type": "epsilon",
        "clip_sample": config.scheduler.clip_sample,
        "clip_sample_range": config.scheduler.clip_sample_range,
        "num_inference_steps": config.inference_steps,
    });
    write_json(&out.join("config.json"), &lerobot_config)?;

    // The weights under LeRobot's names.
    let tensor_err = |e: candle_core::Error| Error::Internal(format!("export: {e}"));
    let weights: HashMap<String, Tensor> = {
        let data = policy.vars.data().lock().map_err(|_| Error::Internal("policy weights poisoned".into()))?;
        data.iter().map(|(name, var)| (format!("diffusion.unet.{name}"), var.as_tensor().clone())).collect()
    };
    save_safetensors(&out.join("model.safetensors"), &weights)?;

    // The normalizers, split as the inputs are.
    let (obs, action) = (&rc.normalizers.obs, &rc.normalizers.action);
    let mut stats = HashMap::new();
    let observations = [("observation.state", part(obs, 0..robot)), ("observation.environment_state", part(obs, robot..obs_dim))];
    for (key, norm) in observations.into_iter().chain([("action", action.clone())]) {
        // See the module docs; actions keep their range, whose unnormalization is then
        // constant, as wksp's.
        let widen = key != "action";
        let (min, max): (Vec<f32>, Vec<f32>) =
            norm.min.iter().zip(&norm.max).map(|(&lo, &hi)| if widen && (hi - lo).abs() < 1e-8 { (lo - 1.0, lo + 1.0) } else { (lo, hi) }).unzip();
        stats.insert(format!("{key}.min"), Tensor::new(min.as_slice(), &Device::Cpu).map_err(tensor_err)?);
        stats.insert(format!("{key}.max"), Tensor::new(max.as_slice(), &Device::Cpu).map_err(tensor_err)?);
    }
    let normalizer = |features: serde_json::Value| json!({ "eps": 1e-8, "features": features, "norm_map": norm_map });
    let mut all = inputs.as_object().cloned().unwrap_or_default();
    all.extend(outputs.as_object().cloned().unwrap_or_default());
    let pre_state = "policy_preprocessor_step_3_normalizer_processor.safetensors";
    let post_state = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
    let device = json!({ "registry_name": "device_processor", "config": { "device": "cpu", "float_dtype": null } });
    write_json(
        &out.join("policy_preprocessor.json"),
        &json!({ "name": "policy_preprocessor", "steps": [
            { "registry_name": "rename_observations_processor", "config": { "rename_map": {} } },
            { "registry_name": "to_batch_processor", "config": {} },
            device,
            { "registry_name": "normalizer_processor", "config": normalizer(serde_json::Value::Object(all)), "state_file": pre_state },
        ]}),
    )?;
    write_json(
        &out.join("policy_postprocessor.json"),
        &json!({ "name": "policy_postprocessor", "steps": [
            { "registry_name": "unnormalizer_processor", "config": normalizer(outputs.clone()), "state_file": post_state },
            device,
        ]}),
    )?;
    save_safetensors(&out.join(pre_state), &stats)?;
    save_safetensors(&out.join(post_state), &stats)?;

    // A reference sample: seeded conditions in the normalized range and seeded noise.
    if config.sampler == Sampler::Ddim {
        let (rows, g, t) = (2, rc.conditioning.cond_dim(), config.pred_horizon);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let unit = Uniform::new_inclusive(-1.0f32, 1.0).map_err(|e| Error::Internal(e.to_string()))?;
        let cond: Vec<f32> = (0..rows * g).map(|_| unit.sample(&mut rng)).collect();
        let noise = wksp_operators::models::seeded_init::normals(&mut rng, rows * t * action_dim);
        let cond = Tensor::from_vec(cond, (rows, g), &Device::Cpu).map_err(tensor_err)?;
        let sample = policy.policy.sample_from_noise(&cond, noise.clone()).map_err(tensor_err)?;
        let noise = Tensor::from_vec(noise, (rows, t, action_dim), &Device::Cpu).map_err(tensor_err)?;
        // A raw observation (the training range and a little beyond) with wksp's normalization
        // of it, and the first sampled action with wksp's denormalization: LeRobot's
        // processors must agree.
        let raw: Vec<f32> = obs.min.iter().zip(&obs.max).map(|(&lo, &hi)| lo + (hi - lo) * (1.2 * unit.sample(&mut rng) + 1.0) / 2.0).collect();
        let normalized = obs.normalize(&raw);
        let first: Vec<f32> = sample.get(0).and_then(|s| s.get(0)).and_then(|a| a.to_vec1::<f32>()).map_err(tensor_err)?;
        let denormalized = action.denormalize(&first);
        let vector = |v: Vec<f32>| Tensor::new(v.as_slice(), &Device::Cpu).map_err(tensor_err);
        let reference = HashMap::from([
            ("global_cond".to_string(), cond),
            ("noise".to_string(), noise),
            ("sample".to_string(), sample),
            ("raw_observation".to_string(), vector(raw)?),
            ("normalized_observation".to_string(), vector(normalized)?),
            ("denormalized_action".to_string(), vector(denormalized)?),
        ]);
        save_safetensors(&out.join("wksp_reference.safetensors"), &reference)?;
    }
    Ok(ExportSummary { out: out.to_path_buf(), tensors: weights.len(), split: (robot, obs_dim - robot) })
}

/// Components `range` of a normalizer.
fn part(norm: &MinMax, range: std::ops::Range<usize>) -> MinMax {
    MinMax::new(norm.min[range.clone()].to_vec(), norm.max[range].to_vec())
}

/// Writes `tensors` as a safetensors file, atomically (a synced temporary file, renamed).
fn save_safetensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let tmp = path.with_extension("safetensors.tmp");
    candle_core::safetensors::save(tensors, &tmp).map_err(|e| Error::model(&tmp, e))?;
    std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}
