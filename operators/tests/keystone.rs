//! The keystone: the same episodes fed whole, or in random batch splits, or frame by frame,
//! through the online channel source, on 1 and on 2 workers, give identical output episodes
//! to the in-process reference (`drive_episodes`, via `run_episodes`), for several seeds.

use std::sync::Arc;

use arrow::array::RecordBatch;
use wksp_operators::core::dataflow::{self, CollectSink, EpisodesSource, RunOptions, Split};
use wksp_operators::core::op::{StageRef, run_episodes};
use wksp_operators::stages::events::{KeyframeConfig, WkspEventsConfig};
use wksp_operators::stages::label::OracleLabelerConfig;
use wksp_operators::stages::salient::SalientSetsConfig;
use wksp_operators::tasks::Task;
use wksp_operators::tasks::point_goal::{PointGoal, PointGoalConfig};

fn demos(seed: u64, episodes: i64) -> (arrow::datatypes::SchemaRef, Vec<RecordBatch>) {
    let task = PointGoal::new(PointGoalConfig { horizon: 24, ..Default::default() }).unwrap();
    (task.schema(), (0..episodes).map(|e| task.demonstrate(seed, e).unwrap().frames).collect())
}

fn pipelines(seed: u64) -> Vec<Vec<StageRef>> {
    let noisy = OracleLabelerConfig { false_positive_rate: 0.15, false_negative_rate: 0.1, sample_rate: 2, seed, burst_frames: 1, ..Default::default() };
    vec![
        vec![Arc::new(noisy.clone())],
        vec![Arc::new(noisy.clone()), Arc::new(WkspEventsConfig::paper(3, 2))],
        vec![Arc::new(noisy.clone()), Arc::new(KeyframeConfig { ignore_before: 1, sample_rate: 2, cooldown: 4, max_events: 2 })],
        vec![Arc::new(noisy), Arc::new(WkspEventsConfig::paper(2, 3)), Arc::new(SalientSetsConfig { max_size: 3, tracking_interval: 3, ..Default::default() })],
    ]
}

fn reference(schema: &arrow::datatypes::SchemaRef, stages: &[StageRef], episodes: &[RecordBatch]) -> Vec<RecordBatch> {
    run_episodes(stages, schema, episodes.iter().cloned().map(Ok)).unwrap()
}

fn run_dataflow(workers: usize, schema: &arrow::datatypes::SchemaRef, stages: &[StageRef], episodes: &[RecordBatch], split: Split) -> Vec<RecordBatch> {
    let (sink, out) = CollectSink::new();
    let source = Arc::new(EpisodesSource::new(schema.clone(), episodes.to_vec()));
    dataflow::run(timely::Config::process(workers), source, stages.to_vec(), || Ok(Box::new(sink)), RunOptions { split, max_in_flight: 3 }).unwrap();

    out.lock().unwrap().clone()
}

fn run_online(workers: usize, schema: &arrow::datatypes::SchemaRef, stages: &[StageRef], episodes: &[RecordBatch], seed: u64) -> Vec<RecordBatch> {
    let (sender, source) = dataflow::online(schema.clone(), 16);
    let episodes = episodes.to_vec();
    let feeder = std::thread::spawn(move || {
        // Frames arrive in random-length pieces, as a robot streams them.
        let mut at = seed as usize % 5;
        for frames in &episodes {
            let mut row = 0;
            while row < frames.num_rows() {
                let len = (1 + at % 7).min(frames.num_rows() - row);
                sender.send_frames(frames.slice(row, len)).unwrap();
                row += len;
                at = (at * 31 + 17) % 1009;
            }
            sender.end_episode(wksp_operators::core::batch::episode_of(frames).unwrap()).unwrap();
        }
    });
    let (sink, out) = CollectSink::new();
    dataflow::run(timely::Config::process(workers), Arc::new(source), stages.to_vec(), || Ok(Box::new(sink)), RunOptions::default()).unwrap();
    feeder.join().unwrap();

    out.lock().unwrap().clone()
}

#[test]
fn whole_split_and_online_feeds_on_one_and_two_workers_agree() {
    for seed in [1u64, 7, 42] {
        let (schema, episodes) = demos(seed, 9);
        for stages in pipelines(seed) {
            let expected = reference(&schema, &stages, &episodes);
            assert_eq!(expected.len(), episodes.len());
            for workers in [1, 2] {
                for split in [Split::Whole, Split::Random { seed }, Split::FrameByFrame] {
                    let got = run_dataflow(workers, &schema, &stages, &episodes, split);
                    assert_eq!(got, expected, "seed {seed}, {} stages, {workers} workers, {split:?}", stages.len());
                }
                let got = run_online(workers, &schema, &stages, &episodes, seed);
                assert_eq!(got, expected, "online, seed {seed}, {} stages, {workers} workers", stages.len());
            }
        }
    }
}

#[test]
fn a_schema_error_stops_the_run_before_any_worker_starts() {
    // Event rules need labels: running one on raw demonstrations names the missing column.
    let (schema, episodes) = demos(3, 2);
    let stages: Vec<StageRef> = vec![Arc::new(WkspEventsConfig::default())];
    let (sink, _) = CollectSink::new();
    let err = dataflow::run(timely::Config::process(2), Arc::new(EpisodesSource::new(schema, episodes)), stages, || Ok(Box::new(sink)), RunOptions::default())
        .unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("label.event") && msg.contains("wksp label"), "{msg}");
}

/// A source whose worker 1 fails after its first episode.
struct FailingOnWorkerOne(arrow::datatypes::SchemaRef, Vec<RecordBatch>);

impl dataflow::FrameSource for FailingOnWorkerOne {
    fn schema(&self) -> arrow::datatypes::SchemaRef {
        self.0.clone()
    }
    fn items(&self, worker: usize, peers: usize) -> wksp_operators::Result<Box<dyn Iterator<Item = wksp_operators::Result<dataflow::SourceItem>> + '_>> {
        let mine: Vec<&RecordBatch> = self.1.iter().skip(worker).step_by(peers).collect();
        Ok(Box::new(mine.into_iter().enumerate().flat_map(move |(k, b)| {
            let episode = wksp_operators::core::batch::episode_of(b).unwrap();
            match (worker, k) {
                (1, 1) => vec![Err(wksp_operators::Error::Config(format!("episode {episode} failed")))],
                _ => vec![Ok(dataflow::SourceItem::Frames(b.clone())), Ok(dataflow::SourceItem::EndEpisode(episode))],
            }
        })))
    }
}

/// Counts the episodes it got and whether it was finished.
struct FinishFlag(Arc<std::sync::Mutex<(usize, bool)>>);

impl dataflow::EpisodeSink for FinishFlag {
    fn episode(&mut self, _: RecordBatch) -> wksp_operators::Result<()> {
        self.0.lock().unwrap().0 += 1;
        Ok(())
    }
    fn finish(self: Box<Self>) -> wksp_operators::Result<()> {
        self.0.lock().unwrap().1 = true;
        Ok(())
    }
}

#[test]
fn a_failure_on_another_worker_never_finishes_the_sink() {
    let (schema, episodes) = demos(3, 8);
    let state = Arc::new(std::sync::Mutex::new((0, false)));
    let sink = FinishFlag(state.clone());
    let err = dataflow::run(timely::Config::process(2), Arc::new(FailingOnWorkerOne(schema, episodes)), vec![], || Ok(Box::new(sink)), RunOptions::default())
        .unwrap_err();
    assert!(err.to_string().contains("episode 3 failed"), "{err}");
    let (written, finished) = *state.lock().unwrap();
    assert!(!finished, "the sink saw {written} of 8 episodes and must not be finished");
}

/// A sink that takes its time over each episode and counts them.
struct SlowSink(Arc<std::sync::atomic::AtomicUsize>);

impl dataflow::EpisodeSink for SlowSink {
    fn episode(&mut self, _frames: RecordBatch) -> wksp_operators::Result<()> {
        std::thread::sleep(std::time::Duration::from_millis(5));
        self.0.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Ok(())
    }
}

#[test]
fn a_slow_consumer_stalls_the_online_sender_instead_of_queueing_everything() {
    let (schema, episodes) = demos(5, 60);
    let (capacity, max_in_flight) = (4, 2);
    let (sender, source) = dataflow::online(schema.clone(), capacity);
    let written = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let counted = written.clone();
    let feeder = std::thread::spawn(move || {
        // Items (a batch or an episode's end) sent but not yet written, at their most.
        let (mut sent, mut most_ahead, mut most_queued) = (0usize, 0usize, 0usize);
        for frames in &episodes {
            sender.send_frames(frames.clone()).unwrap();
            sender.end_episode(wksp_operators::core::batch::episode_of(frames).unwrap()).unwrap();
            sent += 2;
            most_queued = most_queued.max(sender.queued());
            most_ahead = most_ahead.max(sent - 2 * counted.load(std::sync::atomic::Ordering::SeqCst));
        }
        (most_ahead, most_queued)
    });
    let stages: Vec<StageRef> = vec![Arc::new(OracleLabelerConfig::default())];
    let sink = SlowSink(written.clone());
    dataflow::run(timely::Config::thread(), Arc::new(source), stages, || Ok(Box::new(sink)), RunOptions { split: Split::Whole, max_in_flight }).unwrap();
    let (most_ahead, most_queued) = feeder.join().unwrap();
    assert_eq!(written.load(std::sync::atomic::Ordering::SeqCst), 60);
    assert!(most_queued <= capacity, "{most_queued} items queued in a channel of {capacity}");
    // The channel, the episodes in flight and the one the source holds: nothing more is ahead.
    let bound = capacity + 2 * (max_in_flight as usize + 2);
    assert!(most_ahead <= bound, "the sender ran {most_ahead} items ahead of the writer (bound {bound})");
}
