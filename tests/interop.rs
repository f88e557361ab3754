//! Python's analytics tools read what wksp writes: `tests/interop/read_dataset.py` checks
//! datasets of a state and an image task, after each stage, with pyarrow, DuckDB and pandas
//! (installed by `.ci/run`), in the stored forms LeRobot's loader accepts; recorded rollouts
//! too.

use std::path::Path;
use std::process::Command;

#[test]
fn pyarrow_duckdb_and_pandas_read_the_dataset_as_info_json_describes_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let wksp = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_wksp")).args(args).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    wksp(&["collect", "--task", "point-goal", "--horizon", "32", "--episodes", "200", "--seed", "1", "--data-file-mb", "0.05", "--out", &d("demos")]);
    wksp(&["label", &d("demos"), "--false-positive-rate", "0.1", "--sample-rate", "2", "--out", &d("labels")]);
    wksp(&["events", &d("labels"), "--rule", "keyframe", "--out", &d("events")]);
    wksp(&["salient", &d("events"), "--max-size", "2", "--out", &d("salient")]);
    // An image task: one-number privileged columns, points, patch tokens.
    wksp(&["collect", "--task", "cube-drop", "--target", "1", "--image-size", "32", "--episodes", "2", "--seed", "5", "--out", &d("cd")]);
    wksp(&["tokenize", &d("cd"), "--out", &d("cd-tokens")]);
    wksp(&["label", &d("cd-tokens"), "--task", "cube-drop", "--out", &d("cd-labels")]);
    wksp(&["events", &d("cd-labels"), "--task", "cube-drop", "--out", &d("cd-events")]);
    wksp(&["point", &d("cd-events"), "--pointer", "oracle", "--task", "cube-drop", "--out", &d("cd-points")]);
    wksp(&["salient", &d("cd-points"), "--max-size", "4", "--out", &d("cd-salient")]);
    wksp(&["collect", "--task", "balance-bar", "--image-size", "32", "--max-steps", "10", "--episodes", "1", "--out", &d("bb")]);
    // Recorded rollouts: the task's frames plus eval.replan and the eval.outcome strings.
    wksp(&["train-policy", &d("bb"), "--method", "vanilla-dp", "--preset", "test", "--max-steps", "2", "--out", &d("bb-policy")]);
    std::fs::write(dir.path().join("bb.toml"), "[station]\nimage_size = 32\n").unwrap();
    wksp(&[
        "eval",
        &d("bb-policy"),
        "--task",
        "balance-bar",
        "--task-config",
        &d("bb.toml"),
        "--max-steps",
        "6",
        "--episodes",
        "2",
        "--out",
        &d("bb-eval"),
        "--record",
        &d("bb-rollouts"),
    ]);
    for dataset in ["demos", "events", "salient", "cd-salient", "bb", "bb-rollouts"] {
        let out = Command::new("python3")
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/interop/read_dataset.py"))
            .arg(d(dataset))
            .output()
            .expect("python3 runs (bash .ci/run installs pyarrow, duckdb and pandas)");
        assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    }
}

/// FFmpeg's prober reads the MP4s wksp writes (`tests/interop/ffprobe_videos.py`): a `--video`
/// collection's files (H.264, yuv420p, info.json's fps, size and frame count) and a `render
/// --mp4` episode. Skipped, with a line saying so, where ffprobe is not installed (`bash .ci/run`
/// installs Debian's ffmpeg).
#[test]
fn ffprobe_reads_the_videos_wksp_writes() {
    if !Command::new("ffprobe").arg("-version").output().is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: no ffprobe (apt-get install ffmpeg)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let wksp = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_wksp")).args(args).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    wksp(&["collect", "--task", "cube-drop", "--target", "1", "--image-size", "32", "--max-steps", "15", "--episodes", "2", "--video", "--out", &d("cv")]);
    wksp(&["render", &d("cv"), "--episode", "1", "--mp4", "--out", &d("e1.mp4")]);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/interop/ffprobe_videos.py");
    let frames = wksp::operators::dataset::Dataset::open(Path::new(&d("cv"))).unwrap().info().total_frames;
    let frames_of_1 = {
        let dataset = wksp::operators::dataset::Dataset::open(Path::new(&d("cv"))).unwrap();
        dataset.read_episodes().map(Result::unwrap).find(|b| wksp::operators::core::batch::episode_of(b).unwrap() == 1).unwrap().num_rows()
    };
    for args in [vec![d("cv")], vec!["--mp4".into(), d("e1.mp4"), frames_of_1.to_string()]] {
        let out = Command::new("python3").arg(script).args(&args).output().unwrap();
        let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert!(out.status.success() && text.contains("all ok"), "{args:?}: {text}");
    }
    assert!(frames > frames_of_1, "two episodes");
}
