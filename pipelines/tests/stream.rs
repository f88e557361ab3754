//! The stream source: episodes sent over TCP by several senders give the offline run's files;
//! a stream that does not fit or breaks off is named and never reaches the output.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::RecordBatch;
use wksp_operators::dataset::{Dataset, WriterOptions};
use wksp_operators::stages::events::WkspEventsConfig;
use wksp_operators::stages::label::OracleLabelerConfig;
use wksp_operators::tasks::point_goal::PointGoalConfig;
use wksp_pipelines::config::StreamConfig;
use wksp_pipelines::stream::send_episodes;
use wksp_pipelines::{CollectConfig, EventsConfig, LabelConfig, PipelineConfig, RunSummary, SourceConfig, StageConfig, TaskConfig, run_pipeline};

fn task() -> TaskConfig {
    TaskConfig::PointGoal(PointGoalConfig { horizon: 16, ..Default::default() })
}

fn stages() -> Vec<StageConfig> {
    vec![
        StageConfig::Label(LabelConfig::Oracle(OracleLabelerConfig { false_positive_rate: 0.1, false_negative_rate: 0.1, ..Default::default() })),
        StageConfig::Events(EventsConfig::Wksp(WkspEventsConfig::paper(4, 1))),
    ]
}

/// A loopback address nothing listens on now.
fn free_address() -> String {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    listener.local_addr().unwrap().to_string()
}

fn run(config: &PipelineConfig, workers: usize) -> wksp_operators::Result<RunSummary> {
    let timely = if workers > 1 { timely::Config::process(workers) } else { timely::Config::thread() };
    run_pipeline(config, timely, WriterOptions::default(), None)
}

/// A streaming run on its own thread, listening at `address` for `senders`.
fn streaming(address: &str, senders: usize, output: PathBuf, workers: usize) -> std::thread::JoinHandle<wksp_operators::Result<RunSummary>> {
    let config = PipelineConfig {
        source: SourceConfig::Stream(StreamConfig { task: task(), listen: address.to_string(), senders, lane_window: wksp_pipelines::stream::LANE_WINDOW }),
        stages: stages(),
        output,
        append: false,
    };
    std::thread::spawn(move || run(&config, workers))
}

fn expert_episodes(episodes: impl Iterator<Item = usize>) -> Vec<wksp_operators::Result<RecordBatch>> {
    let task = task().build().unwrap();
    episodes.map(|e| task.demonstrate(2, e as i64).map(|d| d.frames)).collect()
}

fn data_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let info = Dataset::open(dir).unwrap().info().clone();
    let mut files: Vec<String> = info.wksp_data_sha256.unwrap().keys().cloned().collect();
    files.sort();
    files.into_iter().map(|f| (f.clone(), std::fs::read(dir.join(&f)).unwrap())).collect()
}

#[test]
fn two_senders_on_loopback_give_the_offline_runs_files_on_one_and_two_workers() {
    let dir = tempfile::tempdir().unwrap();
    let offline = dir.path().join("offline");
    let collect = PipelineConfig {
        source: SourceConfig::Collect(CollectConfig { task: task(), episodes: 200, seed: 2 }),
        stages: stages(),
        output: offline.clone(),
        append: false,
    };
    run(&collect, 1).unwrap();
    let schema = task().build().unwrap().schema();
    for workers in [1, 2] {
        let address = free_address();
        let output = dir.path().join(format!("streamed-{workers}"));
        let run = streaming(&address, 2, output.clone(), workers);
        let senders: Vec<_> = (0..2)
            .map(|k| {
                let (address, schema) = (address.clone(), schema.clone());
                std::thread::spawn(move || send_episodes(&address, &schema, expert_episodes((k..200).step_by(2))).unwrap())
            })
            .collect();
        for s in senders {
            assert_eq!(s.join().unwrap(), 100);
        }
        let summary = run.join().unwrap().unwrap();
        assert_eq!(summary.info.unwrap().total_episodes, 200);
        assert_eq!(data_files(&output), data_files(&offline), "{workers} workers: the streamed output is the offline run's, file for file");
    }
}

#[test]
fn a_stream_that_does_not_fit_or_breaks_off_is_named_and_never_reaches_the_output() {
    let dir = tempfile::tempdir().unwrap();
    let output = dir.path().join("streamed");
    let address = free_address();
    let run = streaming(&address, 3, output.clone(), 1);
    let schema = task().build().unwrap().schema();
    // A whole sender: episodes 0, 1, 2.
    send_episodes(&address, &schema, expert_episodes(0..3)).unwrap();
    // A sender of another schema.
    let other = Arc::new(arrow::datatypes::Schema::new(vec![arrow::datatypes::Field::new("episode_index", arrow::datatypes::DataType::Int64, false)]));
    let batch = RecordBatch::try_new(other.clone(), vec![Arc::new(arrow::array::Int64Array::from(vec![7]))]).unwrap();
    send_episodes(&address, &other, [Ok(batch)]).unwrap();
    // A sender that dies inside episode 4, after its episode 3 is whole.
    let mut bytes = Vec::new();
    {
        let mut writer = arrow::ipc::writer::StreamWriter::try_new(&mut bytes, &schema).unwrap();
        let mut episodes = expert_episodes(3..5).into_iter();
        writer.write(&episodes.next().unwrap().unwrap()).unwrap();
        let fourth = episodes.next().unwrap().unwrap();
        writer.write(&fourth.slice(0, 5)).unwrap();
        writer.flush().unwrap(); // no end-of-stream marker: the sender died
    }
    let mut socket = std::net::TcpStream::connect(&address).unwrap();
    std::io::Write::write_all(&mut socket, &bytes).unwrap();
    drop(socket);

    let summary = run.join().unwrap().unwrap();
    let dataset = Dataset::open(&output).unwrap();
    let episodes: Vec<i64> = dataset.episodes().iter().map(|e| e.episode_index).collect();
    assert_eq!(episodes, [0, 1, 2, 3], "the broken episode 4 never reaches the output");
    assert!(dataset.episodes().iter().all(|e| e.length == 16));
    assert_eq!(summary.info.unwrap().total_episodes, 4);
    let failures = summary.failures.join("\n");
    assert_eq!(summary.failures.len(), 2, "{failures}");
    assert!(failures.contains("sender 127.0.0.1:") && failures.contains("its schema has no column"), "{failures}");
    assert!(failures.contains("episode 4: the stream broke off") && failures.contains("dropped"), "{failures}");
}

/// What reached the sink: the farthest episode whose frames arrived ahead of the next episode
/// to complete, at worst.
#[derive(Default)]
struct Lead {
    completed: i64,
    farthest: i64,
    worst: i64,
}

struct LeadSink(Arc<std::sync::Mutex<Lead>>);

impl wksp_operators::core::dataflow::EpisodeSink for LeadSink {
    fn frames(&mut self, frames: &RecordBatch) -> wksp_operators::Result<()> {
        let mut lead = self.0.lock().unwrap();
        lead.farthest = lead.farthest.max(wksp_operators::core::batch::episode_of(frames)?);
        lead.worst = lead.worst.max(lead.farthest - lead.completed);
        Ok(())
    }
    fn episode(&mut self, frames: RecordBatch) -> wksp_operators::Result<()> {
        let mut lead = self.0.lock().unwrap();
        assert_eq!(wksp_operators::core::batch::episode_of(&frames)?, lead.completed, "episodes in order");
        lead.completed += 1;
        Ok(())
    }
}

#[test]
fn a_fast_sender_is_held_within_the_window_of_a_slow_one() {
    use wksp_operators::core::dataflow::{RunOptions, run as run_dataflow};
    use wksp_pipelines::stream::StreamSource;
    let schema = task().build().unwrap().schema();
    // (window, workers): a window of 2 of each sender's episodes, and 0 (no gate) for contrast.
    for (window, workers) in [(2, 1), (2, 2), (0, 1)] {
        let source = StreamSource::bind("127.0.0.1:0", schema.clone(), 2).unwrap().lane_window(window);
        let address = source.address().to_string();
        // Sender 1 connects first, and after sender 0 has connected makes each odd episode in
        // 20 ms; sender 0 has its even episodes at once. (A sender not connected yet is not
        // waited for.)
        let senders: Vec<_> = (0..2)
            .map(|k| {
                let (address, schema) = (address.clone(), schema.clone());
                std::thread::spawn(move || {
                    if k == 0 {
                        std::thread::sleep(std::time::Duration::from_millis(100));
                    }
                    let episodes = expert_episodes((k..60).step_by(2)).into_iter().enumerate().map(move |(i, episode)| {
                        if k == 1 {
                            std::thread::sleep(std::time::Duration::from_millis(if i == 0 { 500 } else { 20 }));
                        }
                        episode
                    });
                    send_episodes(&address, &schema, episodes).unwrap()
                })
            })
            .collect();
        let lead = Arc::new(std::sync::Mutex::new(Lead::default()));
        let sink = LeadSink(lead.clone());
        let timely = if workers > 1 { timely::Config::process(workers) } else { timely::Config::thread() };
        run_dataflow(timely, Arc::new(source), Vec::new(), move || Ok(Box::new(sink)), RunOptions::default()).unwrap();
        for s in senders {
            assert_eq!(s.join().unwrap(), 30);
        }
        let lead = lead.lock().unwrap();
        assert_eq!(lead.completed, 60);
        // Two senders interleave their episodes: a window of 2 of a sender's own is 4 indices.
        // Ungated, sender 0's 30 episodes all arrive while sender 1 is at its first few.
        let at = format!("{workers} workers, window {window}: frames {} episodes ahead of the next to complete", lead.worst);
        match window {
            0 => assert!(lead.worst > 20, "{at}"),
            _ => assert!(lead.worst <= 2 * window as i64 * 2 + 2, "{at}"),
        }
    }
}
