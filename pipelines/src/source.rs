//! A [`FrameSource`] over a dataset on disk: worker 0 reads its episodes in order; a dataset
//! with video cameras is read by every worker, each decoding its share of the episodes.

use std::collections::BTreeSet;

use arrow::datatypes::SchemaRef;
use wksp_operators::Result;
use wksp_operators::core::dataflow::{FrameSource, SourceItem};
use wksp_operators::dataset::Dataset;

/// Reads a dataset's episodes, leaving out those already written (when resuming).
pub struct DatasetSource {
    dataset: Dataset,
    skip: BTreeSet<i64>,
}

impl DatasetSource {
    /// A source over every episode of `dataset` not in `skip`.
    pub fn new(dataset: Dataset, skip: impl IntoIterator<Item = i64>) -> Self {
        Self { dataset, skip: skip.into_iter().collect() }
    }
}

impl FrameSource for DatasetSource {
    fn schema(&self) -> SchemaRef {
        self.dataset.schema().clone()
    }
    fn items(&self, worker: usize, peers: usize) -> Result<Box<dyn Iterator<Item = Result<SourceItem>> + '_>> {
        let skip = &self.skip;
        let wanted = self.dataset.episodes().iter().map(|e| e.episode_index).filter(|e| !skip.contains(e));
        // Video cameras decode in the reader: every worker reads the (small) data files and
        // decodes the episodes the dataflow routes to it (episode mod peers), so the split holds
        // whatever each process's resume state says. Frames stored in the data files are read
        // by worker 0 alone, once.
        let wanted: BTreeSet<i64> = if self.dataset.info().video_keys().is_empty() {
            if worker != 0 {
                return Ok(Box::new(std::iter::empty()));
            }
            wanted.collect()
        } else {
            wanted.filter(|e| e.rem_euclid(peers.max(1) as i64) == worker as i64).collect()
        };
        Ok(Box::new(self.dataset.read_episodes_where(move |e| wanted.contains(&e)).flat_map(|frames| {
            let (episode, frames) = match frames.and_then(|f| wksp_operators::core::batch::episode_of(&f).map(|e| (e, f))) {
                Ok(x) => x,
                Err(e) => return vec![Err(e)],
            };
            vec![Ok(SourceItem::Frames(frames)), Ok(SourceItem::EndEpisode(episode))]
        })))
    }
}
