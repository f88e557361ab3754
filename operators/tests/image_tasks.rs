//! Learning on an image task (CubeDrop frames, built-in backbone tokens). The workspace encoder:
//! the decoder's targets are the source frames' patch tokens as the backbone makes them (or the
//! labeled points, or the mean token, for the supervision ablation); episodes of different
//! lengths train together; training lowers the validation loss; the encode stage writes the
//! same w_t as the model; a rollout sees the frames the demonstrations recorded. The
//! baselines: each observation carries its frame's normalized mean patch token.

use std::sync::Arc;

use arrow::array::{AsArray, RecordBatch};
use wksp_operators::core::batch;
use wksp_operators::core::op::{StageRef, run_episodes};
use wksp_operators::learn::encoder::spill::SpillFile;
use wksp_operators::learn::encoder::{EncoderEpisode, EncoderInput, EncoderTrainingConfig, WorkspaceModel, episode_from_batch, train_encoder};
use wksp_operators::learn::policy::methods::VanillaDp;
use wksp_operators::learn::policy::train::{ImageFeatures, episode_from_batch as policy_episode};
use wksp_operators::learn::policy::{Method, Normalizers};
use wksp_operators::models::diffusion_policy::MinMax;
use wksp_operators::models::workspace::ObservationInput;
use wksp_operators::stages::encode::{EncodeConfig, WORKSPACE_TOKEN};
use wksp_operators::stages::events::WkspEventsConfig;
use wksp_operators::stages::label::{OracleLabelerConfig, OraclePointerConfig, PointConfig, PointerConfig};
use wksp_operators::stages::salient::{SALIENT_PATCH, SALIENT_POINT, SALIENT_STEP, SalientSetsConfig};
use wksp_operators::stages::tokenize::TokenizeConfig;
use wksp_operators::tasks::cube_drop::{CubeDrop, CubeDropConfig};
use wksp_operators::tasks::manipulation::StationConfig;
use wksp_operators::tasks::{Task, episode_seed};
use wksp_operators::vision::patch::SupervisionTarget;
use wksp_operators::vision::{BackboneConfig, RgbImage};

const SEED: u64 = 7;

fn task() -> CubeDrop {
    CubeDrop::new(CubeDropConfig { target: 1, max_steps: 400, station: StationConfig { image_size: 32, ..Default::default() } }).unwrap()
}

/// `episodes` CubeDrop demonstrations through tokenize, oracle events, oracle points and
/// image salient sets.
fn salient_demos(episodes: i64) -> Vec<RecordBatch> {
    let task = task();
    let stages: Vec<StageRef> = vec![
        Arc::new(TokenizeConfig::default()),
        Arc::new(OracleLabelerConfig::default()),
        Arc::new(WkspEventsConfig::paper(20, 5)),
        Arc::new(PointConfig { pointer: PointerConfig::Oracle(OraclePointerConfig::default()), tracking_interval: 2, ..Default::default() }),
        Arc::new(SalientSetsConfig { max_size: 4, ..Default::default() }),
    ];
    run_episodes(&stages, &task.schema(), (0..episodes).map(|e| Ok(task.demonstrate(SEED, e).unwrap().frames))).unwrap()
}

fn image_input(target: SupervisionTarget) -> EncoderInput {
    EncoderInput { tokens: Some("tokens.global".into()), supervision: target, tokenizer: None }
}

fn frame(frames: &RecordBatch, t: usize) -> RgbImage {
    let pngs = frames.column_by_name("observation.images.global").unwrap().as_struct().column_by_name("bytes").unwrap().as_binary::<i32>().clone();
    RgbImage::from_png(pngs.value(t), "frame").unwrap()
}

#[test]
fn targets_are_the_source_frames_patch_tokens_points_or_mean_tokens() {
    let frames = &salient_demos(1)[0];
    let backbone = BackboneConfig::default().build().unwrap();
    let [patch, point, image] =
        [SupervisionTarget::Patch, SupervisionTarget::Point, SupervisionTarget::Image].map(|t| episode_from_batch(frames, &image_input(t)).unwrap());
    assert_eq!(patch.observation, ObservationInput::Patches { patches: 16, dim: 64 });
    let steps = frames.column_by_name(SALIENT_STEP).unwrap().as_list::<i32>().clone();
    let patches = frames.column_by_name(SALIENT_PATCH).unwrap().as_list::<i32>().clone();
    let points = batch::points_rows(frames, SALIENT_POINT).unwrap();
    let mut members = 0;
    #[allow(clippy::needless_range_loop)] // t indexes five parallel per-frame sequences
    for t in 0..frames.num_rows() {
        let steps = steps.value(t);
        let patches = patches.value(t);
        let (steps, patches) = (steps.as_primitive::<arrow::datatypes::Int64Type>().values(), patches.as_primitive::<arrow::datatypes::Int32Type>().values());
        assert_eq!(patch.targets[t].len(), steps.len(), "frame {t}");
        for (k, (&s, &p)) in steps.iter().zip(patches).enumerate() {
            // The backbone, run on the decoded frame of the member's source step.
            let tokens: Vec<Vec<f32>> = backbone.tokens(&[frame(frames, s as usize)]).unwrap().squeeze(0).unwrap().to_vec2().unwrap();
            let mean: Vec<f32> = (0..64).map(|c| tokens.iter().map(|row| row[c]).sum::<f32>() / 16.0).collect();
            assert_eq!(patch.targets[t][k], tokens[p as usize], "frame {t} member {k}");
            assert_eq!(point.targets[t][k], points[t].as_ref().unwrap()[k].to_vec());
            assert!(image.targets[t][k].iter().zip(&mean).all(|(a, b)| (a - b).abs() < 1e-5));
            members += 1;
        }
    }
    assert!(members > frames.num_rows() / 2, "{members} members");
    // State salient sets (no points) cannot supervise an image encoder.
    let task = task();
    let state_sets: Vec<StageRef> = vec![
        Arc::new(TokenizeConfig::default()),
        Arc::new(OracleLabelerConfig::default()),
        Arc::new(WkspEventsConfig::default()),
        Arc::new(SalientSetsConfig::default()),
    ];
    let out = run_episodes(&state_sets, &task.schema(), [Ok(task.demonstrate(SEED, 0).unwrap().frames)]).unwrap();
    let err = episode_from_batch(&out[0], &image_input(SupervisionTarget::Patch)).unwrap_err().to_string();
    assert!(err.contains("salient.patch") && err.contains("wksp point") && err.contains("episode 0"), "{err}");
}

#[test]
fn an_image_encoder_trains_embeds_and_sees_the_recorded_frames() {
    let demos = salient_demos(10);
    let lengths: Vec<usize> = demos.iter().map(RecordBatch::num_rows).collect();
    assert!(lengths.iter().any(|&n| n != lengths[0]), "episodes of different lengths: {lengths:?}");
    let input = image_input(SupervisionTarget::Patch);
    let episodes: Vec<_> = demos.iter().map(|b| episode_from_batch(b, &input).unwrap()).collect();
    let mut config = EncoderTrainingConfig::preset("test").unwrap();
    config.input = input.clone();
    config.model.slots = 4;
    config.max_steps = 60;
    config.eval_every = 20;
    config.batch_size = 4;
    config.proprio_dims = 10;
    let dir = tempfile::tempdir().unwrap();
    let state = train_encoder(&episodes, &config, dir.path(), |_, _, _| true).unwrap();
    let vals: Vec<f64> = state.metrics.iter().filter(|m| m.split == "val").map(|m| m.loss).collect();
    assert!(vals.iter().all(|v| v.is_finite()) && state.best_val.unwrap().0 < vals[0], "validation loss fell: {vals:?}");

    // The encode stage writes w_t of the causal pass over each episode.
    let model = WorkspaceModel::load(dir.path()).unwrap();
    let stage: StageRef = Arc::new(EncodeConfig { run: dir.path().to_path_buf(), seed: 5 });
    let encoded = run_episodes(&[stage], &demos[0].schema(), demos[..2].iter().cloned().map(Ok)).unwrap();
    for (b, e) in encoded.iter().zip(&episodes) {
        let (written, dim) = batch::f32_vector_rows(b, WORKSPACE_TOKEN).unwrap();
        let direct = model.workspace_tokens(e, 10, 5).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!((dim, written), (config.model.hidden, direct));
    }

    // Spilled to a file, as `load_episodes` does with image episodes, the same episodes train
    // to the same metrics and weights.
    let mut spill = SpillFile::new().unwrap();
    let mut spilled: Vec<EncoderEpisode> = episodes.clone();
    spilled.iter_mut().for_each(|e| spill.take_observations(e).unwrap());
    assert!(spilled.iter().all(|e| !e.obs.in_memory()) && episodes.iter().all(|e| e.obs.in_memory()));
    let short = EncoderTrainingConfig { max_steps: 4, eval_every: 2, ..config.clone() };
    let (held, read_back) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let in_memory = train_encoder(&episodes, &short, held.path(), |_, _, _| true).unwrap();
    assert_eq!(in_memory.metrics, train_encoder(&spilled, &short, read_back.path(), |_, _, _| true).unwrap().metrics);
    let weights = |dir: &tempfile::TempDir| std::fs::read(dir.path().join("model.safetensors")).unwrap();
    assert_eq!(weights(&held), weights(&read_back));

    // At deployment the environment renders what the demonstration recorded.
    let env = task().env(episode_seed(SEED, 3));
    let recorded = frame(&demos[3], 0);
    assert_eq!(env.frame("observation.images.global").map(|f| f.pixels), Some(recorded.pixels));
    assert!(env.frame("observation.images.side").is_none());
}

#[test]
fn baseline_observations_carry_their_frames_mean_patch_token_or_all_its_patches() {
    let demos = salient_demos(2);
    let backbone = BackboneConfig::default().build().unwrap();
    // Brute force: the mean token of every decoded frame, and min-max over both episodes.
    let means: Vec<Vec<Vec<f32>>> = demos
        .iter()
        .map(|b| {
            (0..b.num_rows())
                .map(|t| {
                    let tokens: Vec<Vec<f32>> = backbone.tokens(&[frame(b, t)]).unwrap().squeeze(0).unwrap().to_vec2().unwrap();
                    (0..64).map(|c| tokens.iter().map(|row| row[c]).sum::<f32>() / tokens.len() as f32).collect()
                })
                .collect()
        })
        .collect();
    let all = means.iter().flatten();
    let (lo, hi): (Vec<f32>, Vec<f32>) =
        (0..64).map(|c| (all.clone().map(|m| m[c]).fold(f32::MAX, f32::min), all.clone().map(|m| m[c]).fold(f32::MIN, f32::max))).unzip();
    let image = MinMax::new(lo, hi);
    let identity = MinMax::new(vec![-1.0; 10], vec![1.0; 10]);
    let norm = Normalizers { obs: identity.clone(), action: identity, token: None, image: Some(image.clone()) };
    for (b, means) in demos.iter().zip(&means) {
        let episode = policy_episode(b, &Method::VanillaDp(VanillaDp), &norm, Some(&ImageFeatures::mean("tokens.global"))).unwrap();
        let (state, _) = batch::f32_vector_rows(b, "observation.state").unwrap();
        for (t, row) in episode.history.obs.iter().enumerate() {
            assert_eq!(row.len(), 74);
            assert!(row[..10].iter().zip(&state[t * 10..]).all(|(a, b)| (a - b).abs() < 1e-6), "frame {t}: the state first");
            let want = image.normalize(&means[t]);
            assert!(row[10..].iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-4), "frame {t}: then the mean token");
            assert!(row[10..].iter().all(|v| (-1.0001..=1.0001).contains(v)));
        }
    }
    // With a pooler the observation is the state alone, and every patch token is kept.
    let pooled = ImageFeatures { pooler: Some(Default::default()), ..ImageFeatures::mean("tokens.global") };
    let episode = policy_episode(&demos[1], &Method::VanillaDp(VanillaDp), &norm, Some(&pooled)).unwrap();
    assert!(episode.history.obs.iter().all(|row| row.len() == 10));
    assert_eq!(episode.history.patches.len(), demos[1].num_rows());
    for (t, patches) in episode.history.patches.iter().enumerate() {
        let tokens: Vec<f32> = backbone.tokens(&[frame(&demos[1], t)]).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(patches.len(), tokens.len());
        assert!(patches.iter().zip(image.normalize(&tokens)).all(|(a, b)| (a - b).abs() < 1e-4), "frame {t}: each patch normalized per channel");
    }
    let err = policy_episode(&demos[0], &Method::VanillaDp(VanillaDp), &norm, Some(&ImageFeatures::mean("tokens.wrist"))).unwrap_err().to_string();
    assert!(err.contains("tokens.wrist") && err.contains("image features"), "{err}");
}
