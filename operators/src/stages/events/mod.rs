//! Event post-processing (paper appendix C.2): from per-frame event answers (`label.event`) to
//! the events a policy should remember.
//!
//! Both rules write the same two columns, so everything downstream reads them alike:
//! `event.index` (Int32, the event's ordinal on an event frame, null elsewhere) and
//! `event.memory` (`List<Int64>`, the event frames remembered at this frame).
//!
//! - [`wksp`]: offline, over the whole episode: the median frame of each run of positives.
//! - [`keyframe`]: causal, as a deployed Keyframe baseline sees it: rising edges.
//! - [`incremental`]: the Wksp rule maintained by differential dataflow under label changes.
//! - [`report`]: event-time error against the privileged ground truth.

pub mod incremental;
pub mod keyframe;
pub mod report;
pub mod wksp;

use std::sync::Arc;

use arrow::array::{Array, AsArray, BooleanArray, Int32Array, Int64Builder, ListBuilder, RecordBatch};
use arrow::datatypes::{DataType, Field, SchemaRef};

use crate::core::error::{Error, Result};
use crate::core::schema::{self, EPISODE_INDEX, EVENT_INDEX, EVENT_MEMORY, FRAME_INDEX, LABEL_EVENT};

pub use keyframe::KeyframeConfig;
pub use wksp::WkspEventsConfig;

/// Validates a rule's input and returns its output schema.
fn output_schema(input: &SchemaRef, stage: &str) -> Result<SchemaRef> {
    schema::require(input, EPISODE_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
    schema::require(input, FRAME_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
    schema::require(input, LABEL_EVENT, stage, "Boolean event labels (run `wksp label` first)", |t| t == &DataType::Boolean)?;
    schema::with_appended(input, vec![Field::new(EVENT_INDEX, DataType::Int32, true), Field::new(EVENT_MEMORY, schema::i64_list(), false)], stage)
}

/// The `label.event` column of a validated batch.
fn labels(frames: &RecordBatch) -> Result<&BooleanArray> {
    frames.column_by_name(LABEL_EVENT).and_then(|c| c.as_boolean_opt()).ok_or_else(|| Error::Internal("validated label.event vanished".into()))
}

/// The labeled frames of a batch with their answers, `(frame, answer)`.
pub fn answers(frames: &RecordBatch) -> Result<Vec<(i64, bool)>> {
    let labels = labels(frames)?;
    let indices = crate::core::batch::frame_indices(frames)?;
    Ok((0..frames.num_rows()).filter(|&r| labels.is_valid(r)).map(|r| (indices[r], labels.value(r))).collect())
}

/// Appends `event.index` and `event.memory` to `frames`.
fn with_event_columns(frames: &RecordBatch, output: &SchemaRef, index: Vec<Option<i32>>, memory: Vec<Vec<i64>>) -> Result<RecordBatch> {
    let mut lists = ListBuilder::new(Int64Builder::new()).with_field(output_memory_field(output));
    for m in memory {
        lists.append_value(m.into_iter().map(Some));
    }
    let mut columns = frames.columns().to_vec();
    columns.push(Arc::new(Int32Array::from(index)));
    columns.push(Arc::new(lists.finish()));
    Ok(RecordBatch::try_new(output.clone(), columns)?)
}

fn output_memory_field(output: &SchemaRef) -> Arc<Field> {
    match output.field_with_name(EVENT_MEMORY).map(|f| f.data_type().clone()) {
        Ok(DataType::List(item)) => item,
        _ => Arc::new(Field::new_list_field(DataType::Int64, true)),
    }
}
