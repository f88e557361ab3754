//! Recorded rollouts (`wksp eval --record DIR`): every closed-loop episode as an episode of a
//! LeRobot v3 dataset, so failures can be looked at with the tools that read demonstrations
//! (`wksp render`, `wksp info`, `wksp probe`, DuckDB, LeRobot).
//!
//! # Schema
//! The task's demonstration schema ([`crate::tasks::Task::schema`]; `action` is the action the
//! policy took), then:
//! | column | type | meaning |
//! |---|---|---|
//! | `eval.replan` | bool | a new action chunk was sampled at this step |
//! | `event.memory` | `List<Int64>` | keyframe only: the Keyframe rule's FIFO after this step (frame indices), as the events stage writes it |
//! | `workspace.token` | f32 x D | wksp only: the frozen encoder's token at this step (not normalized), as `wksp encode` writes it |
//! | `workspace.slot_probability` | f32 x m (f32 when m = 1) | wksp only: the set decoder's existence probability of each of its m slots, read from that token (the paper's decoder firing) |
//! | `eval.outcome` | string | how the episode ended (`success`, `memory-error`, `control-error`), on every frame |
//!
//! "Which episodes failed by memory" is then `SELECT DISTINCT episode_index FROM
//! 'DIR/data/*/*.parquet' WHERE "eval.outcome" = 'memory-error'`.

use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, AsArray, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};

use candle_core::{Device, Tensor};

use super::{Memory, Method};
use crate::core::error::{Error, Result};
use crate::core::schema::{self, EVENT_MEMORY, WORKSPACE_TOKEN};
use crate::dataset::writer::DatasetMeta;
use crate::dataset::{DatasetInfo, DatasetWriter, StageRecord, WriterOptions, fingerprint};
use crate::learn::encoder::WorkspaceModel;
use crate::tasks::Task;

/// Whether a chunk was sampled at the step.
pub const EVAL_REPLAN: &str = "eval.replan";
/// The episode's outcome.
pub const EVAL_OUTCOME: &str = "eval.outcome";
/// The set decoder's slot existence probabilities.
pub const SLOT_PROBABILITY: &str = "workspace.slot_probability";

/// The columns a rollout of `method` records beside the task's, before `eval.outcome`;
/// `encoder` is a Wksp encoder's (token width, decoder slots).
pub fn method_fields(method: &Method, encoder: Option<(usize, usize)>) -> Vec<Field> {
    let mut fields = vec![Field::new(EVAL_REPLAN, DataType::Boolean, false)];
    if method.memory() == Memory::Keyframes {
        fields.push(Field::new(EVENT_MEMORY, schema::i64_list(), false));
    }
    if let (Memory::WorkspaceTokens, Some((width, slots))) = (method.memory(), encoder) {
        fields.push(Field::new(WORKSPACE_TOKEN, schema::f32_vector(width), false));
        // A one-slot decoder's probabilities are a scalar column, as LeRobot stores shape [1].
        fields.push(if slots == 1 {
            Field::new(SLOT_PROBABILITY, DataType::Float32, false)
        } else {
            Field::new(SLOT_PROBABILITY, schema::f32_vector(slots), false)
        });
    }
    fields
}

/// The schema a [`crate::tasks::recorder::FrameRecorder`] fills for one rollout: the task's and
/// the method's columns (the outcome is appended once the episode has ended).
pub fn step_schema(task: &dyn Task, method: &Method, encoder: Option<(usize, usize)>) -> Result<SchemaRef> {
    schema::with_appended(&task.schema(), method_fields(method, encoder), "eval --record")
}

/// The set decoder's existence probability of each slot, read from one workspace token.
pub fn slot_probabilities(model: &WorkspaceModel, token: &[f32]) -> Result<Vec<f32>> {
    let read = || -> candle_core::Result<Vec<f32>> {
        let w = Tensor::from_slice(token, (1, token.len()), &Device::Cpu)?;
        let (_, logits) = model.decoder.forward(&w, false)?;
        candle_nn::ops::sigmoid(&logits)?.flatten_all()?.to_vec1::<f32>()
    };
    read().map_err(|e| Error::Internal(format!("decoder reading: {e}")))
}

/// The `eval.outcome` column.
fn outcome_field() -> Field {
    Field::new(EVAL_OUTCOME, DataType::Utf8, false)
}

/// One finished rollout's frames with `eval.outcome` appended.
pub fn with_outcome(frames: RecordBatch, outcome: &str) -> Result<RecordBatch> {
    let mut fields: Vec<Field> = frames.schema().fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.push(outcome_field());
    let mut columns = frames.columns().to_vec();
    columns.push(Arc::new(StringArray::from(vec![outcome; frames.num_rows()])));
    Ok(RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)?)
}

/// The outcome of one recorded rollout (its `eval.outcome`, the same on every frame).
pub fn outcome_of(frames: &RecordBatch) -> Result<&str> {
    frames
        .column_by_name(EVAL_OUTCOME)
        .and_then(|c| c.as_string_opt::<i32>())
        .filter(|c| !c.is_empty() && c.is_valid(0))
        .map(|c| c.value(0))
        .ok_or_else(|| Error::Internal(format!("a recorded rollout without its {EVAL_OUTCOME}")))
}

/// The schema of a recorded rollout as written: [`step_schema`] then `eval.outcome`.
pub fn recording_schema(task: &dyn Task, method: &Method, encoder: Option<(usize, usize)>) -> Result<SchemaRef> {
    schema::with_appended(step_schema(task, method, encoder)?.as_ref(), vec![outcome_field()], "eval --record")
}

/// Writes recorded rollouts as they finish, in episode order, into one dataset: opened (and
/// locked) before the first rollout runs, so that a second evaluation into the same directory
/// fails at once and memory holds one wave's frames, not every episode's.
pub struct RecordingWriter {
    writer: DatasetWriter,
    /// The last episode an interrupted write of the same provenance committed.
    committed: Option<i64>,
}

impl RecordingWriter {
    /// Opens `dir` for rollouts of `task` in `schema` ([`recording_schema`]), with `provenance`
    /// (what was evaluated and how) as its one stage. An interrupted write of the same
    /// provenance resumes after the episodes it committed.
    pub fn create(dir: &Path, task: &dyn Task, provenance: serde_json::Value, schema: SchemaRef) -> Result<Self> {
        let record = StageRecord { stage: "eval".into(), fingerprint: fingerprint(&["eval", &provenance.to_string()]), config: provenance };
        let meta = DatasetMeta { fps: task.fps(), robot_type: None, tasks: vec![task.description()], names: task.names(), stages: vec![record] };
        let writer = DatasetWriter::create(dir, schema, meta, WriterOptions::default())?;
        let committed = writer.committed().last().map(|r| r.episode_index);
        Ok(Self { writer, committed })
    }

    /// Writes one finished rollout (its frames with `eval.outcome`).
    pub fn push(&mut self, frames: &RecordBatch) -> Result<()> {
        let episode = crate::core::batch::episode_of(frames)?;
        if self.committed.is_none_or(|last| episode > last) {
            self.writer.write_episode(frames)?;
        }
        Ok(())
    }

    /// Writes the metadata and moves the dataset into place.
    pub fn finish(self) -> Result<DatasetInfo> {
        self.writer.finish()
    }
}

/// Writes the recorded rollouts `episodes` (in episode order, each with its outcome) of `task`
/// as the dataset `dir` at once (see [`RecordingWriter`]).
pub fn write_recording(dir: &Path, task: &dyn Task, provenance: serde_json::Value, episodes: &[RecordBatch]) -> Result<DatasetInfo> {
    let first = episodes.first().ok_or_else(|| Error::Config("no rollouts to record (--episodes 0)".into()))?;
    let mut writer = RecordingWriter::create(dir, task, provenance, first.schema())?;
    for frames in episodes {
        writer.push(frames)?;
    }
    writer.finish()
}
