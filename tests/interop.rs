//! Python's analytics tools read what wksp writes: `tests/interop/read_dataset.py` checks
//! datasets of a state and an image task, after each stage, with pyarrow, DuckDB and pandas
//! (installed by `.ci/run`), in the stored forms LeRobot's loader accepts; recorded rollouts
//! too.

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
