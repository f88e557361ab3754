//! The operator contract: a stage's core ([`BatchOp`]), with no I/O, and the plan node that
//! builds it ([`Stage`]), validated against its input schema before any data flows.
//!
//! # The contract
//! - Every batch holds frames of exactly one episode, in frame order.
//! - `process` may see batches of several open episodes interleaved (one per timely worker
//!   they are routed to), but the batches of one episode arrive in frame order, split anywhere.
//! - `end_episode(e)` is called once all of episode `e`'s frames were passed to `process`;
//!   whatever the stage still holds for `e` must be returned then.
//! - Output batches are one-episode batches of [`BatchOp::output_schema`]. Splitting the input
//!   differently may split the output differently, but never changes its rows.
//!
//! Adapters: [`drive_episodes`] runs a stage in-process over whole episodes (the offline
//! reference); [`crate::core::dataflow`] runs it inside a timely dataflow on N workers; the online
//! source of [`crate::core::dataflow`] feeds it frames as they arrive.

use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;

use crate::core::error::Result;

/// A stage's per-batch core. One instance runs on each worker.
pub trait BatchOp: Send {
    /// The stage name, for logs and errors.
    fn name(&self) -> &'static str;
    /// The schema of every output batch.
    fn output_schema(&self) -> SchemaRef;
    /// Takes frames of one episode; returns the output frames that are ready.
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>>;
    /// All frames of `episode` were processed; returns what remains of its output.
    fn end_episode(&mut self, _episode: i64) -> Result<Vec<RecordBatch>> {
        Ok(Vec::new())
    }
}

/// A stage as a plan node: configuration that is validated against an input schema and says
/// its output schema and provenance without loading anything ([`Stage::plan`],
/// [`Stage::config_json`]), then builds a [`BatchOp`] once per worker ([`Stage::build`]), which
/// is where weights are read and connections made.
pub trait Stage: Send + Sync {
    /// The stage name, recorded in the output dataset's provenance.
    fn name(&self) -> &'static str;
    /// The resolved configuration, recorded in the output dataset's provenance; an error when
    /// something it must identify cannot be read (an encoder's weights).
    fn config_json(&self) -> Result<serde_json::Value>;
    /// Validates the stage against `input` and returns its output schema, failing with a schema
    /// error if a needed column is missing or has the wrong type. The default builds the core
    /// and reads its schema; stages whose build loads resources (weights, clients) override it.
    fn plan(&self, input: &SchemaRef) -> Result<SchemaRef> {
        Ok(self.build(input)?.output_schema())
    }
    /// Builds the core for `input` (after the checks of [`Stage::plan`]).
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>>;
    /// Builds the core for timely worker `worker` of `peers`: stages that spread external
    /// resources over workers (a labeler's endpoints) override it; the rest build as usual.
    fn build_on_worker(&self, input: &SchemaRef, worker: usize, peers: usize) -> Result<Box<dyn BatchOp>> {
        let _ = (worker, peers);
        self.build(input)
    }
}

/// The core of a stage that needs all of an episode's frames at once (a segment's median, a
/// causal pass over the episode); [`WholeEpisodes`] turns it into a [`BatchOp`].
pub trait EpisodeKernel: Send {
    /// The stage name, for logs and errors.
    fn name(&self) -> &'static str;
    /// The schema of every output batch.
    fn output_schema(&self) -> SchemaRef;
    /// All frames of `episode`, in order, as one batch -> its output frames.
    fn episode(&mut self, frames: RecordBatch, episode: i64) -> Result<RecordBatch>;
}

/// Holds each episode's batches until it ends, then hands the whole episode to the kernel.
pub struct WholeEpisodes<K> {
    kernel: K,
    input: SchemaRef,
    open: crate::core::batch::EpisodeBuffer,
}

impl<K: EpisodeKernel> WholeEpisodes<K> {
    /// `kernel` over frames of `input`.
    pub fn new(kernel: K, input: &SchemaRef) -> Self {
        Self { kernel, input: input.clone(), open: Default::default() }
    }
}

impl<K: EpisodeKernel> BatchOp for WholeEpisodes<K> {
    fn name(&self) -> &'static str {
        self.kernel.name()
    }
    fn output_schema(&self) -> SchemaRef {
        self.kernel.output_schema()
    }
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>> {
        self.open.push(frames)?;
        Ok(Vec::new())
    }
    fn end_episode(&mut self, episode: i64) -> Result<Vec<RecordBatch>> {
        match self.open.take(episode, &self.input)? {
            Some(frames) => Ok(vec![self.kernel.episode(frames, episode)?]),
            None => Ok(Vec::new()),
        }
    }
}

/// `config` as the JSON of a stage's provenance (a config that cannot be written as JSON is a
/// bug in its type).
pub fn config_value(stage: &str, config: &impl serde::Serialize) -> Result<serde_json::Value> {
    serde_json::to_value(config).map_err(|e| crate::core::error::Error::Internal(format!("{stage}: its config as JSON: {e}")))
}

/// A shareable stage.
pub type StageRef = Arc<dyn Stage>;

/// The output schema of `stages` planned in order over `input`, each validated against its
/// predecessor's output, with nothing loaded.
pub fn plan_chain(stages: &[StageRef], input: &SchemaRef) -> Result<SchemaRef> {
    stages.iter().try_fold(input.clone(), |schema, stage| stage.plan(&schema))
}

/// Stages run one after another, as one [`BatchOp`].
pub struct Chain {
    ops: Vec<Box<dyn BatchOp>>,
    schema: SchemaRef,
}

impl Chain {
    /// Builds `stages` in order over `input`, each validated against its predecessor's
    /// output.
    pub fn build(stages: &[StageRef], input: &SchemaRef) -> Result<Self> {
        let mut schema = input.clone();
        let mut ops = Vec::with_capacity(stages.len());
        for stage in stages {
            let op = stage.build(&schema)?;
            schema = op.output_schema();
            ops.push(op);
        }
        Ok(Self { ops, schema })
    }
}

impl BatchOp for Chain {
    fn name(&self) -> &'static str {
        "chain"
    }
    fn output_schema(&self) -> SchemaRef {
        self.schema.clone()
    }
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>> {
        let mut carry = vec![frames];
        for op in &mut self.ops {
            let mut next = Vec::new();
            for b in carry {
                next.extend(op.process(b)?);
            }
            carry = next;
        }
        Ok(carry)
    }
    fn end_episode(&mut self, episode: i64) -> Result<Vec<RecordBatch>> {
        // What a stage releases at the end of an episode is still part of that episode for the
        // next stage: feed it in before ending the episode there.
        let mut carry = Vec::new();
        for op in &mut self.ops {
            let mut next = Vec::new();
            for b in carry {
                next.extend(op.process(b)?);
            }
            next.extend(op.end_episode(episode)?);
            carry = next;
        }
        Ok(carry)
    }
}

/// [`drive_episodes`] over `stages` built on `input`, collecting each episode's output batch.
pub fn run_episodes(stages: &[StageRef], input: &SchemaRef, episodes: impl IntoIterator<Item = Result<RecordBatch>>) -> Result<Vec<RecordBatch>> {
    let mut chain = Chain::build(stages, input)?;
    let mut out = Vec::new();
    drive_episodes(&mut chain, episodes, |b| {
        out.push(b);
        Ok(())
    })?;
    Ok(out)
}

/// Runs `op` over whole episodes, in-process, calling `sink` with each episode's output
/// (concatenated into one batch). This is the reference every other adapter must match.
pub fn drive_episodes(
    op: &mut dyn BatchOp,
    episodes: impl IntoIterator<Item = Result<RecordBatch>>,
    mut sink: impl FnMut(RecordBatch) -> Result<()>,
) -> Result<()> {
    let schema = op.output_schema();
    for frames in episodes {
        let frames = frames?;
        let episode = crate::core::batch::episode_of(&frames)?;
        let mut out = op.process(frames)?;
        out.extend(op.end_episode(episode)?);
        let out: Vec<RecordBatch> = out.into_iter().filter(|b| b.num_rows() > 0).collect();
        if !out.is_empty() {
            sink(crate::core::batch::concat(&schema, &out)?)?;
        }
    }
    Ok(())
}
