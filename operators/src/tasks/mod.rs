//! Tasks: seeded environments with scripted experts that record demonstrations.
//!
//! A [`Task`] turns an episode seed into one expert episode in the demonstration schema
//! (key columns, `observation.state`, `action`, `privileged.*`), so that collection is the
//! same loop for every task and any number of workers.

pub mod point_goal;

use std::collections::HashMap;

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;

use crate::error::Result;

/// One expert episode and whether the expert succeeded.
#[derive(Debug, Clone)]
pub struct Demonstration {
    /// The frames, one batch.
    pub frames: RecordBatch,
    /// The task's success predicate at the end of the episode.
    pub success: bool,
}

/// A task that can record expert demonstrations.
pub trait Task: Send + Sync {
    /// The task's CLI name (`point-goal`).
    fn name(&self) -> &'static str;
    /// The resolved task configuration, for provenance.
    fn config_json(&self) -> serde_json::Value;
    /// Frame schema of the demonstrations.
    fn schema(&self) -> SchemaRef;
    /// Frames per second.
    fn fps(&self) -> u32;
    /// Task description (row 0 of `meta/tasks.parquet`).
    fn description(&self) -> String;
    /// Component names of vector columns.
    fn names(&self) -> HashMap<String, Vec<String>>;
    /// The expert's episode `episode` under dataset seed `seed`: a pure function of both.
    fn demonstrate(&self, seed: u64, episode: i64) -> Result<Demonstration>;
}

/// The seed of episode `episode` of a dataset seeded with `seed` (splitmix64 of both), so
/// that episodes are independent of which worker records them.
pub fn episode_seed(seed: u64, episode: i64) -> u64 {
    crate::label::mix(seed, episode as u64, 0x5eed)
}
