//! `relabel`: corrected answers recompute only the episodes they change, and the dataset equals
//! the batch pipeline run over the corrected labels, file for file.

use std::path::Path;

use arrow::array::{Array, AsArray};
use wksp_operators::dataset::Dataset;
use wksp_operators::stages::events::WkspEventsConfig;
use wksp_operators::stages::label::OracleLabelerConfig;
use wksp_operators::stages::salient::SalientSetsConfig;
use wksp_operators::tasks::point_goal::PointGoalConfig;
use wksp_pipelines::relabel::{Correction, relabel};
use wksp_pipelines::{CollectConfig, EventsConfig, LabelConfig, Pipeline, StageConfig, TaskConfig};

const EPISODES: usize = 24;

fn collect() -> Pipeline {
    collect_of(EPISODES)
}

fn collect_of(episodes: usize) -> Pipeline {
    let task = TaskConfig::PointGoal(PointGoalConfig { horizon: 24, ..Default::default() });
    Pipeline::collect(CollectConfig { task, episodes, seed: 5 }).stage_config(&StageConfig::Label(LabelConfig::Oracle(OracleLabelerConfig {
        false_positive_rate: 0.1,
        false_negative_rate: 0.1,
        ..Default::default()
    })))
}

fn later(p: Pipeline) -> Pipeline {
    later_with(p, WkspEventsConfig::paper(4, 1))
}

fn later_with(p: Pipeline, rule: WkspEventsConfig) -> Pipeline {
    p.stage_config(&StageConfig::Events(EventsConfig::Wksp(rule))).stage_config(&StageConfig::Salient(SalientSetsConfig {
        max_size: 4,
        tracking_interval: 4,
        ..Default::default()
    }))
}

/// The answer each frame of `episode` holds.
fn answers(dir: &Path, episode: i64) -> Vec<Option<bool>> {
    let frames = Dataset::open(dir).unwrap().read_episodes_where(|e| e == episode).next().unwrap().unwrap();
    let labels = frames.column_by_name("label.event").unwrap().as_boolean().clone();
    (0..labels.len()).map(|r| labels.is_valid(r).then(|| labels.value(r))).collect()
}

fn data_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let info = Dataset::open(dir).unwrap().info().clone();
    let mut files: Vec<String> = info.wksp_data_sha256.unwrap().keys().cloned().collect();
    files.sort();
    files.into_iter().map(|f| (f.clone(), std::fs::read(dir.join(&f)).unwrap())).collect()
}

/// Every episode of `a` equals `b`'s, column by column (named where one differs).
fn assert_same_rows(a: &Path, b: &Path) {
    let (a, b) = (Dataset::open(a).unwrap(), Dataset::open(b).unwrap());
    for (x, y) in a.read_episodes().zip(b.read_episodes()) {
        let (x, y) = (x.unwrap(), y.unwrap());
        let episode = wksp_operators::core::batch::episode_of(&x).unwrap();
        for field in x.schema().fields() {
            let (cx, cy) = (x.column_by_name(field.name()).unwrap(), y.column_by_name(field.name()).unwrap());
            assert_eq!(cx.to_data(), cy.to_data(), "episode {episode}, column {}", field.name());
        }
    }
    assert_eq!(a.episodes().len(), b.episodes().len());
}

#[test]
fn a_relabel_recomputes_the_corrected_episodes_only_and_equals_the_batch_run_over_the_corrected_labels() {
    // The paper's rule, and the vote over neighbours, whose differential input holds the "no"
    // answers too (relabel checks the dataflow's events against the stage's).
    for rule in [WkspEventsConfig::paper(4, 1), WkspEventsConfig { vote_radius: 1, ..WkspEventsConfig::paper(4, 1) }] {
        relabel_equals_the_batch_run(rule);
    }
}

fn relabel_equals_the_batch_run(rule: WkspEventsConfig) {
    let dir = tempfile::tempdir().unwrap();
    let (full, labels) = (dir.path().join("events"), dir.path().join("labels"));
    later_with(collect(), rule).write(&full).run(1).unwrap();
    collect().write(&labels).run(1).unwrap();
    // Flip one frame's answer in three episodes, and repeat one correction verbatim.
    let corrections: Vec<Correction> = [(3, 5), (7, 0), (12, 17), (3, 5)]
        .into_iter()
        .map(|(episode, frame)| Correction { episode, frame, answer: answers(&full, episode)[frame as usize] != Some(true) })
        .collect();

    let summary = relabel(&full, &corrections, "corrections.csv").unwrap();
    assert_eq!(summary.corrections, 3);
    assert_eq!(summary.changed_frames, 3);
    assert_eq!(summary.recomputed, [3, 7, 12], "the differential rule recomputes the corrected episodes only");
    assert_eq!(summary.rewritten, [3, 7, 12]);
    assert_eq!(summary.stages, ["events", "salient"]);
    for c in &corrections {
        assert_eq!(answers(&full, c.episode)[c.frame as usize], Some(c.answer));
    }
    let info = Dataset::open(&full).unwrap().info().clone();
    let record = info.wksp_stages.last().unwrap();
    assert_eq!(record.stage, "relabel");
    assert_eq!(record.config["corrections"].as_array().unwrap().len(), 3, "the provenance keeps the corrections");

    // The batch path: the labels corrected first (a relabel with no later stage), then the
    // pipeline's later stages over every episode.
    let plain = relabel(&labels, &corrections, "corrections.csv").unwrap();
    assert!(plain.stages.is_empty());
    let batch = dir.path().join("batch");
    later_with(Pipeline::from_dataset(&labels), rule).write(&batch).run(2).unwrap();
    assert_same_rows(&full, &batch);
    assert!(data_files(&full) == data_files(&batch), "the relabeled dataset's files are the batch run's");
    assert_eq!(Dataset::open(&full).unwrap().stats().unwrap(), Dataset::open(&batch).unwrap().stats().unwrap());

    // Relabeling again with the same answers changes nothing.
    let again = relabel(&full, &corrections, "corrections.csv").unwrap();
    assert!(again.info.is_none() && again.changed_frames == 0 && again.recomputed.is_empty());
}

#[test]
fn an_output_grows_after_a_relabel_keeping_its_corrections_and_equals_the_whole_run_relabeled() {
    let dir = tempfile::tempdir().unwrap();
    let (grown, whole) = (dir.path().join("grown"), dir.path().join("whole"));
    // 48 episodes of 24 frames, then 64: the last data file has a complete row group to copy.
    later(collect_of(48)).write(&grown).run(1).unwrap();
    let corrections: Vec<Correction> = [(3, 5), (40, 2)]
        .into_iter()
        .map(|(episode, frame)| Correction { episode, frame, answer: answers(&grown, episode)[frame as usize] != Some(true) })
        .collect();
    relabel(&grown, &corrections, "fixes.csv").unwrap();

    let summary = later(collect_of(64)).write(&grown).append().run(2).unwrap();
    assert_eq!(summary.grown_from, Some(48));
    for c in &corrections {
        assert_eq!(answers(&grown, c.episode)[c.frame as usize], Some(c.answer), "episode {} keeps its correction", c.episode);
    }
    let stages: Vec<String> = Dataset::open(&grown).unwrap().info().wksp_stages.iter().map(|s| s.stage.clone()).collect();
    assert_eq!(stages, ["collect", "label", "events", "salient", "relabel"], "the corrections stay in the provenance");

    later(collect_of(64)).write(&whole).run(1).unwrap();
    relabel(&whole, &corrections, "fixes.csv").unwrap();
    assert_same_rows(&grown, &whole);
    assert!(data_files(&grown) == data_files(&whole), "growing a relabeled output gives the files of the whole run relabeled");

    // The grown output is up to date with its pipeline, with or without --append.
    assert!(later(collect_of(64)).write(&grown).append().run(1).unwrap().up_to_date);
    assert!(later(collect_of(64)).write(&grown).run(1).unwrap().up_to_date);
}

#[test]
fn an_output_corrected_in_labels_its_input_holds_still_grows_with_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let (labels, grown, whole) = (dir.path().join("labels"), dir.path().join("grown"), dir.path().join("whole"));
    // The labels come from the input here: the relabeled output differs from it in label.event.
    collect_of(16).write(&labels).run(1).unwrap();
    later(Pipeline::from_dataset(&labels)).write(&grown).run(1).unwrap();
    let corrections = vec![Correction { episode: 5, frame: 3, answer: answers(&grown, 5)[3] != Some(true) }];
    relabel(&grown, &corrections, "fixes.csv").unwrap();
    collect_of(24).write(&labels).append().run(1).unwrap();
    let summary = later(Pipeline::from_dataset(&labels)).write(&grown).append().run(1).unwrap();
    assert_eq!(summary.grown_from, Some(16));
    assert_eq!(answers(&grown, 5)[3], Some(corrections[0].answer));
    later(Pipeline::from_dataset(&labels)).write(&whole).run(1).unwrap();
    relabel(&whole, &corrections, "fixes.csv").unwrap();
    assert!(data_files(&grown) == data_files(&whole), "the grown output's files are the whole run's, relabeled");
}

#[test]
fn corrections_that_do_not_fit_are_refused_by_episode_and_frame() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("events");
    later(collect()).write(&full).run(1).unwrap();
    let before = data_files(&full);
    let refuse = |c: &[Correction]| relabel(&full, c, "fixes.csv").unwrap_err().to_string();
    let err = refuse(&[Correction { episode: 99, frame: 0, answer: true }]);
    assert!(err.contains("fixes.csv") && err.contains("episode 99") && err.contains("no such episode"), "{err}");
    let err = refuse(&[Correction { episode: 2, frame: 24, answer: true }]);
    assert!(err.contains("episode 2") && err.contains("frame 24") && err.contains("has 24 frames"), "{err}");
    let err = refuse(&[Correction { episode: 2, frame: 3, answer: true }, Correction { episode: 2, frame: 3, answer: false }]);
    assert!(err.contains("frame 3") && err.contains("twice"), "{err}");
    assert_eq!(data_files(&full), before, "a refused relabel writes nothing");

    let demos = dir.path().join("demos");
    let task = TaskConfig::PointGoal(PointGoalConfig { horizon: 24, ..Default::default() });
    Pipeline::collect(CollectConfig { task, episodes: 2, seed: 5 }).write(&demos).run(1).unwrap();
    let err = relabel(&demos, &[Correction { episode: 0, frame: 0, answer: true }], "fixes.csv").unwrap_err().to_string();
    assert!(err.contains("label.event"), "{err}");
}

#[test]
fn corrections_read_from_csv_and_parquet_alike_and_bad_rows_are_named() {
    use wksp_pipelines::relabel::read_corrections;
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("fixes.csv");
    std::fs::write(&csv, "frame_index,episode_index,answer\n5,3,yes\n0, 7 ,No\n").unwrap();
    let expected = vec![Correction { episode: 3, frame: 5, answer: true }, Correction { episode: 7, frame: 0, answer: false }];
    assert_eq!(read_corrections(&csv).unwrap(), expected);
    let parquet = dir.path().join("fixes.parquet");
    let batch = arrow::array::RecordBatch::try_from_iter([
        ("episode_index", std::sync::Arc::new(arrow::array::Int32Array::from(vec![3, 7])) as _),
        ("frame_index", std::sync::Arc::new(arrow::array::Int64Array::from(vec![5, 0])) as _),
        ("answer", std::sync::Arc::new(arrow::array::StringArray::from(vec!["yes", "no"])) as _),
    ])
    .unwrap();
    wksp_operators::dataset::writer::write_parquet(&parquet, &batch).unwrap();
    assert_eq!(read_corrections(&parquet).unwrap(), expected);

    std::fs::write(&csv, "episode_index,frame_index,answer\n3,5,maybe\n").unwrap();
    let err = read_corrections(&csv).unwrap_err().to_string();
    assert!(err.contains("line 2") && err.contains("maybe") && err.contains("episode 3"), "{err}");
    std::fs::write(&csv, "episode,frame_index,answer\n3,5,yes\n").unwrap();
    let err = read_corrections(&csv).unwrap_err().to_string();
    assert!(err.contains("episode_index") && err.contains("header"), "{err}");
}
