//! A [`FrameSource`] over a dataset on disk: worker 0 reads its episodes in order.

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
    fn items(&self, worker: usize, _peers: usize) -> Result<Box<dyn Iterator<Item = Result<SourceItem>> + '_>> {
        if worker != 0 {
            return Ok(Box::new(std::iter::empty()));
        }
        let skip = &self.skip;
        let wanted = self.dataset.episodes().iter().map(|e| e.episode_index).filter(|e| !skip.contains(e)).collect::<BTreeSet<_>>();
        Ok(Box::new(self.dataset.read_episodes().flat_map(move |frames| {
            let frames = match frames.and_then(|f| wksp_operators::core::batch::episode_of(&f).map(|e| (e, f))) {
                Ok(x) => x,
                Err(e) => return vec![Err(e)],
            };
            let (episode, frames) = frames;
            if !wanted.contains(&episode) {
                return Vec::new();
            }
            vec![Ok(SourceItem::Frames(frames)), Ok(SourceItem::EndEpisode(episode))]
        })))
    }
}
