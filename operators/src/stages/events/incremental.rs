//! The Wksp rule as a differential dataflow: events per episode maintained under insertions
//! and retractions of positive labels, so that adding or relabeling frames updates only the
//! episodes they touch.
//!
//! # Schema
//! In: a collection of positive labels `(episode, frame)`; relabeling a frame "no" retracts it.
//! Out: a collection of `(episode, events)`, the [`wksp_events`] of each episode that has
//! positives.

use differential_dataflow::VecCollection;
use differential_dataflow::lattice::Lattice;
use timely::order::TotalOrder;
use timely::progress::Timestamp;

use super::wksp::{WkspEventsConfig, wksp_events};

/// Maintains the events of every episode; `on_recompute` is called with each episode whose
/// events are recomputed (for instrumentation; pass `|_| {}`).
pub fn wksp_events_incremental<'scope, T>(
    positives: VecCollection<'scope, T, (i64, i64)>,
    config: WkspEventsConfig,
    mut on_recompute: impl FnMut(i64) + 'static,
) -> VecCollection<'scope, T, (i64, Vec<i64>)>
where
    T: Timestamp + Lattice + TotalOrder,
{
    positives.reduce(move |episode: &i64, frames: &[(&i64, isize)], output: &mut Vec<(Vec<i64>, isize)>| {
        on_recompute(*episode);
        let present: Vec<i64> = frames.iter().filter(|(_, count)| *count > 0).map(|(f, _)| **f).collect();
        output.push((wksp_events(&present, config.min_event_separation_steps, config.max_events), 1));
    })
}
