//! The dataset format: round trip, file rotation, atomic finish, resume after a killed writer,
//! and a clear one-line error for each kind of bad input.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, Float32Array, RecordBatch};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use wksp_operators::dataset::writer::DatasetMeta;
use wksp_operators::dataset::{Dataset, DatasetWriter, INFO_PATH, StageRecord, WriterOptions};
use wksp_operators::tasks::Task;
use wksp_operators::tasks::point_goal::{PointGoal, PointGoalConfig, f32_rows};

fn task() -> PointGoal {
    PointGoal::new(PointGoalConfig { horizon: 16, ..Default::default() }).unwrap()
}

fn meta(fingerprint: &str) -> DatasetMeta {
    let t = task();
    DatasetMeta {
        fps: t.fps(),
        robot_type: None,
        tasks: vec![t.description()],
        names: t.names(),
        stages: vec![StageRecord { stage: "collect".into(), config: serde_json::json!({}), fingerprint: fingerprint.into() }],
    }
}

/// Small files: a new data file after every episode or two.
fn small_files() -> WriterOptions {
    WriterOptions { data_file_bytes: 1000, chunks_size: 3, ..WriterOptions::default() }
}

/// Files of a few episodes each, so that a killed writer has an open, uncommitted file.
fn few_episode_files() -> WriterOptions {
    WriterOptions { data_file_bytes: 1500, chunks_size: 3, ..WriterOptions::default() }
}

fn write(root: &Path, episodes: std::ops::Range<i64>, options: WriterOptions) {
    let t = task();
    let mut w = DatasetWriter::create(root, t.schema(), meta("fp"), options).unwrap();
    for e in episodes {
        w.write_episode(&t.demonstrate(5, e).unwrap().frames).unwrap();
    }
    w.finish().unwrap();
}

fn data_files(root: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = glob(&root.join("data"));
    files.sort();
    files
}

fn glob(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        if entry.path().is_dir() {
            out.extend(glob(&entry.path()));
        } else {
            out.push(entry.path());
        }
    }
    out
}

#[test]
fn round_trip_with_many_files_and_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("d");
    write(&root, 0..12, small_files());
    let files = data_files(&root);
    assert!(files.len() >= 4, "{files:?}");
    assert!(files.iter().any(|f| f.to_string_lossy().contains("chunk-001")), "{files:?}");
    let ds = Dataset::open(&root).unwrap();
    assert_eq!((ds.info().total_episodes, ds.info().total_frames), (12, 192));
    let t = task();
    for (e, frames) in ds.read_episodes().enumerate() {
        let frames = frames.unwrap();
        let original = t.demonstrate(5, e as i64).unwrap().frames;
        // Everything but the global index, which the writer assigns.
        for name in ["episode_index", "frame_index", "observation.state", "action", "privileged.event"] {
            assert_eq!(frames.column_by_name(name), original.column_by_name(name), "{name}, episode {e}");
        }
        let index = frames.column_by_name("index").unwrap().as_primitive::<arrow::datatypes::Int64Type>();
        assert_eq!(index.values().to_vec(), ((e as i64 * 16)..(e as i64 * 16 + 16)).collect::<Vec<_>>());
        let rec = &ds.episodes()[e];
        assert_eq!((rec.dataset_from_index, rec.dataset_to_index, rec.length), (e as i64 * 16, e as i64 * 16 + 16, 16));
    }
}

#[test]
fn each_data_file_s_sha256_is_recorded_as_written_and_other_numbers_are_another_identity() {
    use sha2::{Digest, Sha256};
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("d");
    write(&root, 0..6, small_files());
    let info = Dataset::open(&root).unwrap().info().clone();
    let hashes = info.wksp_data_sha256.clone().expect("the writer records content hashes");
    let files = data_files(&root);
    assert!(files.len() > 1 && hashes.len() == files.len(), "{} hashes for {} files", hashes.len(), files.len());
    for file in &files {
        let relative = file.strip_prefix(&root).unwrap().to_string_lossy().to_string();
        let read_back: String = Sha256::digest(std::fs::read(file).unwrap()).iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(hashes[&relative], read_back, "{relative}");
    }
    // The same stages over other numbers: the same fingerprint (how it was made), another identity.
    let other = dir.path().join("other");
    let t = task();
    let mut w = DatasetWriter::create(&other, t.schema(), meta("fp"), small_files()).unwrap();
    for e in 0..6 {
        w.write_episode(&t.demonstrate(6, e).unwrap().frames).unwrap();
    }
    let other = w.finish().unwrap();
    assert_eq!(other.fingerprint(), info.fingerprint());
    assert_ne!(other.identity(), info.identity());
    // Datasets from before content hashes keep the identity they had.
    let old = wksp_operators::dataset::DatasetInfo { wksp_data_sha256: None, ..info.clone() };
    assert_eq!(old.identity(), old.fingerprint());
}

#[test]
fn a_killed_writer_leaves_no_complete_dataset_and_a_rerun_resumes_identically() {
    let dir = tempfile::tempdir().unwrap();
    let reference = dir.path().join("reference");
    write(&reference, 0..10, few_episode_files());

    let root = dir.path().join("resumed");
    let t = task();
    let staging = dir.path().join("resumed.partial");
    {
        let mut w = DatasetWriter::create(&root, t.schema(), meta("fp"), few_episode_files()).unwrap();
        for e in 0..7 {
            w.write_episode(&t.demonstrate(5, e).unwrap().frames).unwrap();
        }
        // Dropped without finish: as if the process were killed mid-file.
    }
    assert!(glob(&staging).iter().any(|f| f.to_string_lossy().ends_with(".parquet.tmp")), "a half-written file is left");
    let err = Dataset::open(&root).unwrap_err().to_string();
    assert!(err.contains("incomplete") && err.contains("resume"), "{err}");

    // Another config's writer does not resume: it starts over.
    let other = DatasetWriter::create(&root, t.schema(), meta("other"), few_episode_files()).unwrap();
    assert!(other.committed().is_empty());
    drop(other);

    // Kill again after 7 episodes, then resume with the same config: the closed files are
    // kept, the open one is redone.
    {
        let mut w = DatasetWriter::create(&root, t.schema(), meta("fp"), few_episode_files()).unwrap();
        for e in 0..7 {
            w.write_episode(&t.demonstrate(5, e).unwrap().frames).unwrap();
        }
    }
    let mut w = DatasetWriter::create(&root, t.schema(), meta("fp"), few_episode_files()).unwrap();
    let next = w.committed().len() as i64;
    assert!(next > 0 && next < 7, "{next} episodes kept");
    assert!(!glob(&staging).iter().any(|f| f.to_string_lossy().ends_with(".tmp")), "the half-written file is discarded");
    for e in next..10 {
        w.write_episode(&t.demonstrate(5, e).unwrap().frames).unwrap();
    }
    w.finish().unwrap();
    assert!(!staging.exists());

    let (a, b) = (data_files(&reference), data_files(&root));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(std::fs::read(x).unwrap(), std::fs::read(y).unwrap(), "{} differs", y.display());
    }
    for meta_file in ["meta/info.json", "meta/stats.json", "meta/episodes/chunk-000/file-000.parquet"] {
        assert_eq!(std::fs::read(reference.join(meta_file)).unwrap(), std::fs::read(root.join(meta_file)).unwrap(), "{meta_file}");
    }
}

#[test]
fn out_of_order_episodes_and_existing_outputs_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("d");
    let t = task();
    let mut w = DatasetWriter::create(&root, t.schema(), meta("fp"), WriterOptions::default()).unwrap();
    w.write_episode(&t.demonstrate(5, 3).unwrap().frames).unwrap();
    let err = w.write_episode(&t.demonstrate(5, 2).unwrap().frames).unwrap_err().to_string();
    assert!(err.contains("episode 2") && err.contains("increasing"), "{err}");
    w.finish().unwrap();
    let err = DatasetWriter::create(&root, t.schema(), meta("fp"), WriterOptions::default()).err().unwrap().to_string();
    assert!(err.contains("already holds a dataset"), "{err}");
}

#[test]
fn a_second_writer_of_the_same_output_fails_at_once_and_leaves_the_first_ones_staging() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("d");
    let t = task();
    let mut first = DatasetWriter::create(&root, t.schema(), meta("fp"), few_episode_files()).unwrap();
    first.write_episode(&t.demonstrate(5, 0).unwrap().frames).unwrap();
    // Another pipeline's writer would start over and delete the staging: it is refused instead.
    let err = DatasetWriter::create(&root, t.schema(), meta("other"), few_episode_files()).err().unwrap().to_string();
    assert!(err.contains(&format!("in use by pid {}", std::process::id())), "{err}");
    first.write_episode(&t.demonstrate(5, 1).unwrap().frames).unwrap();
    let info = first.finish().unwrap();
    assert_eq!(info.total_episodes, 2);
    assert!(!dir.path().join("d.lock").exists());
}

// ---- bad inputs ----

fn good_dataset(dir: &Path) -> PathBuf {
    let root = dir.join("d");
    write(&root, 0..4, WriterOptions::default());
    root
}

fn data_file(root: &Path) -> PathBuf {
    root.join("data/chunk-000/file-000.parquet")
}

fn read_file(path: &Path) -> RecordBatch {
    let reader = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(path).unwrap()).unwrap().build().unwrap();
    let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
    arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap()
}

fn rewrite(path: &Path, batch: &RecordBatch) {
    let mut w = ArrowWriter::try_new(std::fs::File::create(path).unwrap(), batch.schema(), None).unwrap();
    w.write(batch).unwrap();
    w.close().unwrap();
}

/// Replaces (or, with `None`, drops) a column of the data file.
fn edit_column(root: &Path, name: &str, column: Option<(Field, ArrayRef)>) {
    let batch = read_file(&data_file(root));
    let (mut fields, mut columns) = (Vec::new(), Vec::new());
    for (f, c) in batch.schema().fields().iter().zip(batch.columns()) {
        if f.name() == name {
            if let Some((nf, nc)) = column.clone() {
                fields.push(nf);
                columns.push(nc);
            }
        } else {
            fields.push(f.as_ref().clone());
            columns.push(c.clone());
        }
    }
    rewrite(&data_file(root), &RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).unwrap());
}

fn open_and_read(root: &Path) -> String {
    let result = Dataset::open(root).and_then(|d| d.read_episodes().collect::<wksp_operators::Result<Vec<_>>>().map(|_| ()));
    let msg = result.expect_err("bad input must be refused").to_string();
    assert!(!msg.contains('\n'), "one line: {msg}");
    msg
}

#[test]
fn a_missing_column_is_named_with_its_file() {
    let dir = tempfile::tempdir().unwrap();
    let root = good_dataset(dir.path());
    edit_column(&root, "action", None);
    let msg = open_and_read(&root);
    assert!(msg.contains("file-000.parquet") && msg.contains("'action'") && msg.contains("missing"), "{msg}");
}

#[test]
fn a_wrong_dtype_is_named_with_both_types() {
    let dir = tempfile::tempdir().unwrap();
    let root = good_dataset(dir.path());
    let rows = read_file(&data_file(&root)).num_rows();
    let wrong: ArrayRef = Arc::new(arrow::array::Float64Array::from(vec![0.5; rows]));
    edit_column(&root, "privileged.goal", Some((Field::new("privileged.goal", DataType::Float64, false), wrong)));
    let msg = open_and_read(&root);
    assert!(msg.contains("file-000.parquet") && msg.contains("'privileged.goal'") && msg.contains("Float32") && msg.contains("Float64"), "{msg}");
}

#[test]
fn a_truncated_parquet_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = good_dataset(dir.path());
    let bytes = std::fs::read(data_file(&root)).unwrap();
    std::fs::write(data_file(&root), &bytes[..bytes.len() / 2]).unwrap();
    let msg = open_and_read(&root);
    assert!(msg.contains("file-000.parquet") && msg.contains("parquet"), "{msg}");
}

#[test]
fn a_negative_or_inconsistent_episode_length_is_named() {
    for (column, value, want) in [("length", -5i64, "-5 is negative"), ("dataset_to_index", 3, "do not hold")] {
        let dir = tempfile::tempdir().unwrap();
        let root = good_dataset(dir.path());
        let path = root.join("meta/episodes/chunk-000/file-000.parquet");
        let table = read_file(&path);
        let columns: Vec<ArrayRef> = table
            .schema()
            .fields()
            .iter()
            .zip(table.columns())
            .map(|(f, c)| {
                if f.name() != column {
                    return c.clone();
                }
                let mut v = c.as_primitive::<arrow::datatypes::Int64Type>().values().to_vec();
                v[0] = value;
                Arc::new(arrow::array::Int64Array::from(v)) as ArrayRef
            })
            .collect();
        rewrite(&path, &RecordBatch::try_new(table.schema(), columns).unwrap());
        let msg = open_and_read(&root);
        assert!(msg.contains("episodes") && msg.contains("episode 0") && msg.contains(want), "{column}: {msg}");
    }
}

#[test]
fn info_json_totals_that_disagree_with_the_data_are_named() {
    for (key, delta) in [("total_frames", 1i64), ("total_episodes", -1)] {
        let dir = tempfile::tempdir().unwrap();
        let root = good_dataset(dir.path());
        let path = root.join(INFO_PATH);
        let mut info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        info[key] = serde_json::json!(info[key].as_i64().unwrap() + delta);
        std::fs::write(&path, info.to_string()).unwrap();
        let msg = open_and_read(&root);
        assert!(msg.contains("info.json") && msg.contains(key), "{msg}");
    }
}

#[test]
fn nan_in_action_or_state_names_episode_and_frame() {
    for (column, dims) in [("action", 1usize), ("observation.state", 3)] {
        let dir = tempfile::tempdir().unwrap();
        let root = good_dataset(dir.path());
        let batch = read_file(&data_file(&root));
        // PointGoal's one-number action is stored as a scalar (LeRobot's shape [1]).
        let stored = batch.column_by_name(column).unwrap();
        let stored = stored.as_fixed_size_list_opt().map_or_else(|| stored.clone(), |l| l.values().clone());
        let mut values = stored.as_primitive::<arrow::datatypes::Float32Type>().values().to_vec();
        let row = 2 * 16 + 5; // episode 2, frame 5
        values[row * dims + dims - 1] = f32::NAN;
        let field = batch.schema().field_with_name(column).unwrap().clone();
        let edited: ArrayRef = if dims == 1 { Arc::new(Float32Array::from(values)) } else { Arc::new(f32_rows(values, dims).unwrap()) };
        edit_column(&root, column, Some((field, edited)));
        let msg = open_and_read(&root);
        assert!(msg.contains(&format!("'{column}'")) && msg.contains("episode 2") && msg.contains("frame 5") && msg.contains("NaN"), "{msg}");
    }
}

#[test]
fn a_short_null_or_infinite_state_row_is_refused_with_its_frame() {
    let row = 2 * 16 + 5; // episode 2, frame 5
    let state = |root: &Path| {
        read_file(&data_file(root))
            .column_by_name("observation.state")
            .unwrap()
            .as_fixed_size_list()
            .values()
            .as_primitive::<arrow::datatypes::Float32Type>()
            .values()
            .to_vec()
    };
    // A row one number short, as pyarrow writes a list column: a strict cast, not a null.
    let dir = tempfile::tempdir().unwrap();
    let root = good_dataset(dir.path());
    let values = state(&root);
    let rows: Vec<Option<Vec<Option<f32>>>> =
        values.chunks(3).enumerate().map(|(r, c)| Some(c[..if r == row { 2 } else { 3 }].iter().copied().map(Some).collect())).collect();
    let short = Arc::new(arrow::array::ListArray::from_iter_primitive::<arrow::datatypes::Float32Type, _, _>(rows));
    edit_column(&root, "observation.state", Some((Field::new("observation.state", short.data_type().clone(), false), short)));
    let msg = open_and_read(&root);
    assert!(msg.contains("'observation.state'") && msg.contains("episode 2") && msg.contains("frame 5"), "{msg}");
    // +inf, and a null row.
    for bad in ["inf", "null"] {
        let dir = tempfile::tempdir().unwrap();
        let root = good_dataset(dir.path());
        let mut values = state(&root);
        values[row * 3 + 1] = f32::INFINITY;
        let nulls = (bad == "null").then(|| arrow::buffer::NullBuffer::from((0..values.len() / 3).map(|r| r != row).collect::<Vec<bool>>()));
        let item = Arc::new(Field::new_list_field(DataType::Float32, true));
        let column = Arc::new(arrow::array::FixedSizeListArray::try_new(item, 3, Arc::new(Float32Array::from(values)), nulls).unwrap());
        edit_column(&root, "observation.state", Some((Field::new("observation.state", column.data_type().clone(), true), column)));
        let msg = open_and_read(&root);
        assert!(msg.contains("'observation.state'") && msg.contains("episode 2") && msg.contains("frame 5") && msg.contains(bad), "{bad}: {msg}");
    }
}

#[test]
fn a_one_number_action_is_stored_as_lerobot_scalar_and_read_back_as_a_vector() {
    let dir = tempfile::tempdir().unwrap();
    let root = good_dataset(dir.path());
    let info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root.join(INFO_PATH)).unwrap()).unwrap();
    assert_eq!(info["features"]["action"]["shape"], serde_json::json!([1]));
    let stored = read_file(&data_file(&root));
    assert_eq!(stored.schema().field_with_name("action").unwrap().data_type(), &DataType::Float32, "LeRobot casts shape [1] to a scalar Value");
    let want = task().demonstrate(5, 0).unwrap().frames;
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(
        ds.schema().field_with_name("action").unwrap().data_type(),
        &DataType::FixedSizeList(Arc::new(Field::new_list_field(DataType::Float32, true)), 1)
    );
    let first = ds.read_episodes().next().unwrap().unwrap();
    assert_eq!(first.column_by_name("action").unwrap().as_ref(), want.column_by_name("action").unwrap().as_ref());
    // Datasets of earlier versions stored it as a one-element list: they read the same.
    let list = Arc::new(
        arrow::array::FixedSizeListArray::try_new(
            Arc::new(Field::new_list_field(DataType::Float32, true)),
            1,
            stored.column_by_name("action").unwrap().clone(),
            None,
        )
        .unwrap(),
    );
    edit_column(&root, "action", Some((Field::new("action", list.data_type().clone(), false), list)));
    let again = Dataset::open(&root).unwrap().read_episodes().next().unwrap().unwrap();
    assert_eq!(again, first);
}

#[test]
fn a_tasks_table_written_by_lerobot_through_pandas_is_read() {
    // LeRobot writes the task texts as the pandas index: an unnamed large_string column.
    let dir = tempfile::tempdir().unwrap();
    let root = good_dataset(dir.path());
    let pandas = serde_json::json!({"index_columns": ["__index_level_0__"], "columns": []}).to_string();
    let schema = Schema::new(vec![Field::new("task_index", DataType::Int64, false), Field::new("__index_level_0__", DataType::LargeUtf8, false)])
        .with_metadata(std::collections::HashMap::from([("pandas".to_string(), pandas)]));
    let tasks = RecordBatch::try_new(
        Arc::new(schema),
        vec![Arc::new(arrow::array::Int64Array::from(vec![0])), Arc::new(arrow::array::LargeStringArray::from(vec!["reach the goal"]))],
    )
    .unwrap();
    rewrite(&root.join("meta/tasks.parquet"), &tasks);
    assert_eq!(Dataset::open(&root).unwrap().tasks(), ["reach the goal"]);
    // Neither a task column nor a string index: the file and the column are named.
    let bare = RecordBatch::try_new(
        Arc::new(Schema::new(vec![Field::new("task_index", DataType::Int64, false)])),
        vec![Arc::new(arrow::array::Int64Array::from(vec![0]))],
    )
    .unwrap();
    rewrite(&root.join("meta/tasks.parquet"), &bare);
    let msg = open_and_read(&root);
    assert!(msg.contains("tasks.parquet") && msg.contains("'task'"), "{msg}");
}

#[test]
fn an_undeclared_column_and_a_missing_info_json_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = good_dataset(dir.path());
    let rows = read_file(&data_file(&root)).num_rows();
    edit_column(&root, "extra", None);
    let batch = read_file(&data_file(&root));
    let mut fields: Vec<Field> = batch.schema().fields().iter().map(|f| f.as_ref().clone()).collect();
    let mut columns = batch.columns().to_vec();
    fields.push(Field::new("extra", DataType::Float32, true));
    columns.push(Arc::new(Float32Array::from(vec![1.0; rows])));
    rewrite(&data_file(&root), &RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).unwrap());
    let msg = open_and_read(&root);
    assert!(msg.contains("'extra'") && msg.contains("not declared"), "{msg}");

    let msg = open_and_read(&dir.path().join("nowhere"));
    assert!(msg.contains("nowhere") && msg.contains("info.json"), "{msg}");
}

/// Every file of a dataset, relative path -> bytes.
fn all_files(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut files: Vec<(PathBuf, Vec<u8>)> =
        glob(root).into_iter().map(|p| (p.strip_prefix(root).unwrap().to_path_buf(), std::fs::read(&p).unwrap())).collect();
    files.sort();
    files
}

fn append(root: &Path, episodes: std::ops::Range<i64>, options: WriterOptions) -> wksp_operators::dataset::DatasetInfo {
    let t = task();
    let mut w = DatasetWriter::append(root, t.schema(), meta("fp"), options).unwrap();
    let next = w.committed().last().map_or(0, |e| e.episode_index + 1);
    for e in episodes.filter(|e| *e >= next) {
        w.write_episode(&t.demonstrate(5, e).unwrap().frames).unwrap();
    }
    w.finish().unwrap()
}

#[test]
fn appended_episodes_give_the_files_of_one_writer_of_them_all() {
    // The last: a last file of several row groups, whose complete ones an append copies.
    let cases = [
        ("one file", WriterOptions::default(), [4, 6, 9]),
        ("small files", small_files(), [4, 6, 9]),
        ("few-episode files", few_episode_files(), [4, 6, 9]),
        ("row groups", WriterOptions::default(), [70, 130, 200]),
    ];
    for (name, options, [first, second, total]) in cases {
        let dir = tempfile::tempdir().unwrap();
        let (whole, grown) = (dir.path().join("whole"), dir.path().join("grown"));
        write(&whole, 0..total, options);
        write(&grown, 0..first, options);
        append(&grown, first..second, options);
        let info = append(&grown, second..total, options);
        assert_eq!(info.total_episodes, total as usize, "{name}");
        let (a, b) = (all_files(&whole), all_files(&grown));
        assert_eq!(a.iter().map(|f| &f.0).collect::<Vec<_>>(), b.iter().map(|f| &f.0).collect::<Vec<_>>(), "{name}");
        for ((path, x), (_, y)) in a.iter().zip(&b) {
            assert!(x == y, "{name}: {} differs", path.display());
        }
        assert!(!wksp_operators::dataset::writer::partial_dir(&grown).exists(), "{name}: the old tree is removed");
        if name == "row groups" {
            let file = std::fs::File::open(data_file(&grown)).unwrap();
            let groups = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().metadata().num_row_groups();
            assert!(groups >= 3, "{name}: {groups} row groups");
        }
    }
}

#[test]
fn an_append_with_a_smaller_file_bound_rolls_the_old_last_file_over_into_new_files() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, grown) = (dir.path().join("whole"), dir.path().join("grown"));
    write(&whole, 0..9, few_episode_files());
    write(&grown, 0..5, WriterOptions::default()); // one file with room
    let info = append(&grown, 5..9, few_episode_files());
    assert_eq!(info.total_episodes, 9);
    let grown = Dataset::open(&grown).unwrap();
    assert!(grown.info().wksp_data_sha256.as_ref().unwrap().len() > 1, "the old episodes went over several files");
    for (a, b) in Dataset::open(&whole).unwrap().read_episodes().zip(grown.read_episodes()) {
        assert_eq!(a.unwrap(), b.unwrap());
    }
}

#[test]
fn an_append_killed_while_rolling_the_old_last_file_over_resumes_with_every_old_episode() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, grown) = (dir.path().join("whole"), dir.path().join("grown"));
    write(&whole, 0..9, few_episode_files());
    write(&grown, 0..6, WriterOptions::default()); // one file with room
    let t = task();
    // Appending with a smaller bound rolls the old episodes over into several files; dropped
    // here, the writer is a killed one with some of them in closed files, the rest open.
    drop(DatasetWriter::append(&grown, t.schema(), meta("fp"), few_episode_files()).unwrap());
    let progress = std::fs::read_to_string(wksp_operators::dataset::writer::partial_dir(&grown).join("progress.json")).unwrap();
    let progress: serde_json::Value = serde_json::from_str(&progress).unwrap();
    assert!(!progress["files"].as_array().unwrap().is_empty(), "some old episodes are in closed files");
    let w = DatasetWriter::append(&grown, t.schema(), meta("fp"), few_episode_files()).unwrap();
    assert_eq!(w.committed().iter().map(|e| e.episode_index).collect::<Vec<_>>(), [0, 1, 2, 3, 4, 5], "the resumed append still has every old episode");
    drop(w);
    append(&grown, 6..9, few_episode_files());
    assert_eq!(
        all_files(&whole).into_iter().filter(|(p, _)| p.starts_with("data")).collect::<Vec<_>>(),
        all_files(&grown).into_iter().filter(|(p, _)| p.starts_with("data")).collect::<Vec<_>>()
    );
}

#[test]
fn an_append_killed_before_its_commit_leaves_the_old_dataset_and_resumes_to_the_same_files() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, grown) = (dir.path().join("whole"), dir.path().join("grown"));
    let options = few_episode_files();
    write(&whole, 0..10, options);
    write(&grown, 0..3, options);
    let before = all_files(&grown);
    {
        // A writer dropped without finishing is a killed one: some files closed, one open.
        let t = task();
        let mut w = DatasetWriter::append(&grown, t.schema(), meta("fp"), options).unwrap();
        assert_eq!(w.committed().iter().map(|e| e.episode_index).collect::<Vec<_>>(), [0, 1, 2]);
        for e in 3..8 {
            w.write_episode(&t.demonstrate(5, e).unwrap().frames).unwrap();
        }
    }
    assert_eq!(all_files(&grown), before, "the dataset is untouched until the commit");
    assert_eq!(Dataset::open(&grown).unwrap().episodes().len(), 3);
    append(&grown, 3..10, options);
    assert_eq!(all_files(&whole), all_files(&grown));
}

#[test]
fn a_dataset_another_tool_wrote_grows_with_new_files_and_the_same_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, grown) = (dir.path().join("whole"), dir.path().join("grown"));
    write(&whole, 0..6, WriterOptions::default());
    write(&grown, 0..4, WriterOptions::default());
    // Without wksp's version its files are not wksp's to rewrite: the new episodes go to a new
    // file, the old one is kept as it was. (serde_json also sorts the features: the dataset's
    // columns are now in another order than the task's, which the new episodes follow.)
    let info_path = grown.join(INFO_PATH);
    let mut info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info.as_object_mut().unwrap().remove("wksp_version");
    std::fs::write(&info_path, serde_json::to_string_pretty(&info).unwrap()).unwrap();
    let old = std::fs::read(data_files(&grown)[0].clone()).unwrap();
    append(&grown, 4..6, WriterOptions::default());
    let files = data_files(&grown);
    assert_eq!(files.len(), 2);
    assert_eq!(std::fs::read(&files[0]).unwrap(), old);
    let (a, b) = (Dataset::open(&whole).unwrap(), Dataset::open(&grown).unwrap());
    let read = |d: &Dataset| d.read_episodes().collect::<wksp_operators::Result<Vec<_>>>().unwrap();
    let (xa, xb) = (read(&a), read(&b));
    assert_eq!(xa.len(), xb.len());
    for (x, y) in xa.iter().zip(&xb) {
        for field in x.schema().fields() {
            assert_eq!(x.column_by_name(field.name()), y.column_by_name(field.name()), "{}", field.name());
        }
    }
    assert_ne!(xa[0].schema().field(0).name(), xb[0].schema().field(0).name(), "the grown dataset keeps its own column order");
    assert_eq!(a.stats().unwrap(), b.stats().unwrap());
}

#[test]
fn appends_that_do_not_fit_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("d");
    write(&root, 0..2, WriterOptions::default());
    let t = task();
    // Other columns.
    let other = PointGoal::new(PointGoalConfig { horizon: 16, ..Default::default() }).unwrap().schema();
    let fields: Vec<Field> = other.fields().iter().filter(|f| f.name() != "action").map(|f| f.as_ref().clone()).collect();
    let err = DatasetWriter::append(&root, Arc::new(Schema::new(fields)), meta("fp"), WriterOptions::default()).err().unwrap().to_string();
    assert!(err.contains("cannot append") && err.contains("action"), "{err}");
    // Another rate.
    let err = DatasetWriter::append(&root, t.schema(), DatasetMeta { fps: 99, ..meta("fp") }, WriterOptions::default()).err().unwrap().to_string();
    assert!(err.contains("99 fps"), "{err}");
    // Other tasks first.
    let err = DatasetWriter::append(&root, t.schema(), DatasetMeta { tasks: vec!["stack cubes".into()], ..meta("fp") }, WriterOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("tasks"), "{err}");
    // An episode the dataset already has.
    let mut w = DatasetWriter::append(&root, t.schema(), meta("fp"), WriterOptions::default()).unwrap();
    let err = w.write_episode(&t.demonstrate(5, 1).unwrap().frames).unwrap_err().to_string();
    assert!(err.contains("increasing order"), "{err}");
    // Not a dataset.
    let err = DatasetWriter::append(&dir.path().join("none"), t.schema(), meta("fp"), WriterOptions::default()).err().unwrap().to_string();
    assert!(err.contains("not a dataset"), "{err}");
}

#[test]
fn an_episodes_table_split_over_files_as_a_resumed_lerobot_recording_leaves_it_reads_whole() {
    let dir = tempfile::tempdir().unwrap();
    let (one, split) = (dir.path().join("one"), dir.path().join("split"));
    write(&one, 0..5, WriterOptions::default());
    write(&split, 0..5, WriterOptions::default());
    // LeRobot's recorder, resuming, writes the episodes it adds to meta/episodes/.../file-001.
    let path = split.join("meta/episodes/chunk-000/file-000.parquet");
    let table = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&path).unwrap()).unwrap().build().unwrap().next().unwrap().unwrap();
    wksp_operators::dataset::writer::write_parquet(&path, &table.slice(0, 3)).unwrap();
    wksp_operators::dataset::writer::write_parquet(&path.with_file_name("file-001.parquet"), &table.slice(3, 2)).unwrap();
    let (a, b) = (Dataset::open(&one).unwrap(), Dataset::open(&split).unwrap());
    assert_eq!(a.episodes(), b.episodes());
    assert_eq!(a.episode_records().unwrap(), b.episode_records().unwrap(), "tasks and statistics of every episode");
    for (x, y) in a.read_episodes().zip(b.read_episodes()) {
        assert_eq!(x.unwrap(), y.unwrap());
    }
}
