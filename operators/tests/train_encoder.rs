//! The workspace encoder learns to remember PointGoal's goal: trained on salient sets from clean
//! oracle events, its decoder reports an element only once the goal was shown, carrying the
//! goal's sign, long after the observation stopped showing it. And a stopped run resumes to the
//! same weights as an uninterrupted one.

use std::sync::Arc;

use arrow::array::RecordBatch;
use wksp_operators::core::op::{StageRef, run_episodes};
use wksp_operators::learn::encoder::{EncoderEpisode, EncoderTrainingConfig, WorkspaceModel, decode_episode, episode_from_batch, train_encoder};
use wksp_operators::stages::events::WkspEventsConfig;
use wksp_operators::stages::label::OracleLabelerConfig;
use wksp_operators::stages::salient::SalientSetsConfig;
use wksp_operators::tasks::Task;
use wksp_operators::tasks::point_goal::{PointGoal, PointGoalConfig};

fn salient_episodes(horizon: usize, episodes: i64) -> (Vec<EncoderEpisode>, Vec<(f32, usize)>) {
    let task = PointGoal::new(PointGoalConfig { horizon, ..Default::default() }).unwrap();
    let stages: Vec<StageRef> = vec![
        Arc::new(OracleLabelerConfig::default()),
        Arc::new(WkspEventsConfig::paper(1, 1)),
        Arc::new(SalientSetsConfig { max_size: 2, tracking_interval: 0, ..Default::default() }),
    ];
    let mut truth = Vec::new();
    let demos: Vec<_> = (0..episodes).map(|e| task.demonstrate(3, e).unwrap()).collect();
    for d in &demos {
        let env = task.reset(wksp_operators::tasks::episode_seed(3, wksp_operators::core::batch::episode_of(&d.frames).unwrap()));
        truth.push((env.goal(), env.salient_step()));
    }
    let out = run_episodes(&stages, &task.schema(), demos.into_iter().map(|d| Ok(d.frames))).unwrap();
    (out.iter().map(|b| episode_from_batch(b, &Default::default()).unwrap()).collect(), truth)
}

#[test]
fn the_decoder_recalls_the_goal_only_after_it_was_shown() {
    let (episodes, truth) = salient_episodes(16, 160);
    let dir = tempfile::tempdir().unwrap();
    let config = EncoderTrainingConfig::preset("test").unwrap();
    let state = train_encoder(&episodes, &config, dir.path(), |_, _, _| true).unwrap();
    let (best, _) = state.best_val.unwrap();
    let first_val = state.metrics.iter().find(|m| m.split == "val").unwrap().loss;
    assert!(best < first_val, "validation loss improved: {first_val} -> {best}");
    assert!(dir.path().join("metrics.parquet").exists() && dir.path().join("model.safetensors").exists());

    let model = WorkspaceModel::load(dir.path()).unwrap();
    let (mut right, mut total) = (0, 0);
    for (episode, (goal, t_s)) in episodes.iter().zip(&truth).take(80) {
        let slots = decode_episode(&model, episode, config.proprio_dims, 0).unwrap();
        for (t, slots) in slots.iter().enumerate() {
            let (p, feature) = slots.iter().cloned().fold((0.0, vec![]), |a, b| if b.0 > a.0 { b } else { a });
            let ok = if t < *t_s { p < 0.5 } else { p > 0.5 && feature[2].signum() == goal.signum() };
            right += usize::from(ok);
            total += 1;
        }
    }
    let accuracy = right as f64 / total as f64;
    eprintln!("decoder accuracy {:.1}% over {total} steps; best val loss {best:.4} (first {first_val:.4})", 100.0 * accuracy);
    assert!(accuracy > 0.9, "decoder reads the remembered goal correctly at {:.1}% of steps", 100.0 * accuracy);
}

#[test]
fn a_stopped_run_resumes_to_the_same_weights() {
    let (episodes, _) = salient_episodes(8, 30);
    let config = EncoderTrainingConfig { max_steps: 30, eval_every: 10, batch_size: 4, ..EncoderTrainingConfig::preset("test").unwrap() };
    let straight = tempfile::tempdir().unwrap();
    train_encoder(&episodes, &config, straight.path(), |_, _, _| true).unwrap();
    let resumed = tempfile::tempdir().unwrap();
    let stopped = train_encoder(&episodes, &config, resumed.path(), |step, _, _| step < 15).unwrap();
    assert_eq!(stopped.step, 15);
    let done = train_encoder(&episodes, &config, resumed.path(), |_, _, _| true).unwrap();
    assert_eq!(done.step, 30);
    for file in ["model.safetensors", "last/model.safetensors", "last/optimizer.safetensors"] {
        let a = std::fs::read(straight.path().join(file)).unwrap();
        let b = std::fs::read(resumed.path().join(file)).unwrap();
        assert!(a == b, "{file} differs");
    }
}

#[test]
fn encoding_a_dataset_is_the_same_on_one_and_two_workers() {
    use wksp_operators::core::dataflow::{self, CollectSink, EpisodesSource, RunOptions};
    use wksp_operators::stages::encode::{EncodeConfig, WORKSPACE_TOKEN};
    let (episodes, _) = salient_episodes(8, 12);
    let config = EncoderTrainingConfig { max_steps: 10, eval_every: 10, batch_size: 4, ..EncoderTrainingConfig::preset("test").unwrap() };
    let run = tempfile::tempdir().unwrap();
    train_encoder(&episodes, &config, run.path(), |_, _, _| true).unwrap();
    let task = PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap();
    let demos: Vec<RecordBatch> = (0..12).map(|e| task.demonstrate(3, e).unwrap().frames).collect();
    let stages: Vec<StageRef> = vec![Arc::new(EncodeConfig { run: run.path().to_path_buf(), seed: 5 })];
    let mut outs = Vec::new();
    for workers in [1, 2] {
        let (sink, out) = CollectSink::new();
        let source = Arc::new(EpisodesSource::new(task.schema(), demos.clone()));
        dataflow::run(timely::Config::process(workers), source, stages.clone(), || Ok(Box::new(sink)), RunOptions::default()).unwrap();
        outs.push(out.lock().unwrap().clone());
    }
    assert_eq!(outs[0], outs[1]);
    assert_eq!(outs[0].len(), 12);
    let tokens = outs[0][0].column_by_name(WORKSPACE_TOKEN).unwrap();
    assert_eq!(tokens.data_type(), &wksp_operators::core::schema::f32_vector(config.model.hidden));
    // The plan reads the run's config only; the provenance needs the weights, and says so.
    let stage = &stages[0];
    assert_eq!(stage.plan(&task.schema()).unwrap(), outs[0][0].schema());
    std::fs::remove_file(run.path().join("model.safetensors")).unwrap();
    assert_eq!(stage.plan(&task.schema()).unwrap(), outs[0][0].schema());
    let err = stage.config_json().unwrap_err().to_string();
    assert!(err.contains("model.safetensors"), "{err}");
    assert!(stage.build(&task.schema()).err().unwrap().to_string().contains("model.safetensors"));
}

#[test]
fn a_second_trainer_of_the_same_run_directory_fails_at_once() {
    let (episodes, _) = salient_episodes(8, 8);
    let config = EncoderTrainingConfig { max_steps: 2, eval_every: 2, batch_size: 2, ..EncoderTrainingConfig::preset("test").unwrap() };
    let run = tempfile::tempdir().unwrap();
    let held = wksp_operators::core::lock::DirLock::acquire(run.path(), "training run").unwrap();
    let err = train_encoder(&episodes, &config, run.path(), |_, _, _| true).unwrap_err().to_string();
    assert!(err.contains("training run is in use by pid"), "{err}");
    assert!(!run.path().join("config.json").exists(), "nothing written");
    drop(held);
    train_encoder(&episodes, &config, run.path(), |_, _, _| true).unwrap();
}
