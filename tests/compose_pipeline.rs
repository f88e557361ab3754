//! `examples/compose_pipeline.rs` runs: a pipeline composed in Rust with a user's own stage
//! gets provenance, the up-to-date check and the writer like the built-in stages.

#[path = "../examples/compose_pipeline.rs"]
#[allow(dead_code)]
mod example;

use arrow::array::AsArray;
use wksp::operators::dataset::Dataset;

#[test]
fn a_custom_stage_runs_through_the_pipeline_runner_with_provenance() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let first = example::compose(&out).unwrap();
    assert!(!first.up_to_date);
    let dataset = Dataset::open(&out).unwrap();
    let stages: Vec<&str> = dataset.info().wksp_stages.iter().map(|s| s.stage.as_str()).collect();
    assert_eq!(stages, ["collect", "label", "action-norm"]);
    assert_eq!(dataset.info().wksp_stages[2].config, serde_json::json!({ "column": "action.norm" }));
    for frames in dataset.read_episodes() {
        let frames = frames.unwrap();
        let (action, _) = wksp::operators::core::batch::f32_vector_rows(&frames, "action").unwrap();
        let norm = frames.column_by_name("action.norm").unwrap().as_primitive::<arrow::datatypes::Float32Type>().values().to_vec();
        assert_eq!(norm, action.iter().map(|a| a.abs()).collect::<Vec<_>>(), "PointGoal's action is one number");
    }
    assert!(example::compose(&out).unwrap().up_to_date, "the same pipeline into the same output is up to date");
}

#[test]
fn a_stage_over_other_numbers_made_by_the_same_stages_is_not_up_to_date() {
    use wksp::operators::dataset::{DatasetWriter, StageRecord, WriterOptions, writer::DatasetMeta};
    use wksp::operators::stages::label::OracleLabelerConfig;
    use wksp::operators::tasks::Task;
    use wksp::operators::tasks::point_goal::{PointGoal, PointGoalConfig};
    use wksp::pipelines::Pipeline;
    let dir = tempfile::tempdir().unwrap();
    let task = PointGoal::new(PointGoalConfig { horizon: 16, ..Default::default() }).unwrap();
    // Two inputs with the same provenance (as a VLM's nondeterministic relabel would give), other numbers.
    let input = |name: &str, seed: u64| {
        let root = dir.path().join(name);
        let stages = vec![StageRecord { stage: "collect".into(), config: serde_json::json!({}), fingerprint: "same".into() }];
        let meta = DatasetMeta { fps: task.fps(), robot_type: None, tasks: vec![task.description()], names: task.names(), stages };
        let mut w = DatasetWriter::create(&root, task.schema(), meta, WriterOptions::default()).unwrap();
        for e in 0..4 {
            w.write_episode(&task.demonstrate(seed, e).unwrap().frames).unwrap();
        }
        w.finish().unwrap();
        root
    };
    let (a, b) = (input("a", 1), input("b", 2));
    let out = dir.path().join("labels");
    let label = |from: &std::path::Path| Pipeline::from_dataset(from).stage(OracleLabelerConfig::default()).write(&out).run(1);
    assert!(!label(&a).unwrap().up_to_date);
    assert!(label(&a).unwrap().up_to_date, "the same input again is up to date");
    let err = label(&b).unwrap_err().to_string();
    assert!(err.contains("already holds a dataset made by another pipeline"), "{err}");
}

#[test]
fn appending_over_an_input_whose_old_episode_changed_is_refused_with_the_episode() {
    use wksp::operators::dataset::{DatasetWriter, StageRecord, WriterOptions, writer::DatasetMeta};
    use wksp::operators::stages::label::OracleLabelerConfig;
    use wksp::operators::tasks::Task;
    use wksp::operators::tasks::point_goal::{PointGoal, PointGoalConfig};
    use wksp::pipelines::Pipeline;
    let dir = tempfile::tempdir().unwrap();
    let task = PointGoal::new(PointGoalConfig { horizon: 16, ..Default::default() }).unwrap();
    // Inputs under one provenance: `episodes`, with episode 2 drawn from another seed in `changed`.
    let input = |name: &str, episodes: i64, changed: bool| {
        let root = dir.path().join(name);
        let stages = vec![StageRecord { stage: "collect".into(), config: serde_json::json!({}), fingerprint: "same".into() }];
        let meta = DatasetMeta { fps: task.fps(), robot_type: None, tasks: vec![task.description()], names: task.names(), stages };
        let mut w = DatasetWriter::create(&root, task.schema(), meta, WriterOptions::default()).unwrap();
        for e in 0..episodes {
            let seed = if changed && e == 2 { 9 } else { 1 };
            w.write_episode(&task.demonstrate(seed, e).unwrap().frames).unwrap();
        }
        w.finish().unwrap();
        root
    };
    let (small, grown, changed) = (input("small", 4, false), input("grown", 6, false), input("changed", 6, true));
    let out = dir.path().join("labels");
    let label = |from: &std::path::Path| Pipeline::from_dataset(from).stage(OracleLabelerConfig::default()).write(&out).append().run(1);
    label(&small).unwrap();
    let summary = label(&grown).unwrap();
    assert_eq!((summary.grown_from, summary.info.map(|i| i.total_episodes)), (Some(4), Some(6)));
    let err = label(&changed).unwrap_err().to_string();
    assert!(err.contains("episode 2") && err.contains("changed") && err.contains("remove"), "{err}");
}
