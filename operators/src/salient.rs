//! Salient sets (paper section 3): per timestep t, the set S_t of at most m tokens the
//! workspace encoder must be able to reconstruct. Every event token from a time t' <= t
//! persists; transient tokens belong to t only.
//!
//! For state tasks (PointGoal) a token is the observation of its source step; for image tasks
//! it is a patch of that step's image, chosen by patch lookup from a labeled point (the vision
//! path fills `salient.patch`; here it is null: the whole observation).
//!
//! # Schema
//! In: `frame_index`, `event.memory` (List<Int64>: the event frames remembered at t).
//! Out: the input plus, as parallel lists, `salient.step` (List<Int64>: source timestep of
//! each member), `salient.kind` (List<Int8>: 0 event, 1 transient) and `salient.patch`
//! (List<Int32>, null for whole-observation tokens). Members: events oldest first, then the
//! transient token; at most `max_size`, the oldest kept.
//!
//! # State
//! Stateless: `event.memory` already carries the persistence.

use std::sync::Arc;

use arrow::array::{Array, AsArray, Int32Builder, Int64Builder, Int8Builder, ListBuilder, RecordBatch};
use arrow::datatypes::{DataType, Field, Int64Type, SchemaRef};
use serde::{Deserialize, Serialize};

use crate::batch;
use crate::error::{Error, Result};
use crate::op::{BatchOp, Stage};
use crate::schema::{self, EVENT_MEMORY, FRAME_INDEX};

/// `salient.step`: source timestep of each member of S_t.
pub const SALIENT_STEP: &str = "salient.step";
/// `salient.kind`: 0 for an event token, 1 for a transient one.
pub const SALIENT_KIND: &str = "salient.kind";
/// `salient.patch`: the member's patch on the backbone grid, null for a whole observation.
pub const SALIENT_PATCH: &str = "salient.patch";
/// [`SALIENT_KIND`] of an event token.
pub const KIND_EVENT: i8 = 0;
/// [`SALIENT_KIND`] of a transient token.
pub const KIND_TRANSIENT: i8 = 1;

/// Salient-set parameters.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SalientSetsConfig {
    /// m: the most members a set may have (the set decoder's slot count).
    pub max_size: usize,
    /// Add the current observation as a transient token every `tracking_interval` frames
    /// (0: never).
    pub tracking_interval: i64,
}

impl Default for SalientSetsConfig {
    fn default() -> Self {
        Self { max_size: 8, tracking_interval: 0 }
    }
}

impl SalientSetsConfig {
    /// The members of S_t for frame `t` with remembered events `memory`, as (step, kind).
    pub fn members(&self, t: i64, memory: &[i64]) -> Vec<(i64, i8)> {
        let mut out: Vec<(i64, i8)> = memory.iter().map(|&s| (s, KIND_EVENT)).collect();
        if self.tracking_interval > 0 && t % self.tracking_interval == 0 {
            out.push((t, KIND_TRANSIENT));
        }
        out.truncate(self.max_size);
        out
    }
}

impl Stage for SalientSetsConfig {
    fn name(&self) -> &'static str {
        "salient"
    }
    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        if self.max_size == 0 || self.tracking_interval < 0 {
            return Err(Error::Config("salient sets: max_size >= 1 and tracking_interval >= 0 are required".into()));
        }
        let stage = "salient";
        schema::require(input, FRAME_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
        schema::require(input, EVENT_MEMORY, stage, "List<Int64> of remembered events (run `wksp events` first)", |t| matches!(t, DataType::List(f) if f.data_type() == &DataType::Int64))?;
        let list = |t: DataType| DataType::List(Arc::new(Field::new_list_field(t, true)));
        let output = schema::with_appended(
            input,
            vec![Field::new(SALIENT_STEP, list(DataType::Int64), false), Field::new(SALIENT_KIND, list(DataType::Int8), false), Field::new(SALIENT_PATCH, list(DataType::Int32), false)],
            stage,
        )?;
        Ok(Box::new(SalientSets { config: self.clone(), output }))
    }
}

/// The salient-set stage's core; see the module docs.
pub struct SalientSets {
    config: SalientSetsConfig,
    output: SchemaRef,
}

impl BatchOp for SalientSets {
    fn name(&self) -> &'static str {
        "SalientSets"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>> {
        let memory = frames.column_by_name(EVENT_MEMORY).and_then(|c| c.as_list_opt::<i32>()).ok_or_else(|| Error::Internal("validated event.memory vanished".into()))?;
        let (mut steps, mut kinds, mut patches) = (ListBuilder::new(Int64Builder::new()), ListBuilder::new(Int8Builder::new()), ListBuilder::new(Int32Builder::new()));
        for (r, &t) in batch::frame_indices(&frames)?.iter().enumerate() {
            let remembered = if memory.is_valid(r) { memory.value(r).as_primitive::<Int64Type>().values().to_vec() } else { Vec::new() };
            let members = self.config.members(t, &remembered);
            steps.append_value(members.iter().map(|m| Some(m.0)));
            kinds.append_value(members.iter().map(|m| Some(m.1)));
            patches.append_value(members.iter().map(|_| None::<i32>));
        }
        let mut columns = frames.columns().to_vec();
        columns.push(Arc::new(steps.finish()));
        columns.push(Arc::new(kinds.finish()));
        columns.push(Arc::new(patches.finish()));
        Ok(vec![RecordBatch::try_new(self.output.clone(), columns)?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_persist_transients_do_not_and_the_cap_keeps_the_oldest() {
        let c = SalientSetsConfig { max_size: 3, tracking_interval: 2 };
        assert_eq!(c.members(4, &[1, 3]), vec![(1, KIND_EVENT), (3, KIND_EVENT), (4, KIND_TRANSIENT)]);
        assert_eq!(c.members(5, &[1, 3]), vec![(1, KIND_EVENT), (3, KIND_EVENT)]);
        assert_eq!(c.members(6, &[1, 3, 5]), vec![(1, KIND_EVENT), (3, KIND_EVENT), (5, KIND_EVENT)]);
        assert_eq!(SalientSetsConfig::default().members(0, &[]), vec![]);
    }
}
