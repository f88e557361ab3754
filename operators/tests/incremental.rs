//! The incremental Wksp rule (differential dataflow) against the batch rule, over seeded random
//! sequences of label insertions and retractions (with and without the vote over neighbours), on 1 and 2 workers; and a check that a change
//! recomputes only the episode it touches.

use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::rc::Rc;
use std::sync::{Arc, Mutex};

use differential_dataflow::input::Input;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use timely::dataflow::operators::capture::{Capture, Extract};
use wksp_operators::stages::events::WkspEventsConfig;
use wksp_operators::stages::events::incremental::wksp_events_incremental;
use wksp_operators::stages::events::wksp::wksp_events_of_answers;

/// `(episode, (frame, answer))` at a round, inserted (+1) or retracted (-1).
type Update = ((i64, (i64, bool)), u64, isize);

/// Rounds of random relabelings: each sets some frames' answer to "yes", "no" or unlabeled,
/// retracting the old answer and inserting the new one.
fn random_updates(seed: u64, rounds: u64) -> Vec<Update> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut present: BTreeMap<(i64, i64), bool> = BTreeMap::new();
    let mut updates = Vec::new();
    for round in 0..rounds {
        for _ in 0..rng.random_range(1..12) {
            let (episode, frame) = (rng.random_range(0..6), rng.random_range(0..60));
            let new: Option<bool> = [None, Some(false), Some(true)][rng.random_range(0..3)];
            if let Some(old) = present.remove(&(episode, frame)) {
                updates.push(((episode, (frame, old)), round, -1));
            }
            if let Some(answer) = new {
                present.insert((episode, frame), answer);
                updates.push(((episode, (frame, answer)), round, 1));
            }
        }
    }
    updates
}

/// Events per episode after each round, recomputed from scratch.
fn batch_rule(updates: &[Update], rounds: u64, config: &WkspEventsConfig) -> Vec<BTreeMap<i64, Vec<i64>>> {
    (0..rounds)
        .map(|round| {
            let mut count: BTreeMap<(i64, (i64, bool)), isize> = BTreeMap::new();
            for &(key, _, d) in updates.iter().filter(|u| u.1 <= round) {
                *count.entry(key).or_default() += d;
            }
            let mut by_episode: BTreeMap<i64, Vec<(i64, bool)>> = BTreeMap::new();
            for ((e, answer), c) in count {
                if c > 0 {
                    by_episode.entry(e).or_default().push(answer);
                }
            }
            by_episode.into_iter().map(|(e, answers)| (e, wksp_events_of_answers(&answers, config))).collect()
        })
        .collect()
}

/// Events per episode after each round, from the differential dataflow's output changes.
fn differential_rule(updates: Vec<Update>, rounds: u64, config: WkspEventsConfig, workers: usize) -> Vec<BTreeMap<i64, Vec<i64>>> {
    let (send, recv) = std::sync::mpsc::channel();
    let send = Arc::new(Mutex::new(send));
    timely::execute(timely::Config::process(workers), move |worker| {
        let send = send.lock().unwrap().clone();
        let mut input = worker.dataflow::<u64, _, _>(|scope| {
            let (input, positives) = scope.new_collection();
            wksp_events_incremental(positives, config, |_| {}).inner.capture_into(send);
            input
        });
        if worker.index() == 0 {
            for round in 0..rounds {
                for &(key, _, diff) in updates.iter().filter(|u| u.1 == round) {
                    input.update(key, diff);
                }
                input.advance_to(round + 1);
            }
        }
    })
    .unwrap();
    let changes: Vec<((i64, Vec<i64>), u64, isize)> = recv.extract().into_iter().flat_map(|(_, v)| v).collect();
    (0..rounds)
        .map(|round| {
            let mut acc: BTreeMap<(i64, Vec<i64>), isize> = BTreeMap::new();
            for (kv, _, d) in changes.iter().filter(|c| c.1 <= round) {
                *acc.entry(kv.clone()).or_default() += d;
            }
            acc.into_iter()
                .filter(|(_, c)| *c != 0)
                .map(|((e, ev), c)| {
                    assert_eq!(c, 1, "episode {e} has events with multiplicity {c}");
                    (e, ev)
                })
                .collect()
        })
        .collect()
}

#[test]
fn incremental_equals_batch_on_random_relabelings() {
    let paper = WkspEventsConfig::paper(4, 3);
    // The vote reads negative answers: an answer changed from "no" to unlabeled can move events.
    for config in [paper, WkspEventsConfig { vote_radius: 1, min_segment_positives: 2, ..paper }] {
        for seed in 0..4 {
            let rounds = 15;
            let updates = random_updates(seed, rounds);
            let expected = batch_rule(&updates, rounds, &config);
            for workers in [1, 2] {
                let got = differential_rule(updates.clone(), rounds, config, workers);
                assert_eq!(got, expected, "{config:?}, seed {seed}, {workers} workers");
            }
        }
    }
}

#[test]
fn relabeling_one_frame_recomputes_only_its_episode() {
    let recomputed: Vec<(u64, i64)> = timely::execute_directly(|worker| {
        let log: Rc<RefCell<Vec<(u64, i64)>>> = Rc::default();
        let round = Rc::new(RefCell::new(0u64));
        let (mut input, probe) = worker.dataflow::<u64, _, _>(|scope| {
            let (input, positives) = scope.new_collection();
            let (r, log) = (round.clone(), log.clone());
            let out = wksp_events_incremental(positives, WkspEventsConfig::default(), move |e| log.borrow_mut().push((*r.borrow(), e)));
            (input, out.probe().0)
        });
        for episode in 0..5 {
            input.update((episode, (10, true)), 1);
            input.update((episode, (11, true)), 1);
        }
        input.advance_to(1);
        input.flush();
        worker.step_while(|| probe.less_than(input.time()));
        *round.borrow_mut() = 1;
        input.update((3, (40, true)), 1); // a new positive frame in episode 3
        input.advance_to(2);
        input.flush();
        worker.step_while(|| probe.less_than(input.time()));
        log.take()
    });
    let later: BTreeSet<i64> = recomputed.iter().filter(|(r, _)| *r == 1).map(|(_, e)| *e).collect();
    assert_eq!(later, BTreeSet::from([3]));
    let first: BTreeSet<i64> = recomputed.iter().filter(|(r, _)| *r == 0).map(|(_, e)| *e).collect();
    assert_eq!(first, (0..5).collect());
}
