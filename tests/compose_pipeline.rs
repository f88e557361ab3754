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
