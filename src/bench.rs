//! `wksp bench`: milliseconds per encoder training step, policy training step and policy
//! replan (DDIM), in candle and in PyTorch CPU on the same machine, at the PointGoal
//! experiment's sizes (`quick`) and the paper's (`paper`: table B.2's CubeDrop encoder on 49
//! DINOv3 patches of 768, table B.1's U-Net with a 10-D end-effector action). The cases are
//! defined once, here; `bench/pytorch_step_times.py` reads them from a JSON file.
//!
//! `--vision`, `--sim`, `--online` and `--scaling` time the other paths instead (the functions
//! of those names).
//!
//! The paper-size encoder runs on 16-step windows (the paper trains on whole episodes on a GPU;
//! a CPU step over hundreds of steps of 49 patches would take minutes).

use std::collections::HashMap;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use wksp::operators::learn::encoder::WorkspaceModel;
use wksp::operators::models::diffusion_policy::{DiffusionPolicy, DiffusionPolicyConfig};
use wksp::operators::models::noise_scheduler::{NoiseScheduler, NoiseSchedulerConfig, Sampler};
use wksp::operators::models::optim::{AdamW, AdamWConfig, clip_grad_norm};
use wksp::operators::models::seeded_init::{SeededVarMap, normals};
use wksp::operators::models::unet::{ConditionalUnet1d, UnetConfig};
use wksp::operators::models::workspace::{ObservationInput, SetLossConfig, SlotInput, WorkspaceModelConfig, set_loss};

/// All cases, as the JSON both sides read.
pub fn cases(presets: &[String], repeats: usize) -> Vec<Value> {
    let mut out = Vec::new();
    for preset in presets {
        let (paper, image) = (preset == "paper", preset == "image");
        let (warmup, reps) = if paper || image { (1, repeats.clamp(1, 3)) } else { (3, repeats) };
        let encoder = if paper {
            json!({"patches": 49, "obs_dim": 768, "proprio_dim": 10, "hidden": 768, "layers": 2, "heads": 4, "pooler_heads": 4, "mlp_ratio": 2.0, "slots": 8, "decoder_layers": 2, "decoder_heads": 4, "trunk_hidden": 768, "trunk_layers": 2, "feature_dim": 768, "batch": 32, "steps_per_episode": 16, "set_size": 4})
        } else if image {
            // `train-encoder --preset quick --tokens tokens.global` on CubeDrop (one cube): 117-step episodes of 8x8 patches.
            json!({"patches": 64, "obs_dim": 64, "proprio_dim": 10, "hidden": 64, "layers": 2, "heads": 4, "pooler_heads": 4, "mlp_ratio": 2.0, "slots": 4, "decoder_layers": 2, "decoder_heads": 4, "trunk_hidden": 64, "trunk_layers": 2, "feature_dim": 64, "batch": 32, "steps_per_episode": 117, "set_size": 2})
        } else {
            json!({"obs_dim": 3, "proprio_dim": 2, "hidden": 32, "layers": 2, "heads": 4, "pooler_heads": 4, "mlp_ratio": 2.0, "slots": 2, "decoder_layers": 2, "decoder_heads": 4, "trunk_hidden": 32, "trunk_layers": 2, "feature_dim": 3, "batch": 16, "steps_per_episode": 32, "set_size": 2})
        };
        let unet = if paper {
            json!({"down_dims": [64, 128, 256], "step_embed_dim": 64, "kernel_size": 5, "n_groups": 8, "action_dim": 10, "horizon": 16, "cond_dim": 2 * (768 + 10)})
        } else if image {
            json!({"down_dims": [16, 32, 64], "step_embed_dim": 16, "kernel_size": 3, "n_groups": 8, "action_dim": 10, "horizon": 8, "cond_dim": 2 * (64 + 10)})
        } else {
            json!({"down_dims": [16, 32, 64], "step_embed_dim": 16, "kernel_size": 3, "n_groups": 8, "action_dim": 1, "horizon": 8, "cond_dim": 2 * (32 + 2)})
        };
        let with = |base: &Value, extra: Value| {
            let mut v = base.clone();
            for (k, x) in extra.as_object().into_iter().flatten() {
                v[k] = x.clone();
            }
            v
        };
        out.push(with(&encoder, json!({"kind": "encoder", "name": format!("encoder train step ({preset})"), "warmup": warmup, "repeats": reps})));
        out.push(with(&unet, json!({"kind": "policy-train", "name": format!("policy train step ({preset})"), "batch": if paper { 128 } else { 64 }, "warmup": warmup, "repeats": reps})));
        out.push(with(&unet, json!({"kind": "replan", "name": format!("policy replan, DDIM 10 ({preset})"), "batch": 1, "inference_steps": 10, "warmup": warmup, "repeats": reps})));
    }
    out
}

fn median_ms(mut step: impl FnMut() -> candle_core::Result<()>, warmup: usize, repeats: usize) -> candle_core::Result<f64> {
    for _ in 0..warmup {
        step()?;
    }
    let mut times = Vec::new();
    for _ in 0..repeats.max(1) {
        let t0 = Instant::now();
        step()?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok(Spread::of(&times).median)
}

fn u(c: &Value, k: &str) -> usize {
    c[k].as_u64().unwrap_or(0) as usize
}

fn unet_config(c: &Value) -> UnetConfig {
    UnetConfig {
        action_dim: u(c, "action_dim"),
        global_cond_dim: u(c, "cond_dim"),
        step_embed_dim: u(c, "step_embed_dim"),
        down_dims: c["down_dims"].as_array().into_iter().flatten().filter_map(Value::as_u64).map(|d| d as usize).collect(),
        kernel_size: u(c, "kernel_size"),
        n_groups: u(c, "n_groups"),
        film_scale: true,
    }
}

fn policy(c: &Value) -> candle_core::Result<(DiffusionPolicy, VarMap)> {
    let config = DiffusionPolicyConfig {
        unet: unet_config(c),
        scheduler: NoiseSchedulerConfig::default(),
        obs_horizon: 2,
        action_horizon: 8.min(u(c, "horizon") - 1),
        pred_horizon: u(c, "horizon"),
        sampler: Sampler::Ddim,
        inference_steps: u(c, "inference_steps").max(1),
    };
    let map = VarMap::new();
    let unet = ConditionalUnet1d::new(&config.unet, SeededVarMap::builder(&map, 0, &Device::Cpu))?;
    let scheduler = NoiseScheduler::new(config.scheduler.clone()).map_err(candle_core::Error::wrap)?;
    Ok((DiffusionPolicy { unet, scheduler, config }, map))
}

/// Runs one case in candle; milliseconds per step.
pub fn run_case(c: &Value) -> candle_core::Result<f64> {
    let (warmup, repeats) = (u(c, "warmup"), u(c, "repeats"));
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let dev = Device::Cpu;
    match c["kind"].as_str().unwrap_or("") {
        "encoder" => {
            let (b, t, f) = (u(c, "batch"), u(c, "steps_per_episode"), u(c, "obs_dim"));
            let patches = u(c, "patches");
            let observation = if patches > 0 { ObservationInput::Patches { patches, dim: f } } else { ObservationInput::State { dim: f } };
            let config = WorkspaceModelConfig {
                observation,
                proprio_dim: u(c, "proprio_dim"),
                hidden: u(c, "hidden"),
                layers: u(c, "layers"),
                heads: u(c, "heads"),
                pooler_heads: u(c, "pooler_heads"),
                mlp_ratio: c["mlp_ratio"].as_f64().unwrap_or(2.0),
                dropout: 0.0,
                slots: u(c, "slots"),
                decoder_layers: u(c, "decoder_layers"),
                decoder_heads: u(c, "decoder_heads"),
                trunk_hidden: u(c, "trunk_hidden"),
                trunk_layers: u(c, "trunk_layers"),
                feature_dim: u(c, "feature_dim"),
                slot: SlotInput::Learned,
            };
            let model = WorkspaceModel::new(&config, 0).map_err(candle_core::Error::wrap)?;
            let named: HashMap<String, Var> = model.vars.data().lock().map_err(|_| candle_core::Error::Msg("lock".into()))?.clone();
            let vars: Vec<Var> = named.values().cloned().collect();
            let mut opt = AdamW::new(named, AdamWConfig::default())?;
            let obs_shape: Vec<usize> = if patches > 0 { vec![b, t, patches, f] } else { vec![b, t, f] };
            let obs = Tensor::from_vec(normals(&mut rng, obs_shape.iter().product()), obs_shape, &dev)?;
            let proprio = Tensor::from_vec(normals(&mut rng, b * t * config.proprio_dim), (b, t, config.proprio_dim), &dev)?;
            let z = model.encoder.slot_inputs(b, t, |n| normals(&mut rng, n))?;
            let k = u(c, "set_size");
            let targets: Vec<Vec<Vec<f32>>> = (0..b * t).map(|_| (0..k).map(|_| normals(&mut rng, config.feature_dim)).collect()).collect();
            median_ms(
                || {
                    let w = model.encoder.forward(&obs, &proprio, &z, true)?;
                    let (features, logits) = model.decoder.forward(&w.reshape((b * t, config.hidden))?, true)?;
                    let loss = set_loss(&features, &logits, &targets, &SetLossConfig::default())?;
                    let mut grads = loss.total.backward()?;
                    clip_grad_norm(&mut grads, &vars, 1.0)?;
                    opt.step(&grads, 1e-4)
                },
                warmup,
                repeats,
            )
        }
        "policy-train" => {
            let (p, map) = policy(c)?;
            let named: HashMap<String, Var> = map.data().lock().map_err(|_| candle_core::Error::Msg("lock".into()))?.clone();
            let vars: Vec<Var> = named.values().cloned().collect();
            let mut opt = AdamW::new(named, AdamWConfig::default())?;
            let (b, h, a, g) = (u(c, "batch"), u(c, "horizon"), u(c, "action_dim"), u(c, "cond_dim"));
            let actions = Tensor::from_vec(normals(&mut rng, b * h * a), (b, h, a), &dev)?;
            let cond = Tensor::from_vec(normals(&mut rng, b * g), (b, g), &dev)?;
            let mut seed = 0;
            median_ms(
                || {
                    seed += 1;
                    let mut grads = p.loss(&actions, &cond, seed)?.backward()?;
                    clip_grad_norm(&mut grads, &vars, 1.0)?;
                    opt.step(&grads, 1e-4)
                },
                warmup,
                repeats,
            )
        }
        "replan" => {
            let (p, _map) = policy(c)?;
            let (b, g) = (u(c, "batch"), u(c, "cond_dim"));
            let cond = Tensor::from_vec(normals(&mut rng, b * g), (b, g), &dev)?;
            let mut seed = 0;
            median_ms(
                || {
                    seed += 1;
                    p.sample(&cond, seed).map(|_| ())
                },
                warmup,
                repeats,
            )
        }
        other => candle_core::bail!("unknown bench case kind '{other}'"),
    }
}

/// Runs every case in candle, then (unless `rust_only`) in PyTorch, and prints one table.
pub fn bench(presets: &[String], repeats: usize, threads: usize, python: &str, rust_only: bool) -> Result<()> {
    let cases = cases(presets, repeats);
    let mut rust = Vec::new();
    for c in &cases {
        let ms = run_case(c).with_context(|| format!("bench case {}", c["name"]))?;
        eprintln!("candle  {:<40} {ms:>10.2} ms", c["name"].as_str().unwrap_or(""));
        rust.push(ms);
    }
    let torch: Option<Value> = if rust_only {
        None
    } else {
        let spec = tempfile::NamedTempFile::new()?;
        std::fs::write(spec.path(), serde_json::to_vec(&json!({"threads": threads, "cases": cases}))?)?;
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/bench/pytorch_step_times.py");
        let out = std::process::Command::new(python).arg(script).arg(spec.path()).output().with_context(|| format!("running {python} {script}"))?;
        if !out.status.success() {
            anyhow::bail!("{script} failed (pip install torch lerobot diffusers scipy; or pass --rust-only):\n{}", String::from_utf8_lossy(&out.stderr));
        }
        Some(serde_json::from_slice(&out.stdout).context("parsing the PyTorch timings")?)
    };
    println!("| case | candle ms | PyTorch ms | candle / PyTorch |\n|---|---|---|---|");
    for (c, ms) in cases.iter().zip(&rust) {
        let name = c["name"].as_str().unwrap_or("");
        match torch.as_ref().and_then(|t| t["ms"][name].as_f64()) {
            Some(pt) => println!("| {name} | {ms:.2} | {pt:.2} | {:.2}x |", ms / pt),
            None => println!("| {name} | {ms:.2} | - | - |"),
        }
    }
    if let Some(t) = &torch {
        println!(
            "\nPyTorch {} on {} threads; candle on {threads} (RAYON_NUM_THREADS); medians of {repeats} steps (paper: up to 3).",
            t["torch"].as_str().unwrap_or("?"),
            t["threads"]
        );
    }
    Ok(())
}

/// `wksp bench --sim`: each Franka task's scripted expert on this thread (physics at 500 Hz,
/// operational-space control, the task's cameras rendered and PNG-encoded at every recorded
/// frame; no dataset writing), as simulated seconds per wall second over `episodes` episodes of
/// seed 1. The camera's share is measured apart: the global camera rendered and encoded 20
/// times at the start of an episode, times the frames recorded, over the wall time (an
/// estimate, since scenes differ along an episode; wrist cameras are not in it).
pub fn sim(episodes: usize) -> Result<()> {
    use wksp::operators::core::schema::IMAGE_GLOBAL;
    use wksp::operators::sim::camera::encode_png;
    use wksp::pipelines::config::TaskConfig;

    let episodes = episodes.max(1) as i64;
    println!(
        "| task | episodes | frames | simulated s | wall s | speed | render ms / frame | PNG ms / frame | camera share |\n|---|---|---|---|---|---|---|---|---|"
    );
    for name in wksp::pipelines::experiments::manipulation::TASKS {
        let config: TaskConfig = toml::from_str(&format!("task = \"{name}\""))?;
        let task = config.build()?;
        let (mut frames, start) = (0usize, Instant::now());
        for e in 0..episodes {
            frames += task.demonstrate(1, e)?.frames.num_rows();
        }
        let wall = start.elapsed().as_secs_f64();
        let simulated = frames as f64 / f64::from(task.fps());
        let env = task.env(wksp::operators::tasks::episode_seed(1, 0));
        let (mut render, mut png) = (0.0, 0.0);
        let repeats = 20;
        for _ in 0..repeats {
            let start = Instant::now();
            let image = env.frame(IMAGE_GLOBAL).with_context(|| format!("{name} has no {IMAGE_GLOBAL} camera"))?;
            let rendered = Instant::now();
            std::hint::black_box(encode_png(&image.pixels, image.width, image.height));
            render += (rendered - start).as_secs_f64() * 1e3 / f64::from(repeats);
            png += rendered.elapsed().as_secs_f64() * 1e3 / f64::from(repeats);
        }
        let share = frames as f64 * (render + png) / 1e3 / wall;
        println!(
            "| {name} | {episodes} | {frames} | {simulated:.1} | {wall:.2} | {:.1}x real time | {render:.2} | {png:.3} | {:.0}% |",
            simulated / wall,
            share * 100.0
        );
    }
    Ok(())
}

/// `wksp bench --vision`: tokenization throughput with the built-in backbone on CubeDrop frames
/// at 64x64 (PNG decoding included, as the tokenize stage runs), labeling against a loopback
/// server that answers in 50 ms (one request in flight versus 16), and DINOv2 ViT-S/14 and
/// DINOv3 ConvNeXt-tiny at 224x224 (random weights of the real architectures).
pub fn vision(repeats: usize) -> Result<()> {
    use std::time::Instant;
    use wksp::operators::core::op::{Stage, drive_episodes};
    use wksp::operators::stages::label::openai::mock::{MockVlm, MockVlmConfig};
    use wksp::operators::stages::label::openai::{ClientConfig, OpenAiLabelerConfig, PromptsConfig};
    use wksp::operators::stages::tokenize::TokenizeConfig;
    use wksp::operators::tasks::Task;
    use wksp::operators::tasks::cube_drop::{CubeDrop, CubeDropConfig};

    let task = CubeDrop::new(CubeDropConfig {
        station: wksp::operators::tasks::manipulation::StationConfig { image_size: 64, ..Default::default() },
        ..Default::default()
    })?;
    let frames = task.demonstrate(0, 0)?.frames;
    let n = frames.num_rows();
    let time_stage = |stage: &dyn Stage, frames: &arrow::array::RecordBatch| -> Result<f64> {
        let mut op = stage.build(&frames.schema())?;
        let start = Instant::now();
        drive_episodes(op.as_mut(), [Ok(frames.clone())], |_| Ok(()))?;
        Ok(start.elapsed().as_secs_f64())
    };
    let tokenize = TokenizeConfig::default();
    let seconds: Vec<f64> = (0..repeats.max(1)).map(|_| time_stage(&tokenize, &frames)).collect::<Result<_>>()?;
    let median = Spread::of(&seconds).median;
    println!("| case | figure |\n|---|---|");
    println!(
        "| tokenize, builtin backbone (patch 8, dim 64), 64x64 CubeDrop frames, RAYON_NUM_THREADS={} | {:.0} frames/s (median of {} runs over {n} frames) |",
        std::env::var("RAYON_NUM_THREADS").unwrap_or_default(),
        n as f64 / median,
        seconds.len()
    );

    let server = MockVlm::start(MockVlmConfig { delay_ms: 50, ..Default::default() })?;
    let asked = frames.slice(0, 160.min(n));
    let mut label_seconds = Vec::new();
    for in_flight in [1, 16] {
        let config = OpenAiLabelerConfig {
            client: ClientConfig {
                endpoints: vec![server.url().into()],
                model: "mock".into(),
                max_in_flight: in_flight,
                cache_dir: Default::default(),
                ..Default::default()
            },
            prompts: PromptsConfig { task: "cube-drop".into(), ..Default::default() },
            ..Default::default()
        };
        let s = time_stage(&config, &asked)?;
        println!(
            "| label {} frames, loopback server answering in 50 ms, {in_flight} in flight | {s:.2} s ({:.1} frames/s) |",
            asked.num_rows(),
            asked.num_rows() as f64 / s
        );
        label_seconds.push(s);
    }
    println!("| labeling speedup, 16 in flight vs 1 | {:.1}x |", label_seconds[0] / label_seconds[1]);

    let frames: Vec<wksp::operators::vision::RgbImage> = (0..8)
        .map(|i| wksp::operators::vision::RgbImage { pixels: (0..224 * 224 * 3).map(|j| ((j * 7 + i * 13) % 256) as u8).collect(), width: 224, height: 224 })
        .collect();
    type Case = (&'static str, fn(&std::path::Path) -> Result<()>, fn(std::path::PathBuf) -> wksp::operators::vision::BackboneConfig);
    let cases: [Case; 2] = [
        ("DINOv2 ViT-S/14 (random weights) at 224x224, batches of 8, patch tokens 256 x 384", vit_s14, |path| {
            wksp::operators::vision::BackboneConfig::Dinov2 { path }
        }),
        ("DINOv3 ConvNeXt-tiny (random weights) at 224x224, batches of 8, patch tokens 49 x 768", convnext_tiny, |path| {
            wksp::operators::vision::BackboneConfig::Dinov3 { path }
        }),
    ];
    for (case, write_dir, config) in cases {
        let dir = tempfile::tempdir()?;
        write_dir(dir.path())?;
        let backbone = config(dir.path().to_path_buf()).build()?;
        backbone.tokens(&frames[..1])?;
        let times: Vec<f64> = (0..repeats.max(1))
            .map(|_| {
                let start = Instant::now();
                backbone.tokens(&frames).map(|_| start.elapsed().as_secs_f64())
            })
            .collect::<std::result::Result<_, _>>()?;
        let t = Spread::of(&times).median;
        println!("| {case} | {:.1} frames/s ({:.0} ms per frame; median of {} batches) |", 8.0 / t, 1000.0 * t / 8.0, times.len());
    }
    Ok(())
}

/// `DIR/model.safetensors` holding N(0, 0.02) tensors of the named shapes.
fn random_weights(shapes: &[(String, Vec<usize>)], dir: &std::path::Path) -> Result<()> {
    use candle_core::{Device, Tensor};
    let tensors = shapes
        .iter()
        .map(|(name, shape)| Ok((name.clone(), Tensor::randn(0f32, 0.02, shape.as_slice(), &Device::Cpu)?)))
        .collect::<Result<std::collections::HashMap<_, _>>>()?;
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors"))?;
    Ok(())
}

/// A DINOv3 ConvNeXt-tiny model directory with random weights (the architecture of
/// `facebook/dinov3-convnext-tiny-pretrain-lvd1689m`: stages of width 96, 192, 384, 768 and
/// depth 3, 3, 9, 3) and a processor that takes 224 x 224 frames as they are.
fn convnext_tiny(dir: &std::path::Path) -> Result<()> {
    let (widths, depths) = ([96usize, 192, 384, 768], [3usize, 3, 9, 3]);
    let config =
        json!({"hidden_sizes": widths, "depths": depths, "hidden_act": "gelu", "layer_norm_eps": 1e-6, "num_channels": 3, "model_type": "dinov3_convnext"});
    std::fs::write(dir.join("config.json"), config.to_string())?;
    let processor = json!({"do_resize": true, "size": {"height": 224, "width": 224}, "resample": 2, "do_rescale": true, "rescale_factor": 1.0 / 255.0,
        "do_normalize": true, "image_mean": [0.485, 0.456, 0.406], "image_std": [0.229, 0.224, 0.225]});
    std::fs::write(dir.join("preprocessor_config.json"), processor.to_string())?;
    let mut shapes: Vec<(String, Vec<usize>)> = vec![("layer_norm.weight".into(), vec![768]), ("layer_norm.bias".into(), vec![768])];
    for (s, (&c, &depth)) in widths.iter().zip(&depths).enumerate() {
        let d = format!("stages.{s}.downsample_layers");
        let (input, kernel) = if s == 0 { (3, 4) } else { (widths[s - 1], 2) };
        let (conv, norm, norm_width) = if s == 0 { ("0", "1", c) } else { ("1", "0", input) };
        shapes.extend([
            (format!("{d}.{conv}.weight"), vec![c, input, kernel, kernel]),
            (format!("{d}.{conv}.bias"), vec![c]),
            (format!("{d}.{norm}.weight"), vec![norm_width]),
            (format!("{d}.{norm}.bias"), vec![norm_width]),
        ]);
        for i in 0..depth {
            let l = format!("stages.{s}.layers.{i}");
            for (name, shape) in [
                ("depthwise_conv.weight", vec![c, 1, 7, 7]),
                ("depthwise_conv.bias", vec![c]),
                ("layer_norm.weight", vec![c]),
                ("layer_norm.bias", vec![c]),
                ("pointwise_conv1.weight", vec![4 * c, c]),
                ("pointwise_conv1.bias", vec![4 * c]),
                ("pointwise_conv2.weight", vec![c, 4 * c]),
                ("pointwise_conv2.bias", vec![c]),
                ("gamma", vec![c]),
            ] {
                shapes.push((format!("{l}.{name}"), shape));
            }
        }
    }
    random_weights(&shapes, dir)
}

/// A DINOv2 ViT-S/14 model directory with random weights (the architecture of
/// `facebook/dinov2-small`: 12 layers of width 384, 6 heads, MLP 1536, a 37 x 37 position grid)
/// and a processor that crops 224 x 224 frames without resizing: timing needs no download.
fn vit_s14(dir: &std::path::Path) -> Result<()> {
    let (d, layers, grid) = (384usize, 12usize, 37usize);
    let config = json!({"hidden_size": d, "num_hidden_layers": layers, "num_attention_heads": 6, "mlp_ratio": 4, "patch_size": 14, "image_size": 518,
        "layer_norm_eps": 1e-6, "hidden_act": "gelu", "qkv_bias": true, "use_swiglu_ffn": false, "model_type": "dinov2"});
    std::fs::write(dir.join("config.json"), config.to_string())?;
    let processor = json!({"do_resize": true, "size": {"shortest_edge": 224}, "do_center_crop": true, "crop_size": {"height": 224, "width": 224},
        "do_rescale": true, "rescale_factor": 1.0 / 255.0, "do_normalize": true, "image_mean": [0.485, 0.456, 0.406], "image_std": [0.229, 0.224, 0.225]});
    std::fs::write(dir.join("preprocessor_config.json"), processor.to_string())?;
    let mut shapes: Vec<(String, Vec<usize>)> = vec![
        ("embeddings.cls_token".into(), vec![1, 1, d]),
        ("embeddings.position_embeddings".into(), vec![1, 1 + grid * grid, d]),
        ("embeddings.patch_embeddings.projection.weight".into(), vec![d, 3, 14, 14]),
        ("embeddings.patch_embeddings.projection.bias".into(), vec![d]),
        ("layernorm.weight".into(), vec![d]),
        ("layernorm.bias".into(), vec![d]),
    ];
    for i in 0..layers {
        let l = format!("encoder.layer.{i}");
        for (name, shape) in [
            ("norm1.weight", vec![d]),
            ("norm1.bias", vec![d]),
            ("norm2.weight", vec![d]),
            ("norm2.bias", vec![d]),
            ("attention.attention.query.weight", vec![d, d]),
            ("attention.attention.query.bias", vec![d]),
            ("attention.attention.key.weight", vec![d, d]),
            ("attention.attention.key.bias", vec![d]),
            ("attention.attention.value.weight", vec![d, d]),
            ("attention.attention.value.bias", vec![d]),
            ("attention.output.dense.weight", vec![d, d]),
            ("attention.output.dense.bias", vec![d]),
            ("layer_scale1.lambda1", vec![d]),
            ("layer_scale2.lambda1", vec![d]),
            ("mlp.fc1.weight", vec![4 * d, d]),
            ("mlp.fc1.bias", vec![4 * d]),
            ("mlp.fc2.weight", vec![d, 4 * d]),
            ("mlp.fc2.bias", vec![d]),
        ] {
            shapes.push((format!("{l}.{name}"), shape));
        }
    }
    random_weights(&shapes, dir)
}

/// `wksp bench --online`: the PointGoal pipeline (`data/pipelines/point-goal.toml`: collect,
/// noisy oracle labels, the Wksp rule) run over `episodes` episodes from scratch, then grown by
/// `added` episodes with `append` (collect the new ones, label them, commit the grown output),
/// then one frame of the result relabeled in place; `repeats` times, each in a new temporary
/// directory, with the median and the fastest of each wall time and the append's ratio to the
/// full run (this machine's timings vary by a fifth from run to run).
pub fn online(episodes: usize, added: usize, workers: usize, repeats: usize) -> Result<()> {
    use wksp::operators::dataset::WriterOptions;
    use wksp::pipelines::relabel::{Correction, relabel};
    use wksp::pipelines::{PipelineConfig, SourceConfig, run_pipeline};

    let text = include_str!("../data/pipelines/point-goal.toml");
    let mut config = PipelineConfig::from_toml(text, "data/pipelines/point-goal.toml")?;
    let SourceConfig::Collect(collect) = &mut config.source else { anyhow::bail!("the PointGoal pipeline collects its episodes") };
    collect.episodes = episodes;
    let timely = || if workers > 1 { timely::Config::process(workers) } else { timely::Config::thread() };
    let time = |f: &mut dyn FnMut() -> Result<()>| -> Result<f64> {
        let start = Instant::now();
        f()?;
        Ok(start.elapsed().as_secs_f64())
    };
    let (mut full, mut append, mut relabel_s) = (Vec::new(), Vec::new(), Vec::new());
    let mut relabeled = 0;
    for _ in 0..repeats.max(1) {
        let dir = tempfile::tempdir()?;
        config.output = dir.path().join("point-goal-events");
        full.push(time(&mut || Ok(run_pipeline(&config, timely(), WriterOptions::default(), None).map(|_| ())?))?);
        let mut grown = config.clone();
        grown.append = true;
        if let SourceConfig::Collect(c) = &mut grown.source {
            c.episodes = episodes + added;
        }
        append.push(time(&mut || {
            let summary = run_pipeline(&grown, timely(), WriterOptions::default(), None)?;
            anyhow::ensure!(summary.grown_from == Some(episodes), "the output did not grow from {episodes} episodes");
            Ok(())
        })?);
        let output = grown.output.clone();
        let frames = wksp::operators::dataset::Dataset::open(&output)?.episodes()[0].length;
        let correction = Correction { episode: (episodes / 2) as i64, frame: (frames / 2) as i64, answer: true };
        // Whatever the frame held, one of the two answers changes it.
        relabel_s.push(time(&mut || {
            for answer in [true, false] {
                let summary = relabel(&output, &[Correction { answer, ..correction }], "bench")?;
                if summary.info.is_some() {
                    relabeled = summary.recomputed.len().max(summary.rewritten.len());
                    return Ok(());
                }
            }
            anyhow::bail!("neither answer changed the frame")
        })?);
    }
    let (full, append, relabel_s) = (Spread::of(&full), Spread::of(&append), Spread::of(&relabel_s));
    let result = json!({
        "pipeline": "data/pipelines/point-goal.toml",
        "workers": workers,
        "episodes": episodes,
        "added": added,
        "repeats": repeats.max(1),
        "full_run_s": full.median,
        "append_and_rerun_s": append.median,
        "append_over_full": append.median / full.median,
        "fastest_full_run_s": full.min,
        "fastest_append_and_rerun_s": append.min,
        "fastest_append_over_fastest_full": append.min / full.min,
        "relabel_one_frame_s": relabel_s.median,
        "relabel_recomputed_episodes": relabeled,
    });
    println!("full run of {episodes} episodes: median {:.3} s, fastest {:.3} s", full.median, full.min);
    println!(
        "append {added} and rerun: median {:.3} s ({:.1}% of the full run's), fastest {:.3} s ({:.1}%)",
        append.median,
        100.0 * append.median / full.median,
        append.min,
        100.0 * append.min / full.min
    );
    println!("relabel one frame: median {:.3} s, fastest {:.3} s ({relabeled} episode recomputed)", relabel_s.median, relabel_s.min);
    println!("{result}");
    Ok(())
}

/// The median and the fastest of repeated wall times.
struct Spread {
    median: f64,
    min: f64,
}

impl Spread {
    fn of(seconds: &[f64]) -> Self {
        let mut seconds = seconds.to_vec();
        seconds.sort_by(f64::total_cmp);
        Self { median: seconds[seconds.len() / 2], min: seconds[0] }
    }
}

/// `wksp bench --scaling`: each data stage of the image pipeline (collect, tokenize, label,
/// events, point, salient, encode) run alone over the previous stage's output, on 1 and on 2
/// workers, `repeats` times each (alternating, median); the speed-up is the 1-worker median
/// over the 2-worker median. CubeDrop with the paper's labeling parameters and five cubes,
/// `episodes` demos at 64x64, the built-in backbone, oracle labels and points; the encoder
/// `encode` runs is the test preset trained 2 steps (what a step costs does not depend on the
/// weights). The first stage's source is the expert itself; every other stage reads a dataset.
pub fn scaling(episodes: usize, repeats: usize) -> Result<()> {
    use wksp::operators::dataset::Dataset;
    use wksp::operators::stages::encode::EncodeConfig;
    use wksp::operators::stages::label::{OracleLabelerConfig, OraclePointerConfig, PointConfig, PointerConfig};
    use wksp::operators::stages::salient::SalientSetsConfig;
    use wksp::operators::stages::tokenize::TokenizeConfig;
    use wksp::operators::tasks::cube_drop::{CubeDropConfig, LABELING};
    use wksp::pipelines::experiments::pipeline;
    use wksp::pipelines::{CollectConfig, EventsConfig, LabelConfig, SourceConfig, StageConfig, TaskConfig};

    let dir = tempfile::tempdir()?;
    let collect = SourceConfig::Collect(CollectConfig { task: TaskConfig::CubeDrop(CubeDropConfig::default()), episodes, seed: 1 });
    let label = OracleLabelerConfig { sample_rate: LABELING.sample_rate, seed: 7, ..Default::default() };
    let point = PointConfig {
        pointer: PointerConfig::Oracle(OraclePointerConfig { seed: 7, ..Default::default() }),
        tracking_interval: LABELING.tracking_interval,
        ..Default::default()
    };
    let stages: Vec<(&str, Option<StageConfig>)> = vec![
        ("collect", None),
        ("tokenize", Some(StageConfig::Tokenize(TokenizeConfig::default()))),
        ("label", Some(StageConfig::Label(LabelConfig::Oracle(label)))),
        ("events", Some(StageConfig::Events(EventsConfig::Wksp(LABELING.wksp)))),
        ("point", Some(StageConfig::Point(point))),
        ("salient", Some(StageConfig::Salient(SalientSetsConfig::default()))),
    ];
    let mut rows = Vec::new();
    // Times `stage` over `input` (the expert for collect) and returns its 1-worker output.
    let mut measure = |name: &str, stage: Option<StageConfig>, input: Option<&std::path::Path>| -> Result<std::path::PathBuf> {
        let source = input.map_or_else(|| collect.clone(), |path| SourceConfig::Dataset { path: path.to_path_buf() });
        let (mut seconds, mut output) = ([Vec::new(), Vec::new()], None);
        for k in 0..repeats.max(1) {
            for (w, workers) in [1, 2].into_iter().enumerate() {
                let out = dir.path().join(format!("{name}-{workers}w-{k}"));
                let start = Instant::now();
                pipeline(workers, source.clone(), stage.iter().cloned().collect(), out.clone())?;
                seconds[w].push(start.elapsed().as_secs_f64());
                // The first output feeds the next stage; the others only took time and disk.
                if output.is_none() {
                    output = Some(out);
                } else {
                    std::fs::remove_dir_all(&out).with_context(|| format!("removing {}", out.display()))?;
                }
            }
        }
        let (one, two) = (Spread::of(&seconds[0]).median, Spread::of(&seconds[1]).median);
        println!("{name}: 1 worker {one:.2} s, 2 workers {two:.2} s, {:.2}x", one / two);
        rows.push(json!({ "stage": name, "one_worker_s": one, "two_workers_s": two, "speedup": one / two }));
        output.context("no run")
    };
    let mut input = None;
    for (name, stage) in stages {
        input = Some(measure(name, stage, input.as_deref())?);
    }
    // The encoder that `encode` runs, trained on the salient sets (not timed).
    let salient = input.context("the salient sets")?;
    let dataset = Dataset::open(&salient)?;
    let mut config = wksp::pipelines::train::encoder_preset(&dataset, "test")?;
    config.input.tokens = Some("tokens.global".into());
    config.proprio_dims = 10;
    config.max_steps = 2;
    let run = dir.path().join("encoder");
    wksp::pipelines::train::train_encoder_on(&dataset, config, &run, &mut |_, _, _| true)?;
    measure("encode", Some(StageConfig::Encode(EncodeConfig { run, seed: 0 })), Some(&salient))?;
    println!("\n| stage | 1 worker s | 2 workers s | speed-up |\n|---|---|---|---|");
    for r in &rows {
        let number = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        println!("| {} | {:.2} | {:.2} | {:.2}x |", r["stage"].as_str().unwrap_or(""), number("one_worker_s"), number("two_workers_s"), number("speedup"));
    }
    println!("{}", json!({ "task": "cube-drop", "episodes": episodes, "repeats": repeats.max(1), "stages": rows }));
    Ok(())
}
