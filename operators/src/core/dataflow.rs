//! Runs stages inside a timely dataflow: N worker threads, N processes, batches routed by
//! `episode_index`, offline sources (datasets, simulators) and an online one (a channel).
//!
//! # Times
//! The timely timestamp of a batch is its `episode_index`. A source advances its time past an
//! episode when the episode ends; a stage's [`BatchOp::end_episode`] runs once the input
//! frontier passes the episode, and the sink writes episodes in increasing order as the
//! frontier passes them, which is what makes the output independent of worker count and of
//! how the frames were split into batches.
//!
//! # Example
//! ```
//! # use wksp_operators::core::dataflow::*;
//! # use wksp_operators::tasks::point_goal::{PointGoal, PointGoalConfig};
//! # use wksp_operators::stages::collect::CollectSource;
//! let source = CollectSource::new(PointGoal::new(PointGoalConfig { horizon: 8, ..Default::default() }).unwrap(), 4, 1);
//! let (sink, out) = CollectSink::new();
//! run(timely::Config::process(2), std::sync::Arc::new(source), vec![], || Ok(Box::new(sink)), RunOptions::default()).unwrap();
//! assert_eq!(out.lock().unwrap().len(), 4); // four episodes, in order
//! ```

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::rc::Rc;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use timely::container::CapacityContainerBuilder;
use timely::dataflow::channels::pact::Exchange;
use timely::dataflow::operators::generic::Operator;
use timely::dataflow::operators::{Concatenate, Probe};
use timely::dataflow::{InputHandle, ProbeHandle, Stream};

use crate::core::batch::{self, Frames};
use crate::core::cluster::{self, Workers};
use crate::core::error::{Error, Location, Result};
use crate::core::op::{BatchOp, StageRef};
use crate::core::schema::EPISODE_INDEX;

/// What a source hands the dataflow.
#[derive(Debug, Clone)]
pub enum SourceItem {
    /// Frames of one or more episodes, in order.
    Frames(RecordBatch),
    /// The episode has no more frames.
    EndEpisode(i64),
    /// Nothing arrived yet (online sources): the worker makes progress meanwhile.
    Idle,
    /// An item of one of the worker's lanes ([`FrameSource::lanes`]); the items above are lane 0's.
    Lane(usize, LaneItem),
}

/// What one lane of a source hands the dataflow.
#[derive(Debug, Clone)]
pub enum LaneItem {
    /// Frames of the lane's current episode.
    Frames(RecordBatch),
    /// The episode has no more frames.
    EndEpisode(i64),
    /// The lane sends nothing more.
    Close,
}

/// A source of frames; one instance is shared by all workers of a process.
pub trait FrameSource: Send + Sync {
    /// The schema of the frames.
    fn schema(&self) -> SchemaRef;
    /// What worker `worker` of `peers` feeds, in increasing episode order. Each episode must
    /// come from exactly one worker.
    fn items(&self, worker: usize, peers: usize) -> Result<Box<dyn Iterator<Item = Result<SourceItem>> + '_>>;
    /// Independent inputs of every worker, each in increasing episode order on its own (a
    /// stream source's senders, which interleave): the dataflow holds one timely input per
    /// lane, so an episode ends once every lane has passed it. Most sources have one.
    fn lanes(&self) -> usize {
        1
    }
    /// Whether `episode` was abandoned by the source (a stream that broke off inside it): its
    /// frames went through the stages, but the sink never gets it.
    fn abandoned(&self, _episode: i64) -> bool {
        false
    }
    /// The dataflow failed: an online source stops waiting for input, so that every worker ends.
    fn cancel(&self) {}
}

/// Where finished episodes go; it lives on worker 0 of process 0.
pub trait EpisodeSink: Send {
    /// A batch as it arrives (for online consumers; episodes may still be open).
    fn frames(&mut self, _frames: &RecordBatch) -> Result<()> {
        Ok(())
    }
    /// A complete episode, in increasing episode order.
    fn episode(&mut self, frames: RecordBatch) -> Result<()>;
    /// The stream has ended.
    fn finish(self: Box<Self>) -> Result<()> {
        Ok(())
    }
}

/// How a source's batches are cut before they enter the dataflow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Split {
    /// As the source gives them.
    #[default]
    Whole,
    /// Into pieces of random length, seeded per episode (the keystone test's incremental feed).
    Random {
        /// Seed of the piece lengths.
        seed: u64,
    },
    /// One frame per batch.
    FrameByFrame,
}

/// Options of [`run`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunOptions {
    /// How source batches are cut.
    pub split: Split,
    /// Episodes a worker may have in flight before it waits for the dataflow to catch up.
    pub max_in_flight: u64,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self { split: Split::Whole, max_in_flight: 8 }
    }
}

/// Shared first error of a worker's operators.
type ErrorSlot = Rc<RefCell<Option<Error>>>;

/// A stream of one-episode batches timestamped by episode.
pub type FrameStream<'scope> = Stream<'scope, u64, Vec<Frames>>;

/// Extension methods that make a dataflow read as a method chain.
pub trait FrameStreamExt<'scope> {
    /// Routes batches by episode and runs `op` on them.
    fn apply_op(self, op: Box<dyn BatchOp>, errors: ErrorSlot) -> FrameStream<'scope>;
    /// Routes everything to worker 0 and hands it to `sink` in episode order.
    fn sink_episodes(self, sink: Rc<RefCell<Option<Box<dyn EpisodeSink>>>>, schema: SchemaRef, errors: ErrorSlot);
}

fn record(errors: &ErrorSlot, result: Result<()>) {
    if let Err(e) = result {
        errors.borrow_mut().get_or_insert(e);
    }
}

impl<'scope> FrameStreamExt<'scope> for FrameStream<'scope> {
    fn apply_op(self, mut op: Box<dyn BatchOp>, errors: ErrorSlot) -> FrameStream<'scope> {
        let name = op.name();
        let route = Exchange::new(|f: &Frames| f.episode() as u64);
        self.unary_frontier(route, name, move |_, _| {
            // Episodes seen and not yet ended, with a capability to emit at their time.
            let mut open = BTreeMap::new();
            move |(input, frontier), output| {
                input.for_each_stamp(|cap, data| {
                    let Some(cap) = cap.retain_least(output.output_index()) else { return };
                    let time = *cap.time();
                    for container in data {
                        for frames in container.drain(..) {
                            if errors.borrow().is_some() {
                                continue;
                            }
                            match op.process(frames.into_batch()) {
                                Ok(out) => output.session(&cap).give_iterator(out.into_iter().filter(|b| b.num_rows() > 0).map(Frames::new)),
                                Err(e) => record(&errors, Err(e)),
                            }
                        }
                    }
                    open.entry(time).or_insert(cap);
                });
                while let Some(entry) = open.first_entry() {
                    if frontier.less_equal(entry.key()) {
                        break;
                    }
                    let (time, cap) = entry.remove_entry();
                    if errors.borrow().is_some() {
                        continue;
                    }
                    match op.end_episode(time as i64) {
                        Ok(out) => output.session(&cap).give_iterator(out.into_iter().filter(|b| b.num_rows() > 0).map(Frames::new)),
                        Err(e) => record(&errors, Err(e)),
                    }
                }
            }
        })
    }

    fn sink_episodes(self, sink: Rc<RefCell<Option<Box<dyn EpisodeSink>>>>, schema: SchemaRef, errors: ErrorSlot) {
        let mut stash: BTreeMap<u64, Vec<RecordBatch>> = BTreeMap::new();
        self.sink(Exchange::new(|_: &Frames| 0), "WriteEpisodes", move |(input, frontier)| {
            let mut sink = sink.borrow_mut();
            input.for_each_stamp(|cap, data| {
                let time = cap.least().copied().unwrap_or_default();
                for container in data {
                    for frames in container.drain(..) {
                        if let Some(s) = sink.as_mut() {
                            record(&errors, s.frames(frames.batch()));
                        }
                        stash.entry(time).or_default().push(frames.into_batch());
                    }
                }
            });
            while let Some(entry) = stash.first_entry() {
                if frontier.less_equal(entry.key()) {
                    break;
                }
                let parts = entry.remove();
                if errors.borrow().is_some() {
                    continue;
                }
                if let Some(s) = sink.as_mut() {
                    record(&errors, batch::concat(&schema, &parts).and_then(|b| s.episode(b)));
                }
            }
        });
    }
}

/// Plans every stage over the source schema (loading nothing), so that a schema error stops the
/// run before any worker starts; returns the output schema.
pub fn validate(source: &SchemaRef, stages: &[StageRef]) -> Result<SchemaRef> {
    crate::core::op::plan_chain(stages, source)
}

/// Runs `source -> stages -> sink` on the workers and processes of `workers` (a
/// `timely::Config`, or [`Workers`] with a cluster's secret: the processes of a cluster are
/// connected and authenticated by [`crate::core::cluster`]). `make_sink` is called only in
/// process 0, whose worker 0 owns the sink.
pub fn run(
    workers: impl Into<Workers>,
    source: Arc<dyn FrameSource>,
    stages: Vec<StageRef>,
    make_sink: impl FnOnce() -> Result<Box<dyn EpisodeSink>>,
    options: RunOptions,
) -> Result<()> {
    let workers = workers.into();
    let output_schema = validate(&source.schema(), &stages)?;
    let process = workers.process();
    let make = || -> Result<Box<dyn EpisodeSink>> { Ok(Box::new(SkipAbandoned { inner: make_sink()?, source: source.clone() })) };
    let sink: Arc<Mutex<Option<Box<dyn EpisodeSink>>>> = Arc::new(Mutex::new(if process == 0 { Some(make()?) } else { None }));
    // Worker 0 hands the sink back; it is finished only once every worker has succeeded, so a
    // failure on another worker never leaves a finished output with episodes missing.
    let finished_sink = sink.clone();
    let guards = cluster::execute(workers, move |worker| -> Result<()> {
        let (index, peers) = (worker.index(), worker.peers());
        let errors: ErrorSlot = Rc::default();
        let owned_sink = if index == 0 { sink.lock().map_err(|_| Error::Internal("sink lock poisoned".into()))?.take() } else { None };
        let sink_cell = Rc::new(RefCell::new(owned_sink));
        let schema = source.schema();
        let mut ops = Vec::new();
        let mut s = schema.clone();
        for stage in &stages {
            let op = stage.build_on_worker(&s, index, peers)?;
            s = op.output_schema();
            ops.push(op);
        }
        let lanes = source.lanes().max(1);
        let mut inputs: Vec<Option<InputHandle<u64, CapacityContainerBuilder<Vec<Frames>>>>> = (0..lanes).map(|_| Some(InputHandle::new())).collect();
        let probe = ProbeHandle::new();
        worker.dataflow::<u64, _, _>(|scope| {
            let streams: Vec<FrameStream> = inputs.iter_mut().flatten().map(|input| input.to_stream(scope)).collect();
            let mut stream = scope.concatenate(streams);
            for op in ops {
                stream = stream.apply_op(op, errors.clone());
            }
            stream.probe_with(&probe).sink_episodes(sink_cell.clone(), output_schema.clone(), errors.clone());
        });
        let mut feed = || -> Result<()> {
            for item in source.items(index, peers)? {
                if errors.borrow().is_some() {
                    break;
                }
                let (lane, item) = match item? {
                    SourceItem::Frames(frames) => (0, LaneItem::Frames(frames)),
                    SourceItem::EndEpisode(episode) => (0, LaneItem::EndEpisode(episode)),
                    SourceItem::Idle => {
                        worker.step();
                        continue;
                    }
                    SourceItem::Lane(lane, item) => (lane, item),
                };
                let input = inputs.get_mut(lane).ok_or_else(|| Error::Internal(format!("lane {lane} of a source with {lanes}")))?;
                let Some(open) = input.as_mut() else {
                    return Err(Error::Internal(format!("lane {lane} was closed")));
                };
                match item {
                    LaneItem::Frames(frames) => {
                        for (episode, run) in batch::split_by_episode(&frames)? {
                            let time = u64::try_from(episode)
                                .map_err(|_| Error::data(Location::default().column(EPISODE_INDEX).episode(episode), "negative episode index"))?;
                            if time < *open.time() {
                                return Err(Error::data(
                                    Location::default().column(EPISODE_INDEX).episode(episode),
                                    format!("episodes must arrive in increasing order; episode {} was already ended", time),
                                ));
                            }
                            open.advance_to(time);
                            for piece in split(&run, options.split, episode) {
                                open.send(Frames::new(piece));
                            }
                        }
                    }
                    LaneItem::EndEpisode(episode) => {
                        let next = episode as u64 + 1;
                        if next > *open.time() {
                            open.advance_to(next);
                        }
                        // One lane waits for the dataflow to catch up; several cannot, since the
                        // frontier also waits on the other lanes, whose items come through here.
                        if lanes == 1 {
                            let behind = next.saturating_sub(options.max_in_flight);
                            worker.step_while(|| probe.less_than(&behind));
                        } else {
                            worker.step();
                        }
                    }
                    LaneItem::Close => *input = None,
                }
            }
            Ok(())
        };
        let fed = feed();
        if fed.is_err() || errors.borrow().is_some() {
            source.cancel();
        }
        drop(inputs);
        while worker.step_or_park(Some(Duration::from_millis(1))) {}
        fed?;
        if let Some(e) = errors.borrow_mut().take() {
            return Err(e);
        }
        if let Some(owned) = sink_cell.borrow_mut().take() {
            *sink.lock().map_err(|_| Error::Internal("sink lock poisoned".into()))? = Some(owned);
        }
        Ok(())
    })?;
    for result in guards.join() {
        result.map_err(Error::Dataflow)??;
    }
    let owned = finished_sink.lock().map_err(|_| Error::Internal("sink lock poisoned".into()))?.take();
    match owned {
        Some(sink) => sink.finish(),
        None => Ok(()),
    }
}

/// The sink, without the episodes the source abandoned.
struct SkipAbandoned {
    inner: Box<dyn EpisodeSink>,
    source: Arc<dyn FrameSource>,
}

impl EpisodeSink for SkipAbandoned {
    fn frames(&mut self, frames: &RecordBatch) -> Result<()> {
        self.inner.frames(frames)
    }
    fn episode(&mut self, frames: RecordBatch) -> Result<()> {
        if self.source.abandoned(batch::episode_of(&frames)?) { Ok(()) } else { self.inner.episode(frames) }
    }
    fn finish(self: Box<Self>) -> Result<()> {
        self.inner.finish()
    }
}

/// Cuts one episode's frames as `split` says.
fn split(frames: &RecordBatch, split: Split, episode: i64) -> Vec<RecordBatch> {
    let n = frames.num_rows();
    match split {
        Split::Whole => vec![frames.clone()],
        Split::FrameByFrame => (0..n).map(|i| frames.slice(i, 1)).collect(),
        Split::Random { seed } => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (episode as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
            let mut pieces = Vec::new();
            let mut at = 0;
            while at < n {
                let len = rng.random_range(1..=(n - at));
                pieces.push(frames.slice(at, len));
                at += len;
            }
            pieces
        }
    }
}

/// A sink that keeps episodes in memory, for tests and for callers that consume results
/// directly.
pub struct CollectSink {
    episodes: Arc<Mutex<Vec<RecordBatch>>>,
}

impl CollectSink {
    /// The sink and the shared list it fills.
    pub fn new() -> (Self, Arc<Mutex<Vec<RecordBatch>>>) {
        let episodes = Arc::new(Mutex::new(Vec::new()));
        (Self { episodes: episodes.clone() }, episodes)
    }
}

impl EpisodeSink for CollectSink {
    fn episode(&mut self, frames: RecordBatch) -> Result<()> {
        self.episodes.lock().map_err(|_| Error::Internal("collect sink poisoned".into()))?.push(frames);
        Ok(())
    }
}

/// A source over a fixed list of episodes (worker 0 feeds them all).
pub struct EpisodesSource {
    schema: SchemaRef,
    episodes: Vec<RecordBatch>,
}

impl EpisodesSource {
    /// A source over `episodes` (one batch each, in order) of `schema`.
    pub fn new(schema: SchemaRef, episodes: Vec<RecordBatch>) -> Self {
        Self { schema, episodes }
    }
}

impl FrameSource for EpisodesSource {
    fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }
    fn items(&self, worker: usize, _peers: usize) -> Result<Box<dyn Iterator<Item = Result<SourceItem>> + '_>> {
        let mine = if worker == 0 { &self.episodes[..] } else { &[] };
        Ok(Box::new(mine.iter().flat_map(|b| {
            let end = batch::episode_of(b).map(SourceItem::EndEpisode);
            [Ok(SourceItem::Frames(b.clone())), end]
        })))
    }
}

/// The online source: frames pushed through an [`OnlineSender`] as they arrive.
pub struct OnlineSource {
    schema: SchemaRef,
    receiver: Mutex<Option<Receiver<SourceItem>>>,
}

/// The sending half of [`OnlineSource`]; dropping it ends the stream.
#[derive(Clone)]
pub struct OnlineSender {
    sender: Sender<SourceItem>,
}

impl OnlineSender {
    /// Sends frames (of the current episode).
    pub fn send_frames(&self, frames: RecordBatch) -> Result<()> {
        self.sender.send(SourceItem::Frames(frames)).map_err(|_| Error::Dataflow("online dataflow has stopped".into()))
    }
    /// Marks the end of an episode.
    pub fn end_episode(&self, episode: i64) -> Result<()> {
        self.sender.send(SourceItem::EndEpisode(episode)).map_err(|_| Error::Dataflow("online dataflow has stopped".into()))
    }
    /// Items waiting in the channel (at most its capacity).
    pub fn queued(&self) -> usize {
        self.sender.len()
    }
}

/// An online source of `schema` frames and its sender. The channel holds at most `capacity`
/// items (frame batches and episode ends); a sender finding it full waits, and the source
/// takes no more while [`RunOptions::max_in_flight`] episodes are in the dataflow, so a slow
/// stage stalls the sender instead of growing memory.
pub fn online(schema: SchemaRef, capacity: usize) -> (OnlineSender, OnlineSource) {
    let (sender, receiver) = crossbeam_channel::bounded(capacity.max(1));
    (OnlineSender { sender }, OnlineSource { schema, receiver: Mutex::new(Some(receiver)) })
}

impl FrameSource for OnlineSource {
    fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }
    fn items(&self, worker: usize, _peers: usize) -> Result<Box<dyn Iterator<Item = Result<SourceItem>> + '_>> {
        let receiver = if worker == 0 { self.receiver.lock().map_err(|_| Error::Internal("online source poisoned".into()))?.take() } else { None };
        let Some(receiver) = receiver else { return Ok(Box::new(std::iter::empty())) };
        Ok(Box::new(std::iter::from_fn(move || match receiver.recv_timeout(Duration::from_millis(1)) {
            Ok(item) => Some(Ok(item)),
            Err(RecvTimeoutError::Timeout) => Some(Ok(SourceItem::Idle)),
            Err(RecvTimeoutError::Disconnected) => None,
        })))
    }
}
