//! A dataset whose camera LeRobot stored as AV1 video (`data/golden/lerobot-video`, written by
//! `data/golden/make_lerobot_video.py` with LeRobot 0.4.4) reads like one with PNG frames: its
//! frames decode at their timestamps, close to what the script drew; a missing video file and a
//! span past the video's end are one-line errors naming the camera, the file and the episode.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{Array, Float64Array, RecordBatch};
use wksp_operators::core::batch;
use wksp_operators::dataset::Dataset;
use wksp_operators::vision::RgbImage;

const CAMERA: &str = "observation.images.global";
const VIDEO: &str = "videos/observation.images.global/chunk-000/file-000.mp4";

fn golden() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/golden/lerobot-video")
}

/// A copy of the golden dataset to break.
fn copy() -> (tempfile::TempDir, PathBuf) {
    fn walk(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap().flatten() {
            let target = to.join(e.file_name());
            if e.path().is_dir() { walk(&e.path(), &target) } else { std::fs::copy(e.path(), target).map(|_| ()).unwrap() }
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    walk(&golden(), &root);
    (dir, root)
}

#[test]
fn a_lerobot_video_camera_decodes_at_its_timestamps_like_image_frames() {
    let dataset = Dataset::open(&golden()).unwrap();
    let field = dataset.schema().field_with_name(CAMERA).unwrap().clone();
    assert_eq!(wksp_operators::core::schema::image_shape(&field), Some([64, 64, 3]), "a video feature reads as an image column");
    let expected: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(golden().join("expected.json")).unwrap()).unwrap();
    let episodes: Vec<RecordBatch> = dataset.read_episodes().collect::<Result<_, _>>().unwrap();
    assert_eq!(episodes.len(), 2);
    let mut worst = 0f64;
    for (e, frames) in episodes.iter().enumerate() {
        assert_eq!(frames.num_rows(), 10);
        let pngs = batch::png_rows(frames, CAMERA).unwrap();
        for (t, png) in pngs.iter().enumerate() {
            let image = RgbImage::from_png(png.unwrap(), "test").unwrap();
            assert_eq!((image.width, image.height), (64, 64));
            for c in 0..3 {
                let mean = image.pixels.iter().skip(c).step_by(3).map(|&v| v as f64).sum::<f64>() / 4096.0;
                let want = expected["mean_rgb"][e][t][c].as_f64().unwrap();
                worst = worst.max((mean - want).abs());
            }
        }
    }
    // AV1 at CRF 30 is lossy; a frame from the wrong time would be off by about 5 levels (the
    // square moves 4 of 64 columns a frame), a frame of the other episode by more.
    eprintln!("decoded frames' mean colour within {worst:.3} levels of 255 of the drawn frames'");
    assert!(worst < 2.0, "mean colour off by {worst} levels of 255");
}

#[test]
fn a_missing_or_short_video_is_one_line_naming_camera_file_and_episode() {
    let (_dir, root) = copy();
    std::fs::remove_file(root.join(VIDEO)).unwrap();
    let err = Dataset::open(&root).unwrap_err().to_string();
    assert!(err.contains(CAMERA) && err.contains(VIDEO) && err.contains("episode 0") && err.contains("does not exist") && !err.contains('\n'), "{err}");

    // Episode 1's span moved 0.5 s later: its last frames lie past the video's end.
    let (_dir, root) = copy();
    let table_path = root.join("meta/episodes/chunk-000/file-000.parquet");
    let table = {
        let file = std::fs::File::open(&table_path).unwrap();
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
        let batches: Vec<RecordBatch> = reader.collect::<Result<_, _>>().unwrap();
        arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap()
    };
    let name = format!("videos/{CAMERA}/from_timestamp");
    let (index, _) = table.schema().column_with_name(&name).unwrap();
    let from = table.column(index).as_any().downcast_ref::<Float64Array>().unwrap();
    let shifted = Float64Array::from_iter_values(from.values().iter().enumerate().map(|(r, &v)| if r == 1 { v + 0.5 } else { v }));
    let mut columns = table.columns().to_vec();
    columns[index] = Arc::new(shifted);
    let table = RecordBatch::try_new(table.schema(), columns).unwrap();
    let mut writer = parquet::arrow::ArrowWriter::try_new(std::fs::File::create(&table_path).unwrap(), table.schema(), None).unwrap();
    writer.write(&table).unwrap();
    writer.close().unwrap();
    let dataset = Dataset::open(&root).unwrap();
    let read: Vec<_> = dataset.read_episodes().collect();
    assert!(read[0].is_ok(), "episode 0 is untouched");
    let err = read[1].as_ref().unwrap_err().to_string();
    assert!(err.contains(CAMERA) && err.contains("file-000.mp4") && err.contains("episode 1") && err.contains("frame 5") && !err.contains('\n'), "{err}");
}

#[test]
fn demos_written_as_video_read_back_close_to_their_png_frames_and_a_killed_write_resumes() {
    use wksp_operators::dataset::writer::DatasetMeta;
    use wksp_operators::dataset::{DatasetWriter, StageRecord, WriterOptions};
    use wksp_operators::tasks::Task;
    use wksp_operators::tasks::cube_drop::{CubeDrop, CubeDropConfig};
    use wksp_operators::tasks::manipulation::StationConfig;

    let station = StationConfig { image_size: 32, wrist_camera: true, ..Default::default() };
    let task = CubeDrop::new(CubeDropConfig { target: 1, max_steps: 30, station }).unwrap();
    let demos: Vec<RecordBatch> = (0..3).map(|e| task.demonstrate(2, e).unwrap().frames).collect();
    let meta = || DatasetMeta {
        fps: task.fps(),
        robot_type: None,
        tasks: vec![task.description()],
        names: task.names(),
        stages: vec![StageRecord { stage: "collect".into(), config: serde_json::json!({}), fingerprint: "f".into() }],
    };
    // One episode per data file, so that each is committed as it is written.
    let options = WriterOptions { data_file_bytes: 1, video: true, ..WriterOptions::default() };
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    {
        let mut writer = DatasetWriter::create(&root, task.schema(), meta(), options).unwrap();
        for frames in &demos[..2] {
            writer.write_episode(frames).unwrap();
        }
        // Killed while encoding episode 2's video: a half-written file is left behind.
    }
    let orphan = dir.path().join("ds.partial/videos/observation.images.wrist/chunk-000/file-002.mp4");
    std::fs::create_dir_all(orphan.parent().unwrap()).unwrap();
    std::fs::write(&orphan, b"half a video").unwrap();
    let mut writer = DatasetWriter::create(&root, task.schema(), meta(), options).unwrap();
    assert_eq!(writer.committed().iter().map(|e| e.episode_index).collect::<Vec<_>>(), [0, 1]);
    assert!(!orphan.exists(), "a video of an uncommitted episode is discarded");
    writer.write_episode(&demos[2]).unwrap();
    let info = writer.finish().unwrap();
    assert_eq!(info.video_path.as_deref(), Some(wksp_operators::dataset::VIDEO_PATH_TEMPLATE));
    for camera in ["observation.images.global", "observation.images.wrist"] {
        let feature = &info.features[camera];
        assert_eq!((feature.dtype.as_str(), feature.shape.as_slice()), ("video", &[32i64, 32, 3][..]));
        assert_eq!(feature.info.as_ref().unwrap()["video.codec"], "h264");
        for file in 0..3 {
            let relative = format!("videos/{camera}/chunk-000/file-{file:03}.mp4");
            assert!(info.wksp_data_sha256.as_ref().unwrap().contains_key(&relative), "{relative} is hashed");
        }
    }

    let dataset = Dataset::open(&root).unwrap();
    let read: Vec<RecordBatch> = dataset.read_episodes().collect::<Result<_, _>>().unwrap();
    let mut worst = 0f64;
    for (got, want) in read.iter().zip(&demos) {
        let types = |b: &RecordBatch| b.schema().fields().iter().map(|f| (f.name().clone(), f.data_type().clone())).collect::<Vec<_>>();
        assert_eq!(types(got), types(want), "the frames read back in the writer's columns and types");
        for (i, field) in want.schema().fields().iter().enumerate() {
            let name = field.name();
            if name.starts_with("observation.images.") {
                for (a, b) in batch::png_rows(got, name).unwrap().iter().zip(batch::png_rows(want, name).unwrap()) {
                    let (a, b) = (RgbImage::from_png(a.unwrap(), "got").unwrap(), RgbImage::from_png(b.unwrap(), "want").unwrap());
                    let err = a.pixels.iter().zip(&b.pixels).map(|(&x, &y)| (x as f64 - y as f64).abs()).sum::<f64>() / a.pixels.len() as f64;
                    worst = worst.max(err);
                }
            } else if name != "index" {
                assert_eq!(got.column(i).as_ref(), want.column(i).as_ref(), "{name}");
            }
        }
    }
    eprintln!("H.264 frames within {worst:.2} levels of 255 (mean absolute error, worst frame) of their PNGs");
    // 5.9 at CRF 28 on these 32x32 frames; a frame of another step would be off by far more where the arm moves.
    assert!(worst < 8.0, "{worst}");
    // Odd frame sides cannot be stored as yuv420p video: refused before anything is written.
    let odd = CubeDrop::new(CubeDropConfig { target: 1, max_steps: 30, station: StationConfig { image_size: 33, ..Default::default() } }).unwrap();
    let err = DatasetWriter::create(&dir.path().join("odd"), odd.schema(), meta(), options).err().unwrap().to_string();
    assert!(err.contains("observation.images.global") && err.contains("even"), "{err}");
}
