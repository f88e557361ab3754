//! A pipeline composed in Rust with a stage of your own: PointGoal demos, the oracle labeler,
//! then `ActionNorm`, which adds `action.norm` (the L2 norm of each frame's action), written as
//! a LeRobot v3 dataset on 2 timely workers. The custom stage goes through the same runner as
//! the built-in ones: its name and config enter the dataset's provenance, a rerun finds the
//! output up to date, an interrupted run resumes.
//!
//! `cargo run --example compose_pipeline -- OUT_DIR`

use std::path::Path;
use std::sync::Arc;

use arrow::array::{Float32Array, RecordBatch};
use arrow::datatypes::{DataType, Field, SchemaRef};
use wksp::operators::Result;
use wksp::operators::core::batch::f32_vector_rows;
use wksp::operators::core::op::{BatchOp, Stage};
use wksp::operators::core::schema::{self, ACTION};
use wksp::operators::stages::label::OracleLabelerConfig;
use wksp::operators::tasks::point_goal::PointGoalConfig;
use wksp::pipelines::{CollectConfig, Pipeline, RunSummary, TaskConfig};

/// The plan node: validates the input when built, and says what provenance records.
struct ActionNorm;

impl Stage for ActionNorm {
    fn name(&self) -> &'static str {
        "action-norm"
    }
    fn config_json(&self) -> Result<serde_json::Value> {
        Ok(serde_json::json!({ "column": "action.norm" }))
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        schema::require(input, ACTION, self.name(), "a float vector", |t| matches!(t, DataType::FixedSizeList(..)))?;
        let output = schema::with_appended(input, vec![Field::new("action.norm", DataType::Float32, false)], self.name())?;
        Ok(Box::new(ActionNormOp { output }))
    }
}

/// The core: one batch of an episode's frames in, the same frames with the new column out.
struct ActionNormOp {
    output: SchemaRef,
}

impl BatchOp for ActionNormOp {
    fn name(&self) -> &'static str {
        "ActionNorm"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>> {
        let (values, dim) = f32_vector_rows(&frames, ACTION)?;
        let norms: Float32Array = values.chunks(dim.max(1)).map(|row| row.iter().map(|v| v * v).sum::<f32>().sqrt()).collect();
        let mut columns = frames.columns().to_vec();
        columns.push(Arc::new(norms));
        Ok(vec![RecordBatch::try_new(self.output.clone(), columns)?])
    }
}

/// Collects, labels and adds `action.norm` into `out` on 2 workers.
pub fn compose(out: &Path) -> Result<RunSummary> {
    let demos = CollectConfig { task: TaskConfig::PointGoal(PointGoalConfig { horizon: 16, ..Default::default() }), episodes: 8, seed: 1 };
    Pipeline::collect(demos).stage(OracleLabelerConfig { false_positive_rate: 0.1, ..Default::default() }).stage(ActionNorm).write(out).run(2)
}

fn main() -> anyhow::Result<()> {
    let out = std::env::args().nth(1).unwrap_or_else(|| "compose-out".into());
    let summary = compose(Path::new(&out))?;
    let info = wksp::operators::dataset::Dataset::open(Path::new(&out))?.info().clone();
    let stages: Vec<&str> = info.wksp_stages.iter().map(|s| s.stage.as_str()).collect();
    println!("{out}: {} episodes, {} frames; up to date already: {}; provenance {stages:?}", info.total_episodes, info.total_frames, summary.up_to_date);
    Ok(())
}
