//! The bad-input catalogue: malformed datasets (info.json, the episodes table, stats, data
//! files, PNG frames), configs, model directories, checkpoints, HTTP replies and CLI flags,
//! each given to the `wksp` binary as a user would. Every case must end in exactly one error
//! line that names what was wrong and where, with exit status 1: no panic, no abort, no
//! success.
//!
//! Cases are grouped by what they need built first (a PointGoal dataset, a tiny CubeDrop
//! image dataset, a trained policy), one test per group, so the groups run in parallel.
//! `WKSP_CATALOGUE_PRINT=1 cargo test --test bad_inputs -- --nocapture` prints every case's
//! error line.

use std::io::{Read, Write};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, BinaryArray, Float32Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::{Value, json};

/// Builds a case's input in the directory given and returns the command line.
type Setup = Box<dyn Fn(&Path) -> Vec<String>>;

/// One malformed input: `setup` builds it in its own directory and gives the command line;
/// the error line must contain every string of `names`.
struct Case {
    name: &'static str,
    setup: Setup,
    names: Vec<String>,
}

fn case(name: &'static str, names: &[&str], setup: impl Fn(&Path) -> Vec<String> + 'static) -> Case {
    Case { name, setup: Box::new(setup), names: names.iter().map(|s| s.to_string()).collect() }
}

/// Runs every case and reports all that fail at once.
fn run_catalogue(cases: Vec<Case>) -> usize {
    let mut failures = Vec::new();
    for c in &cases {
        let dir = tempfile::tempdir().unwrap();
        let args = (c.setup)(dir.path());
        let out = Command::new(env!("CARGO_BIN_EXE_wksp")).args(&args).current_dir(dir.path()).output().expect("wksp runs");
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error")).collect();
        let problem = if out.status.success() {
            Some("it succeeded".to_string())
        } else if out.status.code() != Some(1) {
            Some(format!("exit status {:?} (a panic or an abort)", out.status))
        } else if stderr.contains("panicked") {
            Some("it panicked".to_string())
        } else if errors.len() != 1 {
            Some(format!("{} error lines", errors.len()))
        } else {
            let missing: Vec<&String> = c.names.iter().filter(|n| !errors[0].contains(n.as_str())).collect();
            (!missing.is_empty()).then(|| format!("the error does not name {missing:?}"))
        };
        if std::env::var_os("WKSP_CATALOGUE_PRINT").is_some() {
            println!("{}: {}", c.name, errors.first().unwrap_or(&""));
        }
        if let Some(problem) = problem {
            failures.push(format!("{}: {problem}\n  wksp {}\n  stderr: {}", c.name, args.join(" "), stderr.trim()));
        }
    }
    assert!(failures.is_empty(), "{} of {} cases failed:\n{}", failures.len(), cases.len(), failures.join("\n"));
    cases.len()
}

fn wksp_ok(args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_wksp")).args(args).output().unwrap();
    assert!(out.status.success(), "wksp {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

fn args(parts: &[&str]) -> Vec<String> {
    parts.iter().map(|s| s.to_string()).collect()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

fn edit_json(path: &Path, edit: impl FnOnce(&mut Value)) {
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

const DATA: &str = "data/chunk-000/file-000.parquet";
const EPISODES: &str = "meta/episodes/chunk-000/file-000.parquet";

fn read_parquet(path: &Path) -> RecordBatch {
    let reader = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(path).unwrap()).unwrap().build().unwrap();
    let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
    arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap()
}

fn write_parquet(path: &Path, batch: &RecordBatch) {
    let mut w = ArrowWriter::try_new(std::fs::File::create(path).unwrap(), batch.schema(), None).unwrap();
    w.write(batch).unwrap();
    w.close().unwrap();
}

/// Replaces (`Some`) or drops (`None`) a column of a parquet file, keeping the file's
/// schema metadata (LeRobot's and pandas').
fn edit_column(path: &Path, name: &str, column: Option<(Field, ArrayRef)>) {
    let batch = read_parquet(path);
    let (mut fields, mut columns) = (Vec::new(), Vec::new());
    for (f, c) in batch.schema().fields().iter().zip(batch.columns()) {
        if f.name() != name {
            fields.push(f.as_ref().clone());
            columns.push(c.clone());
        } else if let Some((nf, nc)) = column.clone() {
            fields.push(nf);
            columns.push(nc);
        }
    }
    if !batch.schema().fields().iter().any(|f| f.name() == name)
        && let Some((nf, nc)) = column
    {
        fields.push(nf);
        columns.push(nc);
    }
    let schema = Schema::new(fields).with_metadata(batch.schema().metadata().clone());
    write_parquet(path, &RecordBatch::try_new(Arc::new(schema), columns).unwrap());
}

/// The values of a fixed-size-list column, with its width.
fn vectors(path: &Path, name: &str) -> (Vec<f32>, i32) {
    let batch = read_parquet(path);
    let list = batch.column_by_name(name).unwrap().as_fixed_size_list().clone();
    (list.values().as_primitive::<arrow::datatypes::Float32Type>().values().to_vec(), list.value_length())
}

fn vector_column(name: &str, values: Vec<f32>, width: i32, valid: Option<Vec<bool>>) -> Option<(Field, ArrayRef)> {
    let item = Arc::new(Field::new_list_field(DataType::Float32, true));
    let nulls = valid.map(arrow::buffer::NullBuffer::from);
    let column = arrow::array::FixedSizeListArray::try_new(item, width, Arc::new(Float32Array::from(values)), nulls).unwrap();
    Some((Field::new(name, column.data_type().clone(), true), Arc::new(column)))
}

/// A PointGoal dataset: 3 episodes of 10 frames, one data file.
fn point_goal(root: &Path) -> PathBuf {
    let d = root.join("pg");
    wksp_ok(&["collect", "--task", "point-goal", "--horizon", "10", "--episodes", "3", "--seed", "1", "--out", &s(&d)]);
    d
}

#[test]
fn malformed_datasets_are_named_with_their_file_column_episode_and_frame() {
    let base = tempfile::tempdir().unwrap();
    let pg = point_goal(base.path());
    let from = |pg: &Path| {
        let pg = pg.to_path_buf();
        move |dir: &Path| {
            let d = dir.join("d");
            copy_dir(&pg, &d);
            d
        }
    };
    let fresh = from(&pg);
    // A verb that reads every frame.
    let label = |d: &Path| args(&["label", &s(d), "--labeler", "oracle", "--out", "out"]);
    let info = |d: &Path| args(&["info", &s(d)]);
    let f = fresh.clone();
    let mut cases = vec![
        // ---- info.json ----
        case("info.json cut short", &["meta/info.json"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let text = std::fs::read_to_string(d.join("meta/info.json")).unwrap();
                std::fs::write(d.join("meta/info.json"), &text[..text.len() / 2]).unwrap();
                info(&d)
            }
        }),
        case("info.json missing", &["meta/info.json"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                std::fs::remove_file(d.join("meta/info.json")).unwrap();
                info(&d)
            }
        }),
        case("info.json fps of the wrong type", &["meta/info.json", "line"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_json(&d.join("meta/info.json"), |v| v["fps"] = json!("fast"));
                info(&d)
            }
        }),
        case("info.json unsupported dtype", &["meta/info.json", "action", "complex128"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_json(&d.join("meta/info.json"), |v| v["features"]["action"]["dtype"] = json!("complex128"));
                label(&d)
            }
        }),
        case("info.json total_frames disagrees", &["total_frames"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_json(&d.join("meta/info.json"), |v| v["total_frames"] = json!(999));
                label(&d)
            }
        }),
        case("info.json total_episodes disagrees", &["total_episodes"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_json(&d.join("meta/info.json"), |v| v["total_episodes"] = json!(7));
                label(&d)
            }
        }),
        case("info.json feature of a huge shape", &["observation.state"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_json(&d.join("meta/info.json"), |v| v["features"]["observation.state"]["shape"] = json!([4_000_000_000_000u64]));
                label(&d)
            }
        }),
        case("info.json feature missing from the data", &["observation.velocity"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_json(&d.join("meta/info.json"), |v| v["features"]["observation.velocity"] = v["features"]["observation.state"].clone());
                label(&d)
            }
        }),
        // ---- the episodes table ----
        case("episodes table: a negative length", &[EPISODES, "length", "episode 1"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let path = d.join(EPISODES);
                let lengths: Vec<i64> = read_parquet(&path).column_by_name("length").unwrap().as_primitive::<arrow::datatypes::Int64Type>().values().to_vec();
                let bad: Vec<i64> = lengths.iter().enumerate().map(|(i, &l)| if i == 1 { -5 } else { l }).collect();
                edit_column(&path, "length", Some((Field::new("length", DataType::Int64, false), Arc::new(arrow::array::Int64Array::from(bad)))));
                label(&d)
            }
        }),
        case("episodes table: a missing column", &[EPISODES, "dataset_from_index"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_column(&d.join(EPISODES), "dataset_from_index", None);
                label(&d)
            }
        }),
        case("episodes table: not parquet", &[EPISODES], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                std::fs::write(d.join(EPISODES), b"PAR1 but not really").unwrap();
                info(&d)
            }
        }),
        case("episodes table: a data file that does not exist", &[EPISODES, "episode 0", "file-007.parquet"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let path = d.join(EPISODES);
                let n = read_parquet(&path).num_rows();
                let files = arrow::array::Int64Array::from(vec![7; n]);
                edit_column(&path, "data/file_index", Some((Field::new("data/file_index", DataType::Int64, false), Arc::new(files))));
                label(&d)
            }
        }),
        // ---- stats.json ----
        case("stats.json: min shorter than the feature", &["meta/stats.json", "observation.state", "min"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_json(&d.join("meta/stats.json"), |v| v["observation.state"]["min"] = json!([0.0]));
                args(&["train-policy", &s(&d), "--method", "vanilla-dp", "--preset", "test", "--max-steps", "1", "--out", "run"])
            }
        }),
        case("stats.json: a null statistic", &["meta/stats.json"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_json(&d.join("meta/stats.json"), |v| v["action"]["max"] = json!([null]));
                info(&d)
            }
        }),
        case("stats.json: not JSON", &["meta/stats.json"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                std::fs::write(d.join("meta/stats.json"), "{\"action\": ").unwrap();
                info(&d)
            }
        }),
        // ---- data files ----
        case("data file: a missing column", &[DATA, "observation.state"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_column(&d.join(DATA), "observation.state", None);
                label(&d)
            }
        }),
        case("data file: a column of the wrong type", &[DATA, "action", "Utf8"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let n = read_parquet(&d.join(DATA)).num_rows();
                let text = StringArray::from(vec!["x"; n]);
                edit_column(&d.join(DATA), "action", Some((Field::new("action", DataType::Utf8, false), Arc::new(text))));
                label(&d)
            }
        }),
        case("data file: cut short", &[DATA], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let bytes = std::fs::read(d.join(DATA)).unwrap();
                std::fs::write(d.join(DATA), &bytes[..bytes.len() / 2]).unwrap();
                label(&d)
            }
        }),
        case("data file: missing", &[DATA], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                std::fs::remove_file(d.join(DATA)).unwrap();
                label(&d)
            }
        }),
        case("data file: NaN in action", &["'action'", "episode 1", "frame 4"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let batch = read_parquet(&d.join(DATA));
                let mut a = batch.column_by_name("action").unwrap().as_primitive::<arrow::datatypes::Float32Type>().values().to_vec();
                a[14] = f32::NAN;
                edit_column(&d.join(DATA), "action", Some((Field::new("action", DataType::Float32, false), Arc::new(Float32Array::from(a)))));
                label(&d)
            }
        }),
        case("data file: +inf in action", &["'action'", "episode 2", "frame 0", "inf"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let batch = read_parquet(&d.join(DATA));
                let mut a = batch.column_by_name("action").unwrap().as_primitive::<arrow::datatypes::Float32Type>().values().to_vec();
                a[20] = f32::INFINITY;
                edit_column(&d.join(DATA), "action", Some((Field::new("action", DataType::Float32, false), Arc::new(Float32Array::from(a)))));
                label(&d)
            }
        }),
        case("data file: a null state row", &["'observation.state'", "episode 0", "frame 3", "null"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let (values, width) = vectors(&d.join(DATA), "observation.state");
                let rows = values.len() / width as usize;
                edit_column(&d.join(DATA), "observation.state", vector_column("observation.state", values, width, Some((0..rows).map(|r| r != 3).collect())));
                label(&d)
            }
        }),
        case("data file: a state row one number short", &["'observation.state'", "episode 1", "frame 2"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let (values, width) = vectors(&d.join(DATA), "observation.state");
                let w = width as usize;
                let rows: Vec<Option<Vec<Option<f32>>>> =
                    values.chunks(w).enumerate().map(|(r, c)| Some(c[..if r == 12 { w - 1 } else { w }].iter().copied().map(Some).collect())).collect();
                let short = arrow::array::ListArray::from_iter_primitive::<arrow::datatypes::Float32Type, _, _>(rows);
                edit_column(&d.join(DATA), "observation.state", Some((Field::new("observation.state", short.data_type().clone(), false), Arc::new(short))));
                label(&d)
            }
        }),
        case("data file: an undeclared column", &[DATA, "extra"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let n = read_parquet(&d.join(DATA)).num_rows();
                edit_column(&d.join(DATA), "extra", Some((Field::new("extra", DataType::Float32, false), Arc::new(Float32Array::from(vec![0.0; n])))));
                label(&d)
            }
        }),
        case("data file: an episode index that the episodes table does not hold", &[DATA, "episode 40", "meta/episodes"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let batch = read_parquet(&d.join(DATA));
                let e: Vec<i64> =
                    batch.column_by_name("episode_index").unwrap().as_primitive::<arrow::datatypes::Int64Type>().values().iter().map(|&e| e + 40).collect();
                edit_column(
                    &d.join(DATA),
                    "episode_index",
                    Some((Field::new("episode_index", DataType::Int64, false), Arc::new(arrow::array::Int64Array::from(e)))),
                );
                label(&d)
            }
        }),
    ];
    // ---- configs and flags over the same dataset ----
    let train = |d: &Path, extra: &[&str]| {
        let mut a = args(&["train-policy", &s(d), "--method", "vanilla-dp", "--preset", "test", "--max-steps", "1", "--out", "run"]);
        a.extend(args(extra));
        a
    };
    let with_config = |text: &'static str| {
        let f = f.clone();
        move |dir: &Path| {
            let d = f(dir);
            std::fs::write(dir.join("c.toml"), text).unwrap();
            train(&d, &["--config", &s(&dir.join("c.toml"))])
        }
    };
    cases.extend([
        case("config: an unknown key", &["c.toml", "bogus"], with_config("[policy]\nbogus = 1\n")),
        case("config: not TOML", &["c.toml"], with_config("[policy\nobs_horizon = \n")),
        case("config: obs_horizon = 0", &["obs_horizon"], with_config("[policy]\nobs_horizon = 0\n")),
        case("config: checkpoint_every = 0", &["checkpoint_every"], with_config("checkpoint_every = 0\n")),
        case("config: n_groups = 0", &["n_groups"], with_config("[policy.unet]\nn_groups = 0\n")),
        case("config: a learning rate of inf", &["lr"], with_config("lr = inf\n")),
        case("flag: --batch-size 0", &["batch"], {
            let f = f.clone();
            move |dir| train(&f(dir), &["--batch-size", "0"])
        }),
        case("flag: --workers 0", &["--workers"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                let mut a = label(&d);
                a.extend(args(&["--workers", "0"]));
                a
            }
        }),
        case("flag: --connect-timeout -1", &["--connect-timeout"], {
            let f = f.clone();
            move |dir| {
                let mut a = label(&f(dir));
                a.extend(args(&["-n", "2", "--connect-timeout=-1"]));
                a
            }
        }),
        case("flag: a hostfile with too few addresses", &["hosts.txt", "1 addresses for --processes 2"], {
            let f = f.clone();
            move |dir| {
                std::fs::write(dir.join("hosts.txt"), "localhost:2101\n").unwrap();
                let mut a = label(&f(dir));
                a.extend(args(&["-n", "2", "--hostfile", &s(&dir.join("hosts.txt"))]));
                a
            }
        }),
        case("pipeline: an unknown stage kind", &["p.toml", "nope"], move |dir| {
            std::fs::write(dir.join("p.toml"), "output = \"out\"\n[source]\nkind = \"dataset\"\npath = \"d\"\n[[stages]]\nstage = \"nope\"\n").unwrap();
            args(&["run", &s(&dir.join("p.toml"))])
        }),
    ]);
    assert!(run_catalogue(cases) >= 35);
}

/// A CubeDrop image dataset small enough to collect in a second: 1 episode, 32x32 frames.
fn cube_drop(root: &Path) -> PathBuf {
    let d = root.join("cd");
    wksp_ok(&["collect", "--task", "cube-drop", "--target", "1", "--image-size", "32", "--max-steps", "40", "--episodes", "1", "--seed", "3", "--out", &s(&d)]);
    d
}

/// Replaces one frame's image bytes in the CubeDrop dataset's global camera column.
fn edit_frame(d: &Path, frame: usize, bytes: Vec<u8>) {
    let path = d.join(DATA);
    let batch = read_parquet(&path);
    let (i, field) = batch.schema().column_with_name("observation.images.global").map(|(i, f)| (i, f.clone())).unwrap();
    let images = batch.column(i).as_struct().clone();
    let (b, _) = images.column_by_name("bytes").map(|c| (c.as_binary::<i32>().clone(), ())).unwrap();
    let mut rows: Vec<Option<Vec<u8>>> = (0..b.len()).map(|r| Some(b.value(r).to_vec())).collect();
    rows[frame] = Some(bytes);
    let new_bytes: ArrayRef = Arc::new(BinaryArray::from_iter(rows));
    let columns: Vec<ArrayRef> =
        images.column_names().iter().map(|n| if *n == "bytes" { new_bytes.clone() } else { images.column_by_name(n).unwrap().clone() }).collect();
    let fields = images.fields().clone();
    let new = arrow::array::StructArray::try_new(fields, columns, images.nulls().cloned()).unwrap();
    edit_column(&path, "observation.images.global", Some((field, Arc::new(new))));
}

/// CRC-32 (IEEE), as PNG chunks carry it.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0xedb8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

fn png(width: u32, height: u32) -> Vec<u8> {
    wksp::operators::sim::camera::encode_png(&vec![128u8; (width * height * 3) as usize], width as usize, height as usize)
}

#[test]
fn malformed_frames_models_and_replies_are_named() {
    let base = tempfile::tempdir().unwrap();
    let cd = cube_drop(base.path());
    let dino = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/golden/dinov3-tiny");
    let fresh = move |dir: &Path| {
        let d = dir.join("d");
        copy_dir(&cd, &d);
        d
    };
    let tokenize = |d: &Path| args(&["tokenize", &s(d), "--out", "out"]);
    let dino_copy = {
        let dino = dino.clone();
        move |dir: &Path| {
            let m = dir.join("dino");
            copy_dir(&dino, &m);
            m
        }
    };
    let f = fresh.clone();
    let mut cases = vec![
        // ---- PNG frames ----
        case("PNG: bytes that are not a PNG", &["observation.images.global", "episode 0", "frame 5"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_frame(&d, 5, b"not a png at all".to_vec());
                tokenize(&d)
            }
        }),
        case("PNG: a header declaring 100000 x 100000", &["observation.images.global", "frame 2", "100000x100000"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                // IHDR's width and height, with the chunk's CRC made right again.
                let mut bytes = png(32, 32);
                bytes[16..20].copy_from_slice(&100_000u32.to_be_bytes());
                bytes[20..24].copy_from_slice(&100_000u32.to_be_bytes());
                let crc = crc32(&bytes[12..29]);
                bytes[29..33].copy_from_slice(&crc.to_be_bytes());
                edit_frame(&d, 2, bytes);
                tokenize(&d)
            }
        }),
        case("PNG: a frame of another size than declared", &["observation.images.global", "frame 0", "16"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_frame(&d, 0, png(16, 16));
                tokenize(&d)
            }
        }),
        case("info.json: an image shape declaring a huge frame", &["observation.images.global"], {
            let f = f.clone();
            move |dir| {
                let d = f(dir);
                edit_json(&d.join("meta/info.json"), |v| v["features"]["observation.images.global"]["shape"] = json!([1_000_000, 1_000_000, 3]));
                tokenize(&d)
            }
        }),
        // ---- model directories ----
        case("DINO config: 0 attention heads", &["config.json", "num_attention_heads"], {
            let f = f.clone();
            let m = dino_copy.clone();
            move |dir| {
                let d = f(dir);
                let model = m(dir);
                edit_json(&model.join("config.json"), |v| v["num_attention_heads"] = json!(0));
                args(&["tokenize", &s(&d), "--backbone", &format!("dinov3:{}", s(&model)), "--out", "out"])
            }
        }),
        case("DINO weights missing", &["model.safetensors"], {
            let f = f.clone();
            let m = dino_copy.clone();
            move |dir| {
                let d = f(dir);
                let model = m(dir);
                std::fs::remove_file(model.join("model.safetensors")).unwrap();
                args(&["tokenize", &s(&d), "--backbone", &format!("dinov3:{}", s(&model)), "--out", "out"])
            }
        }),
        case("DINO weights cut short", &["model.safetensors"], {
            let f = f.clone();
            let m = dino_copy.clone();
            move |dir| {
                let d = f(dir);
                let model = m(dir);
                let bytes = std::fs::read(model.join("model.safetensors")).unwrap();
                std::fs::write(model.join("model.safetensors"), &bytes[..bytes.len() / 3]).unwrap();
                args(&["tokenize", &s(&d), "--backbone", &format!("dinov3:{}", s(&model)), "--out", "out"])
            }
        }),
        case("DINO config.json not JSON", &["config.json"], {
            let f = f.clone();
            let m = dino_copy.clone();
            move |dir| {
                let d = f(dir);
                let model = m(dir);
                std::fs::write(model.join("config.json"), "{ hidden_size: 8").unwrap();
                args(&["tokenize", &s(&d), "--backbone", &format!("dinov3:{}", s(&model)), "--out", "out"])
            }
        }),
    ];
    // ---- HTTP replies of a VLM endpoint ----
    let vlm = |reply: &'static str| {
        let f = f.clone();
        move |dir: &Path| {
            let d = f(dir);
            let endpoint = serve_forever(reply);
            std::fs::write(dir.join("client.toml"), "[client]\nmax_retries = 1\nbackoff_ms = 1\n").unwrap();
            args(&[
                "label",
                &s(&d),
                "--labeler",
                "openai",
                "--endpoint",
                &endpoint,
                "--model",
                "mock",
                "--prompts",
                "cube-drop",
                "--config",
                "client.toml",
                "--out",
                "out",
            ])
        }
    };
    cases.extend([
        case("HTTP: a 200 whose body is not JSON", &["127.0.0.1"], vlm("HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: 5\r\n\r\nhello")),
        case("HTTP: a reply without choices", &["127.0.0.1", "choices"], vlm("HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: 15\r\n\r\n{\"choices\": []}")),
        case("HTTP: a 429 with Retry-After: NaN", &["127.0.0.1", "429"], vlm("HTTP/1.1 429 Too Many Requests\r\nretry-after: NaN\r\ncontent-length: 0\r\n\r\n")),
        case("HTTP: a 503 with Retry-After: -1", &["127.0.0.1", "503"], vlm("HTTP/1.1 503 Service Unavailable\r\nretry-after: -1\r\ncontent-length: 0\r\n\r\n")),
        case("HTTP: a 500 with Retry-After: inf", &["127.0.0.1", "500"], vlm("HTTP/1.1 500 Internal Server Error\r\nretry-after: inf\r\ncontent-length: 0\r\n\r\n")),
        case("HTTP: a reply of unparseable text", &["127.0.0.1"], vlm("HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: 61\r\n\r\n{\"choices\": [{\"message\": {\"content\": \"I cannot say, sorry\"}}]}")),
    ]);
    assert!(run_catalogue(cases) >= 14);
}

/// A server that gives every request the same raw reply; returns its endpoint.
fn serve_forever(reply: &'static str) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let endpoint = format!("http://{}/v1", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { continue };
            std::thread::spawn(move || {
                let mut request = Vec::new();
                let mut buf = [0u8; 65536];
                // Read the headers and the body (content-length), then reply.
                while let Ok(n) = stream.read(&mut buf) {
                    if n == 0 {
                        break;
                    }
                    request.extend_from_slice(&buf[..n]);
                    if let Some(end) = request.windows(4).position(|w| w == b"\r\n\r\n") {
                        let head = String::from_utf8_lossy(&request[..end]).to_lowercase();
                        let whole = if head.contains("transfer-encoding: chunked") {
                            request.ends_with(b"\r\n0\r\n\r\n")
                        } else {
                            let length = head.lines().find_map(|l| l.strip_prefix("content-length:")).and_then(|v| v.trim().parse::<usize>().ok()).unwrap_or(0);
                            request.len() >= end + 4 + length
                        };
                        if whole {
                            break;
                        }
                    }
                }
                // No keep-alive: a retry must come on a new connection, not on this closing one.
                let reply = reply.replacen("\r\n", "\r\nconnection: close\r\n", 1);
                let _ = stream.write_all(reply.as_bytes());
                // Close only after the client is done, so that it reads the reply rather than a reset.
                let _ = stream.shutdown(std::net::Shutdown::Write);
                let _ = stream.set_read_timeout(Some(std::time::Duration::from_secs(2)));
                while matches!(stream.read(&mut buf), Ok(n) if n > 0) {}
            });
        }
    });
    endpoint
}

#[test]
fn malformed_runs_and_checkpoints_are_named() {
    let base = tempfile::tempdir().unwrap();
    let pg = point_goal(base.path());
    let policy = base.path().join("policy");
    wksp_ok(&["train-policy", &s(&pg), "--method", "vanilla-dp", "--preset", "test", "--max-steps", "2", "--out", &s(&policy)]);
    let run_copy = move |dir: &Path| {
        let r = dir.join("policy");
        copy_dir(&policy, &r);
        r
    };
    let eval = |r: &Path| args(&["eval", &s(r), "--task", "point-goal", "--episodes", "2", "--out", "out"]);
    let resume = {
        let pg = pg.clone();
        move |r: &Path| args(&["train-policy", &s(&pg), "--method", "vanilla-dp", "--preset", "test", "--max-steps", "2", "--out", &s(r)])
    };
    let r = run_copy.clone();
    let cases = vec![
        case("policy run: weights missing", &["model.safetensors"], {
            let r = r.clone();
            move |dir| {
                let run = r(dir);
                std::fs::remove_file(run.join("model.safetensors")).unwrap();
                eval(&run)
            }
        }),
        case("policy run: weights cut short", &["model.safetensors"], {
            let r = r.clone();
            move |dir| {
                let run = r(dir);
                let bytes = std::fs::read(run.join("model.safetensors")).unwrap();
                std::fs::write(run.join("model.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
                eval(&run)
            }
        }),
        case("policy run: config.json edited to obs_horizon 0", &["config.json", "obs_horizon"], {
            let r = r.clone();
            move |dir| {
                let run = r(dir);
                edit_json(&run.join("config.json"), |v| v["training"]["policy"]["obs_horizon"] = json!(0));
                eval(&run)
            }
        }),
        case("policy run: config.json not JSON", &["config.json"], {
            let r = r.clone();
            move |dir| {
                let run = r(dir);
                std::fs::write(run.join("config.json"), "{").unwrap();
                eval(&run)
            }
        }),
        case("policy run: normalizers of another width", &["config.json", "normalizers"], {
            let r = r.clone();
            move |dir| {
                let run = r(dir);
                edit_json(&run.join("config.json"), |v| v["normalizers"]["obs"]["min"] = json!([0.0]));
                eval(&run)
            }
        }),
        case("checkpoint: last/state.json not JSON", &["last", "state.json"], {
            let r = r.clone();
            let resume = resume.clone();
            move |dir| {
                let run = r(dir);
                std::fs::write(run.join("last/state.json"), "{\"step\": ").unwrap();
                resume(&run)
            }
        }),
        case("checkpoint: last/ weights cut short", &["last"], {
            let r = r.clone();
            let resume = resume.clone();
            move |dir| {
                let run = r(dir);
                let weights = std::fs::read_dir(run.join("last"))
                    .unwrap()
                    .flatten()
                    .map(|e| e.path())
                    .find(|p| p.extension().is_some_and(|e| e == "safetensors"))
                    .unwrap();
                let bytes = std::fs::read(&weights).unwrap();
                std::fs::write(&weights, &bytes[..bytes.len() / 2]).unwrap();
                resume(&run)
            }
        }),
        case("eval: --wave 0", &["wave"], {
            let r = r.clone();
            move |dir| {
                let mut a = eval(&r(dir));
                a.extend(args(&["--wave", "0"]));
                a
            }
        }),
        case("eval: a policy of another task", &["task cube-drop", "observations are 10 wide", "observes 3"], {
            let r = r.clone();
            move |dir| args(&["eval", &s(&r(dir)), "--task", "cube-drop", "--episodes", "1", "--out", "out"])
        }),
    ];
    assert!(run_catalogue(cases) >= 9);
}
