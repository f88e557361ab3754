//! Policy training and closed-loop evaluation on PointGoal: a Keyframe policy trained on clean
//! keyframes remembers the goal (it ends on the goal's side) and a VanillaDP policy cannot; a
//! stopped run resumes to the same weights; a missing conditioning column is named with its
//! episode. (Control precision, reaching the goal itself, needs the longer training of the
//! experiment's quick preset; the test preset is for memory.)

use std::sync::Arc;

use arrow::array::RecordBatch;
use wksp_operators::core::dataflow::{self, CollectSink, RunOptions};
use wksp_operators::core::op::{StageRef, run_episodes};
use wksp_operators::core::schema::{ACTION, OBSERVATION_STATE};
use wksp_operators::dataset::Dataset;
use wksp_operators::dataset::FeatureStats;
use wksp_operators::learn::policy::methods::{HistoryDp, Keyframe, VanillaDp, Wksp};
use wksp_operators::learn::policy::recording::{EVAL_OUTCOME, EVAL_REPLAN, write_recording};
use wksp_operators::learn::policy::rollout::{Deployment, EvalConfig, evaluate, evaluate_recorded};
use wksp_operators::learn::policy::rollout_source::RolloutSource;
use wksp_operators::learn::policy::train::{PolicyEpisode, PolicyTrainingConfig, TrainedPolicy, episode_from_batch, train_policy};
use wksp_operators::learn::policy::{Method, Normalizers};
use wksp_operators::models::diffusion_policy::MinMax;
use wksp_operators::stages::events::KeyframeConfig;
use wksp_operators::stages::label::OracleLabelerConfig;
use wksp_operators::tasks::Task;
use wksp_operators::tasks::point_goal::{PointGoal, PointGoalConfig};

const KEYFRAME: KeyframeConfig = KeyframeConfig { ignore_before: 0, sample_rate: 1, cooldown: 1, max_events: 1 };

/// Labeled demos with the Keyframe rule's `event.memory`, and their normalizers.
fn demos(task: &PointGoal, episodes: i64) -> (Vec<RecordBatch>, Normalizers) {
    let stages: Vec<StageRef> = vec![Arc::new(OracleLabelerConfig::default()), Arc::new(KEYFRAME)];
    let out = run_episodes(&stages, &task.schema(), (0..episodes).map(|e| Ok(task.demonstrate(5, e).unwrap().frames))).unwrap();
    let stats = |column: &str| {
        let parts: Vec<FeatureStats> = out.iter().map(|b| FeatureStats::of_column(b.column_by_name(column).unwrap()).unwrap()).collect();
        let s = FeatureStats::merge(&parts.iter().collect::<Vec<_>>()).unwrap();
        MinMax::new(s.min.iter().map(|&v| v as f32).collect(), s.max.iter().map(|&v| v as f32).collect())
    };
    let norm = Normalizers { obs: stats(OBSERVATION_STATE), action: stats(ACTION), token: None, image: None };
    (out, norm)
}

fn episodes(batches: &[RecordBatch], method: &Method, norm: &Normalizers) -> Vec<PolicyEpisode> {
    batches.iter().map(|b| episode_from_batch(b, method, norm, None).unwrap()).collect()
}

#[test]
fn a_keyframe_policy_remembers_the_goal_and_a_vanilla_one_cannot() {
    let task = PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap();
    let (batches, norm) = demos(&task, 64);
    let eval = EvalConfig { episodes: 60, keyframe: KEYFRAME, ..Default::default() };
    let mut rates = Vec::new();
    for method in [Method::Keyframe(Keyframe { keyframes: 1 }), Method::VanillaDp(VanillaDp)] {
        let dir = tempfile::tempdir().unwrap();
        let config = PolicyTrainingConfig::preset("test", method.clone()).unwrap();
        train_policy(&episodes(&batches, &method, &norm), &norm, &config, dir.path(), |_, _, _| true).unwrap();
        assert!(dir.path().join("metrics.parquet").exists());
        let policy = TrainedPolicy::load(dir.path()).unwrap();
        let deployment = Deployment::for_method(&method, None).unwrap();
        let (results, summary) = evaluate(&task, &policy, &deployment, &eval, |_, _| {}).unwrap();
        assert_eq!(results.len(), 60);
        assert!(results.iter().all(|r| r.steps == 8 && r.replans == 2), "8 steps in chunks of 4");
        eprintln!("{}: {:.0}% success, outcomes {:?}", summary.method, 100.0 * summary.success_rate, summary.outcomes);
        // Memory: the rollout ended on the goal's side (success or a control error).
        let right_side = 1.0 - *summary.outcomes.get("memory-error").unwrap_or(&0) as f64 / summary.episodes as f64;
        rates.push(right_side);
    }
    let (keyframe, vanilla) = (rates[0], rates[1]);
    assert!(keyframe >= 0.85, "keyframe ends on the goal's side in {keyframe}");
    assert!(vanilla <= 0.75, "vanilla ends on the goal's side in {vanilla}: it cannot know a goal shown after its first replan");
    assert!(keyframe > vanilla + 0.2, "keyframe {keyframe} vs vanilla {vanilla}");
}

#[test]
fn a_stopped_policy_run_resumes_to_the_same_weights() {
    let task = PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap();
    let (batches, norm) = demos(&task, 8);
    let method = Method::HistoryDp(HistoryDp { frames: 4, stride: 2 });
    let data = episodes(&batches, &method, &norm);
    let config = PolicyTrainingConfig { max_steps: 12, checkpoint_every: 4, batch_size: 8, ..PolicyTrainingConfig::preset("test", method).unwrap() };
    let straight = tempfile::tempdir().unwrap();
    train_policy(&data, &norm, &config, straight.path(), |_, _, _| true).unwrap();
    let resumed = tempfile::tempdir().unwrap();
    assert_eq!(train_policy(&data, &norm, &config, resumed.path(), |step, _, _| step < 6).unwrap().step, 6);
    assert_eq!(train_policy(&data, &norm, &config, resumed.path(), |_, _, _| true).unwrap().step, 12);
    for file in ["model.safetensors", "last/model.safetensors", "last/ema.safetensors", "last/optimizer.safetensors"] {
        let (a, b) = (std::fs::read(straight.path().join(file)).unwrap(), std::fs::read(resumed.path().join(file)).unwrap());
        assert!(a == b, "{file} differs");
    }
}

#[test]
fn snapshots_are_run_directories_of_the_averaged_weights_along_one_run() {
    let task = PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap();
    let (batches, norm) = demos(&task, 8);
    let method = Method::VanillaDp(VanillaDp);
    let data = episodes(&batches, &method, &norm);
    let config =
        PolicyTrainingConfig { max_steps: 12, checkpoint_every: 4, snapshot_every: 4, batch_size: 8, ..PolicyTrainingConfig::preset("test", method).unwrap() };
    let dir = tempfile::tempdir().unwrap();
    train_policy(&data, &norm, &config, dir.path(), |_, _, _| true).unwrap();
    let snapshot = |step: u64| dir.path().join(format!("snapshots/step-{step}"));
    let mut models = Vec::new();
    for step in [4, 8, 12] {
        TrainedPolicy::load(&snapshot(step)).unwrap();
        models.push(std::fs::read(snapshot(step).join("model.safetensors")).unwrap());
    }
    assert!(models[0] != models[1], "the weights move between snapshots");
    assert!(models[2] == std::fs::read(dir.path().join("model.safetensors")).unwrap(), "the last snapshot is the run's model");
    // Snapshots are not the run's identity: without them the finished run is the same run.
    let state = train_policy(&data, &norm, &PolicyTrainingConfig { snapshot_every: 0, ..config.clone() }, dir.path(), |_, _, _| true).unwrap();
    assert_eq!(state.step, 12);
    assert!(models[2] == std::fs::read(dir.path().join("model.safetensors")).unwrap());
    let err = train_policy(&data, &norm, &PolicyTrainingConfig { snapshot_every: 6, ..config }, dir.path(), |_, _, _| true).unwrap_err().to_string();
    assert!(err.contains("snapshot_every (6) must be a multiple of checkpoint_every (4)"), "{err}");
}

#[test]
fn a_missing_conditioning_column_is_named_with_its_episode() {
    let task = PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap();
    let demo = task.demonstrate(5, 3).unwrap().frames;
    let (_, norm) = demos(&task, 2);
    let err = episode_from_batch(&demo, &Method::Keyframe(Keyframe { keyframes: 1 }), &norm, None).unwrap_err().to_string();
    assert!(err.contains("event.memory") && err.contains("episode 3") && err.contains("wksp events"), "{err}");
    let err = episode_from_batch(&demo, &Method::Wksp(Wksp), &Normalizers { token: Some(norm.obs.clone()), ..norm }, None).unwrap_err().to_string();
    assert!(err.contains("workspace.token") && err.contains("wksp encode"), "{err}");
}

/// A finished two-step VanillaDP run on 4 PointGoal demos: its episodes, normalizers, config
/// and run directory.
fn two_step_run() -> (Vec<PolicyEpisode>, Normalizers, PolicyTrainingConfig, tempfile::TempDir) {
    let task = PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap();
    let (batches, norm) = demos(&task, 4);
    let method = Method::VanillaDp(VanillaDp);
    let data = episodes(&batches, &method, &norm);
    let dir = tempfile::tempdir().unwrap();
    let config = PolicyTrainingConfig { max_steps: 2, ..PolicyTrainingConfig::preset("test", method).unwrap() };
    train_policy(&data, &norm, &config, dir.path(), |_, _, _| true).unwrap();
    (data, norm, config, dir)
}

#[test]
fn bad_training_settings_and_a_diverging_loss_stop_with_one_line() {
    let task = PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap();
    let (batches, norm) = demos(&task, 4);
    let method = Method::VanillaDp(VanillaDp);
    let data = episodes(&batches, &method, &norm);
    let base = PolicyTrainingConfig::preset("test", method.clone()).unwrap();
    for (config, want) in [
        (PolicyTrainingConfig { batch_size: 0, ..base.clone() }, "batch_size"),
        (PolicyTrainingConfig { checkpoint_every: 0, ..base.clone() }, "checkpoint_every"),
        (PolicyTrainingConfig { lr: f64::NAN, ..base.clone() }, "lr"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let err = train_policy(&data, &norm, &config, dir.path(), |_, _, _| true).unwrap_err().to_string();
        assert!(err.contains(want) && !err.contains('\n'), "{want}: {err}");
    }
    // A learning rate that blows the weights up: the first non-finite loss stops training.
    let dir = tempfile::tempdir().unwrap();
    let config = PolicyTrainingConfig { lr: 1e30, warmup_steps: 0, max_steps: 50, checkpoint_every: 1000, ..base };
    let err = train_policy(&data, &norm, &config, dir.path(), |_, _, _| true).unwrap_err().to_string();
    assert!(err.contains("the loss of step") && err.contains("stopped"), "{err}");
    assert!(!dir.path().join("model.safetensors").exists(), "no final model from a diverged run");
}

#[test]
fn an_edited_policy_config_is_refused_when_loaded() {
    let (_, _, _, dir) = two_step_run();
    let path = dir.path().join("config.json");
    let mut run: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    run["conditioning"]["obs_horizon"] = serde_json::json!(0);
    std::fs::write(&path, run.to_string()).unwrap();
    let err = TrainedPolicy::load(dir.path()).err().expect("refused").to_string();
    assert!(err.contains("config.json") && err.contains("obs_horizon"), "{err}");
}

#[test]
fn a_run_that_starts_over_removes_the_model_of_the_old_configuration() {
    let (data, norm, config, dir) = two_step_run();
    assert!(dir.path().join("model.safetensors").exists());
    // Another configuration into the same directory, stopped after its first step.
    let other = PolicyTrainingConfig { lr: config.lr / 2.0, ..config };
    let state = train_policy(&data, &norm, &other, dir.path(), |step, _, _| step < 1).unwrap();
    assert_eq!(state.step, 1);
    assert!(!dir.path().join("model.safetensors").exists(), "the old run's final model would pass for this one's");
    assert!(dir.path().join("last/state.json").exists() && !dir.path().join("last.next").exists());
}

#[test]
fn a_damaged_model_file_is_named_not_reported_as_a_bug() {
    let (_, _, _, dir) = two_step_run();
    std::fs::write(dir.path().join("model.safetensors"), b"not safetensors").unwrap();
    let err = TrainedPolicy::load(dir.path()).err().expect("refused").to_string();
    assert!(err.contains("model.safetensors") && !err.contains("bug"), "{err}");
}

#[test]
fn relabeled_data_of_the_same_lengths_is_a_new_run_and_a_lost_final_model_is_rewritten() {
    let (data, norm, config, dir) = two_step_run();
    // Killed after the last checkpoint, before the final model: the rerun writes it.
    std::fs::remove_file(dir.path().join("model.safetensors")).unwrap();
    assert_eq!(train_policy(&data, &norm, &config, dir.path(), |_, _, _| true).unwrap().step, 2);
    assert!(TrainedPolicy::load(dir.path()).is_ok());
    // The same lengths, other numbers: not a resume of the finished run.
    let mut moved = data.clone();
    moved[0].actions[3][0] += 0.25;
    let state = train_policy(&moved, &norm, &config, dir.path(), |step, _, _| step < 1).unwrap();
    assert_eq!(state.step, 1, "trained from the start on the new data");
}

#[test]
fn recorded_rollouts_are_the_same_rollouts_as_a_dataset_with_their_memory_and_outcome() {
    use arrow::array::{Array, AsArray};
    let task = PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap();
    let (batches, norm) = demos(&task, 8);
    let method = Method::Keyframe(Keyframe { keyframes: 1 });
    let dir = tempfile::tempdir().unwrap();
    let config = PolicyTrainingConfig { max_steps: 4, ..PolicyTrainingConfig::preset("test", method.clone()).unwrap() };
    train_policy(&episodes(&batches, &method, &norm), &norm, &config, dir.path(), |_, _, _| true).unwrap();
    let policy = TrainedPolicy::load(dir.path()).unwrap();
    let deployment = Deployment::for_method(&method, None).unwrap();
    let eval = EvalConfig { episodes: 5, keyframe: KEYFRAME, ..Default::default() };
    let (plain, _) = evaluate(&task, &policy, &deployment, &eval, |_, _| {}).unwrap();
    let (results, _, recorded) = evaluate_recorded(&task, &policy, &deployment, &eval, |_, _| {}).unwrap();
    let key = |r: &[wksp_operators::learn::policy::rollout::EpisodeResult]| r.iter().map(|r| (r.episode, r.outcome, r.steps, r.replans)).collect::<Vec<_>>();
    assert_eq!(key(&plain), key(&results), "recording does not change the rollouts");
    assert_eq!(recorded.len(), 5);
    for (frames, result) in recorded.iter().zip(&results) {
        assert_eq!(frames.num_rows(), result.steps);
        let replans = frames.column_by_name(EVAL_REPLAN).unwrap().as_boolean().true_count();
        assert_eq!(replans, result.replans);
        let outcome = frames.column_by_name(EVAL_OUTCOME).unwrap().as_string::<i32>().clone();
        assert!(outcome.iter().all(|o| o == Some(result.outcome.as_str())));
        // The Keyframe rule's FIFO, as the events stage writes it: the goal frame once seen.
        let memory = frames.column_by_name("event.memory").unwrap().as_list::<i32>().clone();
        let shown = frames.column_by_name("privileged.salient_step").unwrap().as_primitive::<arrow::datatypes::Int64Type>().value(0);
        assert_eq!(memory.value(7).as_primitive::<arrow::datatypes::Int64Type>().values(), &[shown], "episode {}", result.episode);
        assert_eq!(memory.value(0).len(), usize::from(shown == 0));
    }
    let out = tempfile::tempdir().unwrap();
    let root = out.path().join("rollouts");
    let info = write_recording(&root, &task, serde_json::json!({ "test": 1 }), &recorded).unwrap();
    assert_eq!((info.total_episodes, info.total_frames), (5, 40));
    let dataset = Dataset::open(&root).unwrap();
    assert_eq!(dataset.episodes().len(), 5);
    let err = write_recording(&out.path().join("none"), &task, serde_json::json!({}), &[]).unwrap_err();
    assert!(err.to_string().contains("no rollouts"), "{err}");
}

#[test]
fn rollouts_in_waves_of_any_size_are_the_same_rollouts() {
    let task = PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap();
    let (batches, norm) = demos(&task, 8);
    let method = Method::VanillaDp(VanillaDp);
    let dir = tempfile::tempdir().unwrap();
    let config = PolicyTrainingConfig { max_steps: 30, ..PolicyTrainingConfig::preset("test", method.clone()).unwrap() };
    train_policy(&episodes(&batches, &method, &norm), &norm, &config, dir.path(), |_, _, _| true).unwrap();
    let policy = TrainedPolicy::load(dir.path()).unwrap();
    let deployment = Deployment::for_method(&method, None).unwrap();
    let rollouts = |wave: usize| {
        let eval = EvalConfig { episodes: 7, wave, ..Default::default() };
        let (_, _, recorded) = evaluate_recorded(&task, &policy, &deployment, &eval, |_, _| {}).unwrap();
        recorded.iter().map(|frames| wksp_operators::core::batch::f32_vector_rows(frames, "action").unwrap().0).collect::<Vec<_>>()
    };
    let all = rollouts(100);
    // A rollout's noise is its own; what its batch changes is the last bits of the network's
    // batched matmuls (7e-7 here), not its rollout.
    for wave in [1, 3] {
        let got = rollouts(wave);
        assert_eq!(got.iter().map(Vec::len).collect::<Vec<_>>(), all.iter().map(Vec::len).collect::<Vec<_>>(), "wave {wave}");
        let worst = got.iter().zip(&all).flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs())).fold(0f32, f32::max);
        assert!(worst < 1e-5, "wave {wave}: actions differ by {worst}");
    }
    // As a dataflow source, wave k runs on worker k mod W: the same batches, so the same bits
    // on any worker count, and the same as the loop's.
    let eval = EvalConfig { episodes: 7, wave: 3, ..Default::default() };
    let (looped, _, in_loop) = evaluate_recorded(&task, &policy, &deployment, &eval, |_, _| {}).unwrap();
    let (task, policy, deployment) = (Arc::new(task), Arc::new(policy), Arc::new(deployment));
    for workers in [1, 3] {
        let source = Arc::new(RolloutSource::new(task.clone(), policy.clone(), deployment.clone(), eval.clone(), true).unwrap());
        let (sink, out) = CollectSink::new();
        dataflow::run(timely::Config::process(workers), source.clone(), vec![], || Ok(Box::new(sink)), RunOptions::default()).unwrap();
        assert!(*out.lock().unwrap() == in_loop, "{workers} workers");
        let key =
            |r: &[wksp_operators::learn::policy::rollout::EpisodeResult]| r.iter().map(|r| (r.episode, r.outcome, r.steps, r.replans)).collect::<Vec<_>>();
        assert_eq!(key(&source.results().unwrap()), key(&looped), "{workers} workers");
    }
    let eval = EvalConfig { episodes: 2, wave: 0, ..Default::default() };
    assert!(evaluate(task.as_ref(), &policy, &deployment, &eval, |_, _| {}).err().unwrap().to_string().contains("wave"));
    assert!(RolloutSource::new(task, policy, deployment, eval, false).err().unwrap().to_string().contains("wave"));
}

/// Episodes whose action is where a marked patch lies: each frame has 4 patches of 2 features
/// (`[marked ? 1 : -1, position]`, positions -1, -1/3, 1/3, 1), the marked patch is drawn per
/// episode, and every action is its position. The frame's mean token is the same in every
/// episode, so only a pooler that looks at the patches can act.
fn marked_patch_episodes(episodes: usize) -> Vec<PolicyEpisode> {
    let position = |p: usize| -1.0 + 2.0 * p as f32 / 3.0;
    (0..episodes)
        .map(|e| {
            let marked = e % 4;
            let frame: Vec<f32> = (0..4).flat_map(|p| [if p == marked { 1.0 } else { -1.0 }, position(p)]).collect();
            PolicyEpisode {
                episode: e as i64,
                history: wksp_operators::learn::policy::History { obs: vec![vec![0.0]; 8], patches: vec![frame; 8], ..Default::default() },
                actions: vec![vec![position(marked)]; 8],
            }
        })
        .collect()
}

#[test]
fn a_baseline_learns_with_its_image_pooler_what_the_mean_token_hides() {
    use wksp_operators::learn::policy::ImagePooler;
    use wksp_operators::learn::policy::train::ImageFeatures;
    let data = marked_patch_episodes(32);
    let mean = |e: &PolicyEpisode| wksp_operators::vision::patch::mean_token(&e.history.patches[0], 2);
    assert!(data.iter().all(|e| mean(e) == mean(&data[0])), "the mean token tells nothing");
    let unit = |n: usize| MinMax::new(vec![-1.0; n], vec![1.0; n]);
    let norm = Normalizers { obs: unit(1), action: unit(1), token: None, image: Some(unit(2)) };
    let method = Method::VanillaDp(VanillaDp);
    let image = ImageFeatures { pooler: Some(ImagePooler { dim: 8, heads: 2 }), ..ImageFeatures::mean("tokens.global") };
    let config = PolicyTrainingConfig { image: Some(image), ..PolicyTrainingConfig::preset("test", method).unwrap() };
    let dir = tempfile::tempdir().unwrap();
    train_policy(&data, &norm, &config, dir.path(), |_, _, _| true).unwrap();
    let policy = TrainedPolicy::load(dir.path()).unwrap();
    assert_eq!(policy.run.conditioning.cond_dim(), 2 + 2 * 8, "two states, then two pooled frames");

    // The pooler trained with the policy: its weights moved from their initialization.
    let fresh = TrainedPolicy::new(policy.run.clone()).unwrap();
    let weights =
        |p: &TrainedPolicy| p.vars.data().lock().unwrap().get("image_pooler.obs_proj.weight").unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(weights(&policy).iter().zip(weights(&fresh)).any(|(a, b)| (a - b).abs() > 1e-3), "the pooler's weights are trained");

    // A training batch's pooled rows are the deployed condition's last features.
    let (a, b) = (&data[1].history, &data[2].history);
    let batch = policy.pool_frames(&[Some(&a.patches[2]), Some(&a.patches[3]), Some(&b.patches[0]), Some(&b.patches[0])], 2).unwrap();
    let rows: Vec<Vec<f32>> = batch.to_vec2().unwrap();
    for (history, t, row) in [(a, 3, &rows[0]), (b, 0, &rows[1])] {
        let mut cond = Vec::new();
        policy.condition(history, t, &mut cond).unwrap();
        assert!(cond[2..].iter().zip(row).all(|(x, y)| (x - y).abs() < 1e-6), "{cond:?} vs {row:?}");
    }
    let empty: Vec<f32> = policy.pool_frames(&[None, Some(&a.patches[0])], 1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!(empty[..8].iter().all(|&v| v == 0.0) && empty[8..].iter().any(|&v| v != 0.0), "an empty slot pools to zeros");

    // It acts where the marked patch is, for each of the four: every action of the chunk is
    // nearer that position than any other (the positions are 2/3 apart).
    for e in &data[..4] {
        let mut cond = Vec::new();
        policy.condition(&e.history, 7, &mut cond).unwrap();
        let chunk = &policy.act(&cond, 3).unwrap()[0];
        let error = chunk.iter().map(|a| (a[0] - e.actions[0][0]).abs()).fold(0f32, f32::max);
        assert!(error < 1.0 / 3.0, "episode {}: actions {chunk:?} for position {}", e.episode, e.actions[0][0]);
    }
}
