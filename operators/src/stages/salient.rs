//! Salient sets (paper section 3): per timestep t, the set S_t of at most m tokens the
//! workspace encoder must be able to reconstruct. Every event token from a time t' <= t
//! persists; transient tokens belong to t only.
//!
//! For state tasks (PointGoal) a token is the observation of its source step, and a transient
//! token is added every `tracking_interval` frames. For image tasks (the input has
//! `label.point.event`, from the point stage) a token is a patch of that step's frame, chosen by
//! patch lookup from a labeled point on the grid of the token column (`tokens`): each point an
//! event frame got is an event member while the event is remembered, and each point a frame got
//! from the transient prompt is a transient member of that frame (the point stage decides which
//! frames are tracked; `tracking_interval` is not used). A point outside the backbone's view
//! gives no member; the same (step, patch) twice is one member.
//!
//! # Schema
//! In: `episode_index`, `frame_index`, `event.memory` (List<Int64>: the event frames
//! remembered at t); image tasks also `label.point.event`, `label.point.transient` and the
//! token column with its grid (`wksp.token_grid`).
//! Out: the input plus, as parallel lists, `salient.step` (List<Int64>: source timestep of
//! each member) and `salient.kind` (List<Int8>: 0 event, 1 transient); image tasks also
//! `salient.patch` (List<Int32>: each member's patch on the grid) and `salient.point`
//! (List<FixedSizeList<Float32, 2>>: its labeled point). State tasks have no patch column
//! (a member is the whole observation), rather than lists of nulls, which LeRobot's loader
//! cannot turn into tensors. Members: events oldest first, then transient ones; at most
//! `max_size`, the oldest kept.
//!
//! # State
//! State tasks: none (`event.memory` carries the persistence). Image tasks: each open
//! episode's event points (dropped at its end), since a remembered event's patch was named on
//! its own frame.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use arrow::array::{Array, AsArray, Int8Builder, Int32Builder, Int64Builder, ListBuilder, RecordBatch};
use arrow::datatypes::{DataType, Field, Int64Type, SchemaRef};
use serde::{Deserialize, Serialize};

use crate::core::batch;
use crate::core::error::{Error, Result};
use crate::core::op::{BatchOp, Stage};
use crate::core::schema::{self, EPISODE_INDEX, EVENT_MEMORY, FRAME_INDEX, LABEL_POINT_EVENT, LABEL_POINT_TRANSIENT};
use crate::vision::{TokenGrid, patch_of};

/// `salient.step`: source timestep of each member of S_t.
pub const SALIENT_STEP: &str = "salient.step";
/// `salient.kind`: 0 for an event token, 1 for a transient one.
pub const SALIENT_KIND: &str = "salient.kind";
/// `salient.patch`: the member's patch on the backbone grid (image tasks).
pub const SALIENT_PATCH: &str = "salient.patch";
/// `salient.point`: the labeled point of each member (image tasks).
pub const SALIENT_POINT: &str = "salient.point";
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
    /// State tasks: add the current observation as a transient token every
    /// `tracking_interval` frames (0: never).
    pub tracking_interval: i64,
    /// Image tasks: the token column whose patch grid points are looked up on.
    pub tokens: String,
}

impl SalientSetsConfig {
    /// The salient stage recorded in a dataset's provenance (the last one), if any.
    pub fn of_dataset(dataset: &crate::dataset::Dataset) -> Option<Self> {
        let record = dataset.info().wksp_stages.iter().rev().find(|s| s.stage == "salient")?;
        serde_json::from_value(record.config.clone()).ok()
    }
}

impl Default for SalientSetsConfig {
    fn default() -> Self {
        Self { max_size: 8, tracking_interval: 0, tokens: "tokens.global".into() }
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

    /// Image tasks: the members of S_t as (step, kind, patch, point), from the remembered events'
    /// patches (`event_patches`, by event frame) and this frame's transient patches.
    pub fn patch_members(&self, memory: &[i64], event_patches: &EventPatches, t: i64, transient: &[(i32, [f32; 2])]) -> Vec<(i64, i8, i32, [f32; 2])> {
        let mut out: Vec<(i64, i8, i32, [f32; 2])> = Vec::new();
        let events = memory.iter().flat_map(|&e| event_patches.get(&e).into_iter().flatten().map(move |&(p, q)| (e, KIND_EVENT, p, q)));
        for member in events.chain(transient.iter().map(|&(p, q)| (t, KIND_TRANSIENT, p, q))) {
            if !out.iter().any(|m| m.0 == member.0 && m.2 == member.2) {
                out.push(member);
            }
        }
        out.truncate(self.max_size);
        out
    }
}

impl Stage for SalientSetsConfig {
    fn name(&self) -> &'static str {
        "salient"
    }
    fn config_json(&self) -> Result<serde_json::Value> {
        crate::core::op::config_value("salient", self)
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        if self.max_size == 0 || self.tracking_interval < 0 {
            return Err(Error::Config("salient sets: max_size >= 1 and tracking_interval >= 0 are required".into()));
        }
        let stage = "salient";
        schema::require(input, FRAME_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
        schema::require(
            input,
            EVENT_MEMORY,
            stage,
            "List<Int64> of remembered events (run `wksp events` first)",
            |t| matches!(t, DataType::List(f) if f.data_type() == &DataType::Int64),
        )?;
        let list = |t: DataType| DataType::List(Arc::new(Field::new_list_field(t, true)));
        let mut fields = vec![Field::new(SALIENT_STEP, list(DataType::Int64), false), Field::new(SALIENT_KIND, list(DataType::Int8), false)];
        let grid = if input.column_with_name(LABEL_POINT_EVENT).is_some() {
            schema::require(input, EPISODE_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
            for column in [LABEL_POINT_EVENT, LABEL_POINT_TRANSIENT] {
                schema::require(input, column, stage, "List<FixedSizeList<Float32, 2>> points (from the point stage)", |t| {
                    schema::types_compatible(&schema::points_type(), t)
                })?;
            }
            let field = input.field_with_name(&self.tokens).map_err(|_| {
                Error::schema(
                    crate::Location::default().column(&self.tokens),
                    "missing: image salient sets look points up on a token column's patch grid (run `wksp tokenize` first, or set tokens)",
                )
            })?;
            let grid = TokenGrid::of_field(field)
                .ok_or_else(|| Error::schema(crate::Location::default().column(&self.tokens), "no patch grid in the field metadata (wksp.token_grid)"))?;
            fields.push(Field::new(SALIENT_PATCH, list(DataType::Int32), false));
            fields.push(Field::new(SALIENT_POINT, schema::points_type(), false));
            Some(grid)
        } else {
            None
        };
        let output = schema::with_appended(input, fields, stage)?;
        Ok(Box::new(SalientSets { config: self.clone(), output, grid, event_patches: HashMap::new() }))
    }
}

/// The (patch, point) pairs named on each event frame of an episode, by frame.
pub type EventPatches = BTreeMap<i64, Vec<(i32, [f32; 2])>>;

/// The salient-set stage's core; see the module docs.
pub struct SalientSets {
    config: SalientSetsConfig,
    output: SchemaRef,
    /// The patch grid, for image tasks.
    grid: Option<TokenGrid>,
    /// Per open episode: the patches (and points) named on each of its event frames.
    event_patches: HashMap<i64, EventPatches>,
}

impl SalientSets {
    fn patches(&self, points: &Option<Vec<[f32; 2]>>, grid: &TokenGrid) -> Vec<(i32, [f32; 2])> {
        points.iter().flatten().filter_map(|&p| patch_of(p, grid).map(|i| (i as i32, p))).collect()
    }
}

impl BatchOp for SalientSets {
    fn name(&self) -> &'static str {
        "SalientSets"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>> {
        let memory = frames
            .column_by_name(EVENT_MEMORY)
            .and_then(|c| c.as_list_opt::<i32>())
            .ok_or_else(|| Error::Internal("validated event.memory vanished".into()))?;
        // Image tasks: the grid, the frames' points, and the episode's event patches so far.
        let image = match self.grid {
            Some(grid) => {
                let episode = batch::episode_of(&frames)?;
                let points = (batch::points_rows(&frames, LABEL_POINT_EVENT)?, batch::points_rows(&frames, LABEL_POINT_TRANSIENT)?);
                Some((grid, episode, points))
            }
            None => None,
        };
        let mut event_patches = image.as_ref().and_then(|(_, episode, _)| self.event_patches.remove(episode)).unwrap_or_default();
        let (mut steps, mut kinds, mut patches, mut points) =
            (ListBuilder::new(Int64Builder::new()), ListBuilder::new(Int8Builder::new()), ListBuilder::new(Int32Builder::new()), Vec::new());
        for (r, &t) in batch::frame_indices(&frames)?.iter().enumerate() {
            let remembered = if memory.is_valid(r) { memory.value(r).as_primitive::<Int64Type>().values().to_vec() } else { Vec::new() };
            let members: Vec<(i64, i8, Option<i32>, [f32; 2])> = match &image {
                Some((grid, _, (event_points, transient_points))) => {
                    if event_points[r].is_some() {
                        event_patches.insert(t, self.patches(&event_points[r], grid));
                    }
                    let transient = self.patches(&transient_points[r], grid);
                    self.config.patch_members(&remembered, &event_patches, t, &transient).into_iter().map(|(s, k, p, q)| (s, k, Some(p), q)).collect()
                }
                None => self.config.members(t, &remembered).into_iter().map(|(s, k)| (s, k, None, [f32::NAN; 2])).collect(),
            };
            steps.append_value(members.iter().map(|m| Some(m.0)));
            kinds.append_value(members.iter().map(|m| Some(m.1)));
            patches.append_value(members.iter().map(|m| m.2));
            if image.is_some() {
                points.push(Some(members.iter().map(|m| m.3).collect()));
            }
        }
        let mut columns = frames.columns().to_vec();
        columns.push(Arc::new(steps.finish()));
        columns.push(Arc::new(kinds.finish()));
        if let Some((_, episode, _)) = image {
            self.event_patches.insert(episode, event_patches);
            columns.push(Arc::new(patches.finish()));
            columns.push(Arc::new(batch::points_array(&points)));
        }
        Ok(vec![RecordBatch::try_new(self.output.clone(), columns)?])
    }
    fn end_episode(&mut self, episode: i64) -> Result<Vec<RecordBatch>> {
        self.event_patches.remove(&episode);
        Ok(Vec::new())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_persist_transients_do_not_and_the_cap_keeps_the_oldest() {
        let c = SalientSetsConfig { max_size: 3, tracking_interval: 2, ..Default::default() };
        assert_eq!(c.members(4, &[1, 3]), vec![(1, KIND_EVENT), (3, KIND_EVENT), (4, KIND_TRANSIENT)]);
        assert_eq!(c.members(5, &[1, 3]), vec![(1, KIND_EVENT), (3, KIND_EVENT)]);
        assert_eq!(c.members(6, &[1, 3, 5]), vec![(1, KIND_EVENT), (3, KIND_EVENT), (5, KIND_EVENT)]);
        assert_eq!(SalientSetsConfig::default().members(0, &[]), vec![]);
    }

    #[test]
    fn image_members_persist_per_event_patch_and_deduplicate() {
        let c = SalientSetsConfig { max_size: 4, ..Default::default() };
        let p = [0.5f32, 0.5];
        let events = BTreeMap::from([(2, vec![(5, p), (5, p), (9, p)]), (6, vec![]), (8, vec![(1, p)])]);
        // Event 6 got no point (dropped): no member. Event 8 is not remembered yet.
        let m = c.patch_members(&[2, 6], &events, 7, &[(3, p), (3, p)]);
        assert_eq!(m.iter().map(|m| (m.0, m.1, m.2)).collect::<Vec<_>>(), vec![(2, KIND_EVENT, 5), (2, KIND_EVENT, 9), (7, KIND_TRANSIENT, 3)]);
        let capped = c.patch_members(&[2, 8], &events, 9, &[(4, p), (0, p)]);
        assert_eq!(capped.iter().map(|m| (m.0, m.2)).collect::<Vec<_>>(), vec![(2, 5), (2, 9), (8, 1), (9, 4)]);
    }
}
