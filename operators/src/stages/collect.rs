//! Collection: a [`FrameSource`] that records a task's expert demonstrations, with episodes
//! spread over the workers (worker w records episodes e with e mod W = w).
//!
//! # Schema
//! Out: the task's demonstration schema ([`Task::schema`]), one batch per episode.
//!
//! # State
//! Counts expert successes, so collection can report the expert's success rate.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use arrow::datatypes::SchemaRef;

use crate::core::dataflow::{FrameSource, SourceItem};
use crate::core::error::Result;
use crate::tasks::Task;

/// Records `episodes` expert episodes of a task.
pub struct CollectSource {
    task: Arc<dyn Task>,
    episodes: usize,
    seed: u64,
    skip: BTreeSet<i64>,
    successes: AtomicUsize,
    recorded: AtomicUsize,
}

impl CollectSource {
    /// Episodes `0..episodes` of `task` under dataset seed `seed`.
    pub fn new(task: impl Task + 'static, episodes: usize, seed: u64) -> Self {
        Self::shared(Arc::new(task), episodes, seed)
    }
    /// As [`CollectSource::new`] for a shared task.
    pub fn shared(task: Arc<dyn Task>, episodes: usize, seed: u64) -> Self {
        Self { task, episodes, seed, skip: BTreeSet::new(), successes: AtomicUsize::new(0), recorded: AtomicUsize::new(0) }
    }
    /// Leaves out episodes already written (when resuming).
    pub fn skipping(mut self, done: impl IntoIterator<Item = i64>) -> Self {
        self.skip = done.into_iter().collect();
        self
    }
    /// (expert successes, episodes recorded) so far in this process.
    pub fn successes(&self) -> (usize, usize) {
        (self.successes.load(Ordering::Relaxed), self.recorded.load(Ordering::Relaxed))
    }
}

impl FrameSource for CollectSource {
    fn schema(&self) -> SchemaRef {
        self.task.schema()
    }
    fn items(&self, worker: usize, peers: usize) -> Result<Box<dyn Iterator<Item = Result<SourceItem>> + '_>> {
        let mine = (worker..self.episodes).step_by(peers.max(1)).map(|e| e as i64).filter(|e| !self.skip.contains(e));
        Ok(Box::new(mine.flat_map(move |episode| {
            let demo = self.task.demonstrate(self.seed, episode);
            if let Ok(d) = &demo {
                self.recorded.fetch_add(1, Ordering::Relaxed);
                self.successes.fetch_add(usize::from(d.success), Ordering::Relaxed);
            }
            [demo.map(|d| SourceItem::Frames(d.frames)), Ok(SourceItem::EndEpisode(episode))]
        })))
    }
}
