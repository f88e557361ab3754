//! The Wksp rule as a differential dataflow: events per episode maintained under insertions
//! and retractions of labels, so that adding or relabeling frames updates only the episodes
//! they touch.
//!
//! # Schema
//! In: a collection of labeled answers `(episode, (frame, answer))`, one per labeled frame;
//! relabeling a frame retracts its old answer and inserts the new one. The negative answers are
//! kept because the rule's vote over neighbours reads them.
//! Out: a collection of `(episode, events)`, the [`wksp_events_of_answers`] of each episode that
//! has labels.

use std::cell::{Cell, RefCell};
use std::collections::{BTreeMap, BTreeSet};
use std::rc::Rc;

use differential_dataflow::VecCollection;
use differential_dataflow::input::Input;
use differential_dataflow::lattice::Lattice;
use timely::order::TotalOrder;
use timely::progress::Timestamp;

use super::wksp::{WkspEventsConfig, wksp_events_of_answers};

/// Maintains the events of every episode; `on_recompute` is called with each episode whose
/// events are recomputed (for instrumentation; pass `|_| {}`).
pub fn wksp_events_incremental<'scope, T>(
    answers: VecCollection<'scope, T, (i64, (i64, bool))>,
    config: WkspEventsConfig,
    mut on_recompute: impl FnMut(i64) + 'static,
) -> VecCollection<'scope, T, (i64, Vec<i64>)>
where
    T: Timestamp + Lattice + TotalOrder,
{
    answers.reduce(move |episode: &i64, frames: &[(&(i64, bool), isize)], output: &mut Vec<(Vec<i64>, isize)>| {
        on_recompute(*episode);
        let present: Vec<(i64, bool)> = frames.iter().filter(|(_, count)| *count > 0).map(|(answer, _)| **answer).collect();
        output.push((wksp_events_of_answers(&present, &config), 1));
    })
}

/// A change of the output: an episode's events added (+1) or retracted (-1).
type EventsChange = ((i64, Vec<i64>), isize);

/// What [`update_events`] recomputed.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct EventsUpdate {
    /// The episodes the update recomputed (those whose labels changed).
    pub recomputed: BTreeSet<i64>,
    /// Of those, the episodes whose events changed, with their events after the update (empty
    /// for an episode left without labels); the others kept their events.
    pub changed: BTreeMap<i64, Vec<i64>>,
}

/// A labeled answer: `(episode, (frame, answer))`.
pub type Answer = (i64, (i64, bool));

/// Loads the labeled answers `answers` into [`wksp_events_incremental`], then applies `changes`
/// (`+1` a new answer, `-1` a retracted one; a relabel is both) as one update, and returns what
/// that update recomputed: only the episodes it touches, whatever the number loaded.
pub fn update_events(answers: Vec<Answer>, changes: Vec<(Answer, isize)>, config: WkspEventsConfig) -> EventsUpdate {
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
        for key in answers {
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
        // A changed episode's events: the output its update added (none: no labels left).
        let mut changed: BTreeMap<i64, Vec<i64>> = BTreeMap::new();
        for ((episode, frames), diff) in outputs.take() {
            let events = changed.entry(episode).or_default();
            if diff > 0 {
                *events = frames;
            }
        }
        // An episode left without labels is retracted without a call of the reduction.
        let mut recomputed = updated.take();
        recomputed.extend(changed.keys());
        EventsUpdate { recomputed, changed }
    })
}
