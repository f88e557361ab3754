//! The Wksp rule as a differential dataflow: events per episode maintained under insertions
//! and retractions of positive labels, so that adding or relabeling frames updates only the
//! episodes they touch.
//!
//! # Schema
//! In: a collection of positive labels `(episode, frame)`; relabeling a frame "no" retracts it.
//! Out: a collection of `(episode, events)`, the [`wksp_events`] of each episode that has
//! positives.

use std::cell::{Cell, RefCell};
use std::collections::{BTreeMap, BTreeSet};
use std::rc::Rc;

use differential_dataflow::VecCollection;
use differential_dataflow::input::Input;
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
        output.push((wksp_events(&present, &config), 1));
    })
}

/// A change of the output: an episode's events added (+1) or retracted (-1).
type EventsChange = ((i64, Vec<i64>), isize);

/// What [`update_events`] recomputed.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct EventsUpdate {
    /// The episodes the update recomputed (those whose positives changed).
    pub recomputed: BTreeSet<i64>,
    /// Of those, the episodes whose events changed, with their events after the update (empty
    /// for an episode left without positives); the others kept their events.
    pub changed: BTreeMap<i64, Vec<i64>>,
}

/// Loads the positive labels `positives` into [`wksp_events_incremental`], then applies
/// `changes` (`+1` a new positive frame, `-1` a retracted one) as one update, and returns what
/// that update recomputed: only the episodes it touches, whatever the number loaded.
pub fn update_events(positives: Vec<(i64, i64)>, changes: Vec<((i64, i64), isize)>, config: WkspEventsConfig) -> EventsUpdate {
    timely::execute_directly(move |worker| {
        let updated: Rc<RefCell<BTreeSet<i64>>> = Rc::default();
        let outputs: Rc<RefCell<Vec<EventsChange>>> = Rc::default();
        let loaded = Rc::new(Cell::new(false));
        let (mut input, probe) = worker.dataflow::<u64, _, _>(|scope| {
            let (input, collection) = scope.new_collection();
            let seen = outputs.clone();
            let (recompute_log, load_done) = (updated.clone(), loaded.clone());
            // Only the update's recomputations count, not the load's.
            let events = wksp_events_incremental(collection, config, move |e| {
                if load_done.get() {
                    recompute_log.borrow_mut().insert(e);
                }
            });
            let probe = events
                .inspect(move |((episode, events), time, diff): &((i64, Vec<i64>), u64, isize)| {
                    if *time >= 1 {
                        seen.borrow_mut().push(((*episode, events.clone()), *diff));
                    }
                })
                .probe()
                .0;
            (input, probe)
        });
        for key in positives {
            input.insert(key);
        }
        input.advance_to(1);
        input.flush();
        worker.step_while(|| probe.less_than(input.time()));
        loaded.set(true);
        for (key, diff) in changes {
            input.update(key, diff);
        }
        input.advance_to(2);
        input.flush();
        worker.step_while(|| probe.less_than(input.time()));
        // A changed episode's events: the output its update added (none: no positives left).
        let mut changed: BTreeMap<i64, Vec<i64>> = BTreeMap::new();
        for ((episode, frames), diff) in outputs.take() {
            let events = changed.entry(episode).or_default();
            if diff > 0 {
                *events = frames;
            }
        }
        // An episode left without positives is retracted without a call of the reduction.
        let mut recomputed = updated.take();
        recomputed.extend(changed.keys());
        EventsUpdate { recomputed, changed }
    })
}
