//! End-to-end tests of the `wksp` binary: what a user types, and what the spine promises
//! (worker- and process-count independence, resume after a kill, clean event recovery, the
//! median rule's robustness, one-line errors for bad inputs).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use arrow::array::{Array, AsArray};
use wksp::operators::dataset::Dataset;
use wksp::operators::stages::events::report::EventReport;

fn wksp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_wksp")).args(args).output().expect("wksp runs")
}

fn ok(args: &[&str]) -> String {
    let out = wksp(args);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "wksp {args:?} failed:\n{}\n{stdout}", String::from_utf8_lossy(&out.stderr));
    stdout
}

fn fails(args: &[&str]) -> String {
    let out = wksp(args);
    assert!(!out.status.success(), "wksp {args:?} should fail");
    let stderr = String::from_utf8_lossy(&out.stderr).trim().to_string();
    assert_eq!(stderr.lines().count(), 1, "one line: {stderr}");
    stderr
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Every file of a dataset, relative path -> bytes.
fn files(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    fn walk(dir: &Path, root: &Path, out: &mut Vec<(PathBuf, Vec<u8>)>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            if e.path().is_dir() {
                walk(&e.path(), root, out);
            } else {
                out.push((e.path().strip_prefix(root).unwrap().to_path_buf(), std::fs::read(e.path()).unwrap()));
            }
        }
    }
    let mut out = Vec::new();
    walk(root, root, &mut out);
    out.sort();
    out
}

fn assert_same_dataset(a: &Path, b: &Path) {
    let (fa, fb) = (files(a), files(b));
    assert_eq!(fa.iter().map(|f| &f.0).collect::<Vec<_>>(), fb.iter().map(|f| &f.0).collect::<Vec<_>>());
    for ((name, x), (_, y)) in fa.iter().zip(&fb) {
        assert!(x == y, "{} differs between {} and {}", name.display(), a.display(), b.display());
    }
}

#[test]
fn collect_label_events_on_one_and_two_workers_write_identical_datasets() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    for w in ["1", "2"] {
        let out = ok(&[
            "collect",
            "--task",
            "point-goal",
            "--horizon",
            "16",
            "--episodes",
            "40",
            "--seed",
            "1",
            "--workers",
            w,
            "--out",
            s(&d(&format!("demos{w}"))),
        ]);
        assert!(out.contains("expert success: 40/40"), "{out}");
        ok(&[
            "label",
            s(&d(&format!("demos{w}"))),
            "--labeler",
            "oracle",
            "--false-positive-rate",
            "0.1",
            "--false-negative-rate",
            "0.1",
            "--workers",
            w,
            "--out",
            s(&d(&format!("labels{w}"))),
        ]);
        ok(&["events", s(&d(&format!("labels{w}"))), "--rule", "wksp", "--max-events", "1", "--workers", w, "--out", s(&d(&format!("events{w}")))]);
    }
    for stage in ["demos", "labels", "events"] {
        assert_same_dataset(&d(&format!("{stage}1")), &d(&format!("{stage}2")));
    }
    let info = ok(&["info", s(&d("events1"))]);
    assert!(info.contains("40 episodes, 640 frames") && info.contains("100.0% coverage") && info.contains("event.memory"), "{info}");
    // A rerun with the same pipeline is a no-op; another pipeline into the same output is refused.
    assert!(ok(&["events", s(&d("labels1")), "--rule", "wksp", "--max-events", "1", "--out", s(&d("events1"))]).contains("up to date"));
    let err = fails(&["events", s(&d("labels1")), "--rule", "keyframe", "--out", s(&d("events1"))]);
    assert!(err.contains("another pipeline"), "{err}");
}

#[test]
fn cube_drop_collects_identically_on_any_worker_count_and_renders_a_filmstrip() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    for w in ["1", "2"] {
        let out = ok(&[
            "collect",
            "--task",
            "cube-drop",
            "--target",
            "1",
            "--image-size",
            "32",
            "--wrist-camera",
            "--episodes",
            "3",
            "--seed",
            "2",
            "--workers",
            w,
            "--out",
            s(&d(&format!("cd{w}"))),
        ]);
        assert!(out.contains("expert success: 3/3"), "{out}");
    }
    assert_same_dataset(&d("cd1"), &d("cd2"));
    let info = ok(&["info", s(&d("cd1"))]);
    assert!(info.contains("observation.images.global    image    [32, 32, 3]") && info.contains("observation.images.wrist"), "{info}");
    let out = ok(&["render", s(&d("cd1")), "--episode", "2", "--out", s(&d("film.png"))]);
    assert!(out.contains("frames of episode 2"), "{out}");
    let png = std::fs::read(d("film.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let err = fails(&["render", s(&d("cd1")), "--episode", "9", "--out", s(&d("x.png"))]);
    assert!(err.contains("no episode 9"), "{err}");
    // Labels over time: one event per placed cube (target 1), drawn as a PNG.
    ok(&["label", s(&d("cd1")), "--sample-rate", "5", "--out", s(&d("labels"))]);
    ok(&["events", s(&d("labels")), "--rule", "wksp", "--min-event-separation-steps", "20", "--max-events", "5", "--out", s(&d("events"))]);
    let out = ok(&["plot", "events", s(&d("events")), "--episode", "1", "--out", s(&d("events.png"))]);
    assert!(out.contains(", 1 events ->"), "{out}");
    assert_eq!(&std::fs::read(d("events.png")).unwrap()[1..4], b"PNG");
    let err = fails(&["plot", "events", s(&d("cd1")), "--out", s(&d("y.png"))]);
    assert!(err.contains("no boolean column 'label.event'"), "{err}");
    // The task is also the policies' evaluation environment: same observation and action.
    ok(&["train-policy", s(&d("cd1")), "--method", "vanilla-dp", "--preset", "test", "--max-steps", "2", "--out", s(&d("policy"))]);
    // A VanillaDP policy on the state exports as a LeRobot pretrained_model directory
    // (tests/interop/lerobot_policy.py checks it with LeRobot itself).
    let out = ok(&["export-policy", s(&d("policy")), "--lerobot", s(&d("lerobot-policy"))]);
    assert!(out.contains("observation.state 9 and observation.environment_state 1 components"), "{out}");
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("lerobot-policy/config.json")).unwrap()).unwrap();
    assert_eq!((config["type"].as_str(), config["n_obs_steps"].as_u64(), config["noise_scheduler_type"].as_str()), (Some("diffusion"), Some(2), Some("DDIM")));
    let header = |path: &Path| -> serde_json::Value {
        let bytes = std::fs::read(path).unwrap();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        serde_json::from_slice(&bytes[8..8 + n]).unwrap()
    };
    let weights = header(&d("lerobot-policy/model.safetensors"));
    let names: Vec<&String> = weights.as_object().unwrap().keys().filter(|k| *k != "__metadata__").collect();
    assert!(names.len() > 100 && names.iter().all(|k| k.starts_with("diffusion.unet.")), "{names:?}");
    let stats = header(&d("lerobot-policy/policy_preprocessor_step_3_normalizer_processor.safetensors"));
    for key in ["observation.state.min", "observation.environment_state.max", "action.min"] {
        assert!(stats.get(key).is_some(), "{key} in {stats}");
    }
    assert!(header(&d("lerobot-policy/wksp_reference.safetensors")).get("sample").is_some());
    let evaluated = ok(&[
        "eval",
        s(&d("policy")),
        "--task",
        "cube-drop",
        "--target",
        "1",
        "--max-steps",
        "30",
        "--episodes",
        "2",
        "--out",
        s(&d("eval")),
        "--record",
        s(&d("rollouts")),
    ]);
    assert!(evaluated.contains("success") && evaluated.contains("/2"), "{evaluated}");
    assert!(evaluated.contains("2 rollouts, 60 frames"), "30 steps each: {evaluated}");
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("eval").join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["episodes"], 2, "{summary}");
    // The recorded rollouts are a dataset like the demonstrations, with the outcome per frame.
    let info = ok(&["info", s(&d("rollouts"))]);
    assert!(info.contains("observation.images.global") && info.contains("eval.outcome") && info.contains("eval.replan"), "{info}");
    let out = ok(&["render", s(&d("rollouts")), "--episode", "1", "--out", s(&d("rollout.png"))]);
    assert!(out.contains("frames of episode 1"), "{out}");
    // An existing recording is refused before any rollout runs.
    let err = fails(&["eval", s(&d("policy")), "--task", "cube-drop", "--episodes", "1", "--out", s(&d("eval2")), "--record", s(&d("rollouts"))]);
    assert!(err.contains("already holds a dataset") && !d("eval2").exists(), "{err}");
}

#[test]
fn a_video_dataset_is_decoded_by_every_worker_and_tokenizes_the_same_on_any_worker_count() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    ok(&["collect", "--task", "cube-drop", "--target", "1", "--image-size", "32", "--max-steps", "12", "--episodes", "5", "--video", "--out", s(&d("cv"))]);
    // Each worker decodes its own share of the episodes' videos; the output is the same bytes.
    ok(&["tokenize", s(&d("cv")), "--workers", "1", "--out", s(&d("t1"))]);
    ok(&["tokenize", s(&d("cv")), "--workers", "2", "--out", s(&d("t2"))]);
    assert_same_dataset(&d("t1"), &d("t2"));
    let out = ok(&["render", s(&d("cv")), "--episode", "3", "--out", s(&d("e3.png"))]);
    assert!(out.contains("episode 3"), "{out}");
}

#[test]
fn a_pipeline_file_runs_as_one_dataflow_on_any_worker_count() {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = dir.path().join("p.toml");
    std::fs::write(
        &pipeline,
        "output = 'unused'\n[source]\nkind = 'collect'\ntask = 'point-goal'\nhorizon = 12\nepisodes = 30\nseed = 4\n\
         [[stages]]\nstage = 'label'\nlabeler = 'oracle'\nfalse_positive_rate = 0.2\nsample_rate = 2\n\
         [[stages]]\nstage = 'events'\nrule = 'keyframe'\ncooldown = 3\nmax_events = 2\n",
    )
    .unwrap();
    for w in ["1", "2"] {
        ok(&["run", s(&pipeline), "--workers", w, "--out", s(&dir.path().join(format!("out{w}")))]);
    }
    assert_same_dataset(&dir.path().join("out1"), &dir.path().join("out2"));
    let ds = Dataset::open(&dir.path().join("out1")).unwrap();
    assert_eq!(ds.info().wksp_stages.iter().map(|s| s.stage.as_str()).collect::<Vec<_>>(), ["collect", "label", "events"]);
}

#[test]
fn info_into_a_closed_pipe_is_not_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    ok(&["collect", "--task", "point-goal", "--horizon", "8", "--episodes", "3", "--out", s(&data)]);
    // As `wksp info D | head -0`: the reader is gone before anything is written.
    let mut child = Command::new(env!("CARGO_BIN_EXE_wksp"))
        .args(["info", s(&data)])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn two_processes_write_the_same_dataset_as_one() {
    let dir = tempfile::tempdir().unwrap();
    let single = dir.path().join("single");
    ok(&["collect", "--task", "point-goal", "--horizon", "10", "--episodes", "25", "--seed", "9", "--out", s(&single)]);
    let multi = dir.path().join("multi");
    let hostfile = dir.path().join("hosts");
    // Both processes prove the same secret to each other before any frame flows.
    let spawn = |p: &str| {
        Command::new(env!("CARGO_BIN_EXE_wksp"))
            .env("WKSP_CLUSTER_SECRET", "two-processes")
            .args([
                "collect",
                "--task",
                "point-goal",
                "--horizon",
                "10",
                "--episodes",
                "25",
                "--seed",
                "9",
                "-n",
                "2",
                "-p",
                p,
                "--hostfile",
                s(&hostfile),
                "--out",
                s(&multi),
            ])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    // Ports below Linux's ephemeral range (32768..) so the client sockets of tests running
    // beside this one cannot hold them. A port taken between the probe and the bind fails that
    // process, and its peer gives up at its connect deadline, so a try is retried on another
    // pair.
    let bindable = |port: u16| std::net::TcpListener::bind(("127.0.0.1", port)).is_ok();
    let mut last = String::new();
    for attempt in 0..8u32 {
        let base = 20000 + ((std::process::id() + attempt * 1543) % 12000) as u16;
        if !bindable(base) || !bindable(base + 1) {
            continue;
        }
        std::fs::write(&hostfile, format!("localhost:{base}\nlocalhost:{}\n", base + 1)).unwrap();
        let mut children = [spawn("0"), spawn("1")];
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
        let mut statuses = [None, None];
        while statuses.iter().any(Option::is_none) && std::time::Instant::now() < deadline {
            for (child, status) in children.iter_mut().zip(&mut statuses) {
                if status.is_none() {
                    *status = child.try_wait().unwrap();
                }
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        if statuses.iter().all(|s| s.is_some_and(|s| s.success())) {
            assert_same_dataset(&single, &multi);
            return;
        }
        last.clear();
        for mut child in children {
            let _ = child.kill();
            let output = child.wait_with_output().unwrap();
            last.push_str(&String::from_utf8_lossy(&output.stderr));
        }
        let _ = std::fs::remove_dir_all(&multi);
    }
    panic!("no free port pair in 8 tries: {last}");
}

#[test]
fn a_cluster_process_with_a_wrong_secret_stops_with_one_line_and_its_peer_at_the_deadline() {
    let dir = tempfile::tempdir().unwrap();
    let hostfile = dir.path().join("hosts");
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let spare = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    std::fs::write(&hostfile, format!("127.0.0.1:{port}\n127.0.0.1:{}\n", spare.local_addr().unwrap().port())).unwrap();
    drop((listener, spare));
    let spawn = |p: &str, secret: &str| {
        Command::new(env!("CARGO_BIN_EXE_wksp"))
            .env("WKSP_CLUSTER_SECRET", secret)
            .args(["collect", "--task", "point-goal", "--horizon", "10", "--episodes", "4", "-n", "2", "-p", p, "--hostfile", s(&hostfile)])
            .args(["--connect-timeout", "3", "--out", s(&dir.path().join("out"))])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let start = std::time::Instant::now();
    let zero = spawn("0", "right");
    std::thread::sleep(std::time::Duration::from_millis(300));
    let one = spawn("1", "wrong").wait_with_output().unwrap();
    let one_err = String::from_utf8_lossy(&one.stderr);
    assert!(!one.status.success() && one_err.contains("refused this process") && one_err.contains("WKSP_CLUSTER_SECRET"), "{one_err}");
    assert!(!one_err.contains("panicked"), "{one_err}");
    let zero = zero.wait_with_output().unwrap();
    let zero_err = String::from_utf8_lossy(&zero.stderr);
    assert!(!zero.status.success() && zero_err.contains("process 1 did not connect within 3 s"), "{zero_err}");
    assert!(zero_err.contains("refused a connection") && !zero_err.contains("panicked"), "{zero_err}");
    assert!(start.elapsed() < std::time::Duration::from_secs(20));
    assert!(!dir.path().join("out").join("meta").exists(), "nothing was committed");
}

#[test]
fn tokenize_and_openai_labeling_killed_midway_resume_without_asking_twice() {
    use wksp::operators::stages::label::openai::mock::{MockVlm, MockVlmConfig};
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    ok(&["collect", "--task", "cube-drop", "--target", "1", "--image-size", "32", "--episodes", "4", "--seed", "3", "--out", s(&d("demos"))]);
    ok(&["tokenize", s(&d("demos")), "--backbone", "builtin", "--out", s(&d("tokens"))]);
    let info = ok(&["info", s(&d("tokens"))]);
    assert!(info.contains("tokens.global") && info.contains("[16, 64]"), "{info}");
    // A Hugging Face DINOv2 directory (the tiny golden model): 32x32 frames resize to 24x24, 6x6 patches of 32.
    let dino = concat!(env!("CARGO_MANIFEST_DIR"), "/data/golden/dinov2-tiny");
    ok(&["tokenize", s(&d("demos")), "--backbone", &format!("dinov2:{dino}"), "--out", s(&d("dino"))]);
    assert!(ok(&["info", s(&d("dino"))]).contains("[36, 32]"));
    let err = fails(&["tokenize", s(&d("demos")), "--backbone", "dinov3:/no/such/dir", "--out", s(&d("bad"))]);
    assert!(err.contains("/no/such/dir/config.json"), "{err}");
    let err = fails(&["tokenize", s(&d("demos")), "--backbone", "resnet", "--out", s(&d("bad"))]);
    assert!(err.contains("unknown backbone 'resnet'"), "{err}");
    let server = MockVlm::start(MockVlmConfig { delay_ms: 10, ..Default::default() }).unwrap();
    let args = |cache: &Path, out: &Path| -> Vec<String> {
        [
            "label",
            s(&d("demos")),
            "--labeler",
            "openai",
            "--endpoint",
            server.url(),
            "--model",
            "mock",
            "--prompts",
            "cube-drop",
            "--max-in-flight",
            "8",
            "--cache-dir",
            s(cache),
            "--out",
            s(out),
        ]
        .iter()
        .map(|a| a.to_string())
        .collect()
    };
    let reference = args(&d("cache-ref"), &d("reference"));
    ok(&reference.iter().map(String::as_str).collect::<Vec<_>>());
    let frames = Dataset::open(&d("reference")).unwrap().info().total_frames;
    let asked_for_reference = server.stats().answered.lock().unwrap().values().sum::<u64>() as usize;
    assert_eq!(asked_for_reference, frames, "one request per frame");
    server.stats().answered.lock().unwrap().clear();
    let killed = args(&d("cache"), &d("killed"));
    let mut child =
        Command::new(env!("CARGO_BIN_EXE_wksp")).args(&killed).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let cached = || walk(&d("cache")).into_iter().filter(|p| p.extension().is_some_and(|e| e == "json")).count();
    let start = std::time::Instant::now();
    while cached() < frames / 3 && start.elapsed().as_secs() < 60 {
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let before_resume = cached();
    assert!(before_resume < frames && !d("killed/meta/info.json").exists(), "killed midway: {before_resume} of {frames}");
    ok(&killed.iter().map(String::as_str).collect::<Vec<_>>());
    assert_same_dataset(&d("reference"), &d("killed"));
    let answered = server.stats().answered.lock().unwrap().clone();
    assert_eq!(answered.len(), frames, "every frame asked");
    // Only requests in flight at the kill (at most 8) were never cached, and are asked again.
    let twice = answered.values().filter(|&&n| n == 2).count();
    assert!(twice <= 8 && answered.values().all(|&n| n <= 2), "{twice} asked twice");
    assert_eq!(answered.values().sum::<u64>() as usize, frames + twice);
    // The cache is bounded on demand: least recently used replies go first.
    let pruned = ok(&["cache-prune", s(&d("cache-ref")), "--max-mb", "0"]);
    assert!(pruned.contains(&format!("kept 0 replies (0.0 MB), removed {frames}")), "{pruned}");
    assert!(fails(&["cache-prune", s(&d("cache-ref")), "--max-mb", "-1"]).contains("--max-mb"));
    // Two timely workers, each with its own server: both are used, and the labels are the same.
    let other = MockVlm::start(MockVlmConfig::default()).unwrap();
    let config = d("workers.toml");
    std::fs::write(
        &config,
        format!(
            "labeler = \"openai\"\n[client]\nworker_endpoints = [[\"{}\"], [\"{}\"]]\nmodel = \"mock\"\ncache_dir = \"{}\"\n[prompts]\ntask = \"cube-drop\"\n",
            server.url(),
            other.url(),
            s(&d("cache-workers"))
        ),
    )
    .unwrap();
    let before = server.stats().requests.load(std::sync::atomic::Ordering::SeqCst);
    ok(&["label", s(&d("demos")), "--config", s(&config), "--workers", "2", "--out", s(&d("two-workers"))]);
    let (first, second) =
        (server.stats().requests.load(std::sync::atomic::Ordering::SeqCst) - before, other.stats().requests.load(std::sync::atomic::Ordering::SeqCst));
    assert!(first > 0 && second > 0 && (first + second) as usize == frames, "{first} + {second} requests for {frames} frames");
    assert_same_dataset(&d("reference"), &d("two-workers"));
}

#[test]
fn an_image_encoder_trains_on_patch_tokens_and_rolls_out_with_its_backbone() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    ok(&["collect", "--task", "cube-drop", "--target", "1", "--image-size", "32", "--episodes", "6", "--seed", "5", "--out", s(&d("demos"))]);
    ok(&["tokenize", s(&d("demos")), "--out", s(&d("tokens"))]);
    // The paper's CubeDrop labeling parameters (appendix C), flags over them.
    ok(&["label", s(&d("tokens")), "--labeler", "oracle", "--task", "cube-drop", "--out", s(&d("labels"))]);
    ok(&["events", s(&d("labels")), "--task", "cube-drop", "--max-events", "1", "--out", s(&d("events"))]);
    ok(&["point", s(&d("events")), "--pointer", "oracle", "--task", "cube-drop", "--out", s(&d("points"))]);
    let stages = Dataset::open(&d("points")).unwrap().info().wksp_stages.clone();
    let config = |stage: &str| stages.iter().find(|s| s.stage == stage).unwrap().config.clone();
    assert_eq!(config("label")["oracle"]["sample_rate"], 5, "{:?}", config("label"));
    assert_eq!(config("events")["wksp"], serde_json::json!({"min_event_separation_steps": 20, "max_events": 1}));
    assert_eq!(config("point")["tracking_interval"], 2);
    ok(&["events", s(&d("labels")), "--task", "drawer-recall", "--rule", "keyframe", "--out", s(&d("keyframes"))]);
    let keyframe = Dataset::open(&d("keyframes")).unwrap().info().wksp_stages.last().unwrap().config.clone();
    assert_eq!(keyframe["keyframe"], serde_json::json!({"cooldown": 1300, "ignore_before": 100, "sample_rate": 15, "max_events": 1}));
    let err = fails(&["events", s(&d("labels")), "--task", "point-goal", "--out", s(&d("bad"))]);
    assert!(err.contains("--task point-goal"), "{err}");
    ok(&["salient", s(&d("points")), "--max-size", "2", "--out", s(&d("salient"))]);
    let enc = d("encoder");
    let trained = ok(&[
        "train-encoder",
        s(&d("salient")),
        "--tokens",
        "tokens.global",
        "--supervision",
        "patch",
        "--proprio-dims",
        "10",
        "--preset",
        "test",
        "--max-steps",
        "4",
        "--out",
        s(&enc),
    ]);
    assert!(trained.contains("4 steps on 6 episodes"), "{trained}");
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(enc.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["model"]["observation"], serde_json::json!({"kind": "patches", "patches": 16, "dim": 64}));
    assert_eq!(config["input"]["tokenizer"]["camera"], "observation.images.global", "{config}");
    let err = fails(&["train-encoder", s(&d("salient")), "--tokens", "tokens.wrist", "--preset", "test", "--out", s(&d("bad"))]);
    assert!(err.contains("tokens.wrist") && err.contains("episode 0"), "{err}");
    let err = fails(&["train-encoder", s(&d("salient")), "--tokens", "tokens.global", "--supervision", "pixels", "--preset", "test", "--out", s(&d("bad"))]);
    assert!(err.contains("pixels"), "{err}");
    // One episode as a Rerun recording: frames, points, salient boxes, and the encoder's view.
    let viewed = ok(&["view", s(&d("salient")), "--episode", "1", "--encoder", s(&enc), "--out", s(&d("view/salient.rrd"))]);
    for entity in ["cameras/global/vlm_points", "cameras/global/salient", "workspace/slot_probability", "workspace/principal_components", "vlm/event"] {
        assert!(viewed.contains(entity), "{entity}: {viewed}");
    }
    assert!(!d("view/salient.rrd.tmp").exists());
    rerun_reads(&d("view/salient.rrd"), &d("salient"), 1, &["workspace/slot_probability", "workspace/principal_components"]);
    ok(&["encode", s(&d("salient")), "--run", s(&enc), "--out", s(&d("encoded"))]);
    ok(&["train-policy", s(&d("encoded")), "--method", "wksp", "--proprio-dims", "10", "--preset", "test", "--max-steps", "2", "--out", s(&d("policy"))]);
    let err = fails(&["export-policy", s(&d("policy")), "--lerobot", s(&d("lerobot"))]);
    assert!(err.contains("no LeRobot counterpart"), "{err}");
    let run: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("policy/config.json")).unwrap()).unwrap();
    assert_eq!(run["conditioning"]["proprio_dims"], 10, "the whole pose beside w_t");
    std::fs::write(d("task.toml"), "target = 1\n[station]\nimage_size = 32\n").unwrap();
    let eval = |config: &str, out: &str| -> Vec<String> {
        ["eval", s(&d("policy")), "--task", "cube-drop", "--task-config", config, "--max-steps", "12", "--episodes", "2", "--out", out]
            .iter()
            .map(|a| a.to_string())
            .collect()
    };
    let record = |out: &str, rollouts: &Path, workers: &str| -> String {
        let mut args = eval(s(&d("task.toml")), out);
        args.extend(["--wave", "1", "--workers", workers, "--record", s(rollouts)].map(String::from));
        ok(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let evaluated = record(s(&d("eval")), &d("rollouts"), "1");
    assert!(evaluated.contains("/2") && evaluated.contains("2 rollouts, 24 frames"), "{evaluated}");
    // Two workers, one wave each: the same recording byte for byte, and the same results.
    record(s(&d("eval-2w")), &d("rollouts-2w"), "2");
    assert_same_dataset(&d("rollouts"), &d("rollouts-2w"));
    let outcomes = |dir: &str| std::fs::read_to_string(d(dir).join("summary.json")).unwrap().lines().filter(|l| !l.contains("replan_ms")).collect::<String>();
    assert_eq!(outcomes("eval"), outcomes("eval-2w"));
    // The first rollout of each outcome as a captioned MP4, and a recorded episode as one.
    let mut filmed = eval(s(&d("task.toml")), s(&d("eval-videos")));
    filmed.extend(["--videos", "1"].map(String::from));
    ok(&filmed.iter().map(String::as_str).collect::<Vec<_>>());
    let videos: Vec<PathBuf> = std::fs::read_dir(d("eval-videos/videos")).unwrap().flatten().map(|e| e.path()).collect();
    let classes: std::collections::BTreeSet<String> =
        videos.iter().map(|p| p.file_name().unwrap().to_str().unwrap().split("-episode-").next().unwrap().to_string()).collect();
    assert_eq!(videos.len(), classes.len(), "one video per outcome class: {videos:?}");
    let at = wksp::operators::Location::default();
    let frames = wksp::operators::dataset::video::decode_frames(&videos[0], &(0..12).map(|t| t as f64 / 20.0).collect::<Vec<_>>(), &at).unwrap();
    assert_eq!((frames.len(), frames[0].width), (12, 160), "12 steps, each 32 pixels scaled 4 times (and the caption's width)");
    let out = ok(&["render", s(&d("rollouts")), "--episode", "1", "--mp4", "--out", s(&d("rollout1.mp4"))]);
    // A recorded rollout's own tokens and slot probabilities, without the encoder run.
    let viewed = ok(&["view", s(&d("rollouts")), "--episode", "1", "--out", s(&d("view/rollout.rrd"))]);
    assert!(viewed.contains("eval/outcome") && viewed.contains("workspace/slot_probability"), "{viewed}");
    rerun_reads(&d("view/rollout.rrd"), &d("rollouts"), 1, &["workspace/slot_probability", "workspace/principal_components", "eval/replan"]);
    assert!(out.contains("12 frames of episode 1"), "{out}");
    let err = fails(&["eval", s(&d("policy")), "--task", "point-goal", "--horizon", "8", "--episodes", "1", "--videos", "1", "--out", s(&d("pg-videos"))]);
    assert!(err.contains("no camera"), "{err}");
    // The recording holds the encoder's token and its decoder's slot probabilities per step.
    let info = ok(&["info", s(&d("rollouts"))]);
    assert!(info.contains("workspace.token") && info.contains("workspace.slot_probability"), "{info}");
    let stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("rollouts").join("meta/stats.json")).unwrap()).unwrap();
    let p = &stats["workspace.slot_probability"];
    let in_unit = |v: &serde_json::Value| v.as_array().unwrap().iter().all(|x| (0.0..=1.0).contains(&x.as_f64().unwrap()));
    assert!(in_unit(&p["min"]) && in_unit(&p["max"]), "{p}");
    // Frames of another size give another patch grid than the encoder's.
    std::fs::write(d("task64.toml"), "target = 1\n").unwrap();
    let err = fails(&eval(s(&d("task64.toml")), s(&d("eval64"))).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("[64, 64]") && err.contains("[16, 64]"), "{err}");
    // A baseline trained on the image features (`extra` flags), then rolled out in closed loop:
    // its run config.
    let baseline = |method: &str, dir: &str, extra: &[&str]| {
        let (tokens, out, eval_out, task) = (d("tokens"), d(dir), d(&format!("eval-{dir}")), d("task.toml"));
        let mut args = vec!["train-policy", s(&tokens), "--method", method, "--image-features", "tokens.global"];
        args.extend(extra);
        args.extend(["--preset", "test", "--max-steps", "2", "--out", s(&out)]);
        ok(&args);
        let eval = ["eval", s(&out), "--task", "cube-drop", "--task-config", s(&task), "--max-steps", "12", "--episodes", "2", "--out", s(&eval_out)];
        let evaluated = ok(&eval);
        assert!(evaluated.contains("/2"), "{evaluated}");
        serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap()
    };
    // It sees each frame's mean patch token beside the state.
    let run = baseline("vanilla-dp", "vanilla", &[]);
    assert_eq!((run["conditioning"]["obs_dim"].clone(), run["normalizers"]["image"]["min"].as_array().map(Vec::len)), (74.into(), Some(64)), "{run}");
    assert_eq!(run["training"]["image"]["tokenizer"]["camera"], "observation.images.global");
    // With --image-pooler it pools each observed frame's patch tokens (HistoryDP: each of its
    // strided frames) by a pooler trained with it instead.
    let run = baseline("history-dp", "pooled", &["--image-pooler", "16"]);
    assert_eq!(run["conditioning"]["image_pooler"], serde_json::json!({ "dim": 16, "heads": 4 }), "{run}");
    assert_eq!((run["conditioning"]["obs_dim"].clone(), run["normalizers"]["image"]["min"].as_array().map(Vec::len)), (10.into(), Some(64)), "{run}");
    let weights = candle_core::safetensors::load(d("pooled/model.safetensors"), &candle_core::Device::Cpu).unwrap();
    assert_eq!(weights["image_pooler.obs_proj.weight"].dims(), [16, 64]);
    let err = fails(&["train-policy", s(&d("encoded")), "--method", "wksp", "--image-features", "tokens.global", "--preset", "test", "--out", s(&d("bad"))]);
    assert!(err.contains("image features are for the baselines"), "{err}");
}

/// Checks a `wksp view` recording with Rerun's own reader (`tests/interop/rerun_view.py`) where
/// the Python SDK is installed (`bash .ci/run` installs it); says so and skips otherwise.
fn rerun_reads(rrd: &Path, dataset: &Path, episode: i64, expect: &[&str]) {
    let python = std::env::var("WKSP_RERUN_PYTHON").unwrap_or_else(|_| "python3".into());
    if !std::process::Command::new(&python).args(["-c", "import rerun"]).output().is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: {python} has no rerun-sdk (pip install -r tests/interop/requirements-rerun.txt)");
        return;
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/interop/rerun_view.py");
    let mut command = std::process::Command::new(&python);
    command.args([script, s(rrd), s(dataset), &episode.to_string()]);
    for entity in expect {
        command.args(["--expect", entity]);
    }
    let out = command.output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && text.contains("all ok"), "{text}");
}

/// Every file under `root`.
fn walk(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir(root) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() { out.extend(walk(&p)) } else { out.push(p) }
        }
    }
    out
}

#[test]
fn a_killed_collection_resumes_to_the_same_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let args = |out: &Path| -> Vec<String> {
        ["collect", "--task", "point-goal", "--horizon", "64", "--episodes", "6000", "--seed", "2", "--data-file-mb", "0.05", "--out", s(out)]
            .iter()
            .map(|a| a.to_string())
            .collect()
    };
    let reference = dir.path().join("reference");
    ok(&args(&reference).iter().map(String::as_str).collect::<Vec<_>>());
    let out = dir.path().join("killed");
    let mut child =
        Command::new(env!("CARGO_BIN_EXE_wksp")).args(args(&out)).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let progress = dir.path().join("killed.partial/progress.json");
    let start = std::time::Instant::now();
    // Kill once the writer has closed at least two files.
    while start.elapsed().as_secs() < 60 {
        let closed = std::fs::read_to_string(&progress)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .map_or(0, |p| p["files"].as_array().map_or(0, Vec::len));
        if closed >= 2 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!out.join("meta/info.json").exists(), "killed before finishing: no complete dataset");
    let resumed = ok(&args(&out).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(resumed.contains("resumed after"), "{resumed}");
    assert_same_dataset(&reference, &out);
}

#[test]
fn oracle_events_recover_t_s_exactly_and_the_median_rule_beats_rising_edges_under_noise() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    ok(&["collect", "--task", "point-goal", "--horizon", "32", "--episodes", "200", "--seed", "1", "--out", s(&d("demos"))]);
    ok(&["label", s(&d("demos")), "--labeler", "oracle", "--out", s(&d("clean"))]);
    ok(&["events", s(&d("clean")), "--rule", "wksp", "--out", s(&d("clean-wksp"))]);
    let clean = EventReport::of_dataset(&Dataset::open(&d("clean-wksp")).unwrap()).unwrap();
    assert_eq!((clean.exact, clean.truth_events, clean.spurious()), (200, 200, 0));

    ok(&[
        "label",
        s(&d("demos")),
        "--false-positive-rate",
        "0.1",
        "--false-negative-rate",
        "0.1",
        "--sample-rate",
        "1",
        "--seed",
        "7",
        "--out",
        s(&d("noisy")),
    ]);
    ok(&["events", s(&d("noisy")), "--rule", "wksp", "--min-event-separation-steps", "8", "--max-events", "1", "--out", s(&d("noisy-wksp"))]);
    ok(&["events", s(&d("noisy")), "--rule", "keyframe", "--cooldown", "1", "--max-events", "1", "--out", s(&d("noisy-keyframe"))]);
    let wksp = EventReport::of_dataset(&Dataset::open(&d("noisy-wksp")).unwrap()).unwrap();
    let keyframe = EventReport::of_dataset(&Dataset::open(&d("noisy-keyframe")).unwrap()).unwrap();
    assert!(wksp.mean_penalized_error() < keyframe.mean_penalized_error(), "wksp {} vs keyframe {}", wksp.render(), keyframe.render());
}

#[test]
fn bad_inputs_fail_with_one_line_naming_what_and_where() {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    ok(&["collect", "--task", "point-goal", "--horizon", "8", "--episodes", "3", "--out", s(&demos)]);
    // A stage that needs a column the input lacks.
    let err = fails(&["events", s(&demos), "--out", s(&dir.path().join("e"))]);
    assert!(err.contains("label.event") && err.contains("wksp label"), "{err}");
    // Invalid settings.
    let err = fails(&["collect", "--task", "point-goal", "--horizon", "3", "--episodes", "1", "--out", s(&dir.path().join("x"))]);
    assert!(err.contains("horizon"), "{err}");
    let err = fails(&["label", s(&demos), "--false-positive-rate", "1.5", "--out", s(&dir.path().join("y"))]);
    assert!(err.contains("false_positive_rate"), "{err}");
    let err = fails(&["events", s(&demos), "--rule", "wksp", "--cooldown", "3", "--out", s(&dir.path().join("z"))]);
    assert!(err.contains("--cooldown"), "{err}");
    // A truncated data file.
    let file = demos.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() - 20]).unwrap();
    let err = fails(&["label", s(&demos), "--out", s(&dir.path().join("l"))]);
    assert!(err.contains("file-000.parquet"), "{err}");
}

#[test]
fn config_files_set_defaults_that_flags_override() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("collect.toml");
    std::fs::write(&config, "task = 'point-goal'\nhorizon = 9\nepisodes = 5\nseed = 3\n").unwrap();
    ok(&["collect", "--config", s(&config), "--episodes", "7", "--out", s(&dir.path().join("d"))]);
    let ds = Dataset::open(&dir.path().join("d")).unwrap();
    assert_eq!((ds.info().total_episodes, ds.info().total_frames), (7, 63));
    std::fs::write(&config, "task = 'point-goal'\nhorizn = 9\n").unwrap();
    let err = fails(&["collect", "--config", s(&config), "--out", s(&dir.path().join("e"))]);
    assert!(err.contains("collect.toml") && err.contains("horizn"), "{err}");
}

#[test]
fn the_point_goal_experiment_writes_its_report_and_a_rerun_reuses_every_cell() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tiny.toml");
    // Tiny on purpose: this checks the plumbing (datasets, encoder, policies, rollouts, report,
    // plot, resume), not the success rates (operators/tests/policy.rs and the quick preset do).
    std::fs::write(
        &config,
        "demos = [12]\nmethods = [\"keyframe\", \"wksp\"]\n[encoder]\nmax_steps = 4\neval_every = 2\n[policy]\nmax_steps = 3\n[eval]\nepisodes = 5\n",
    )
    .unwrap();
    let out = dir.path().join("exp");
    let first = ok(&["experiment", "point-goal", "--preset", "test", "--config", s(&config), "--out", s(&out)]);
    assert!(first.contains("| 8 | 12 |"), "{first}");
    for file in [
        "report.json",
        "report.md",
        "success_vs_horizon.png",
        "L8-N12/wksp/eval/episodes.parquet",
        "L8-N12/keyframe/policy/model.safetensors",
        "L8-N12/encoder/model.safetensors",
    ] {
        assert!(out.join(file).exists(), "{file} missing");
    }
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let cells = report["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 2);
    assert_eq!(cells[1]["method"], "wksp");
    assert_eq!(cells[1]["eval"]["episodes"], 5);
    assert_eq!(cells[1]["training_steps"], 3 + 4, "policy steps plus encoder steps");
    let png = std::fs::read(out.join("success_vs_horizon.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let again = ok(&["experiment", "point-goal", "--preset", "test", "--config", s(&config), "--out", s(&out)]);
    assert_eq!(again.matches("reused").count(), 2, "{again}");
    // `wksp plot attention` on the salient sets: a row per offset around the salient step, each
    // layer's relative attention positive; with clean labels the salient step is PointGoal's
    // one-frame event. A window wider than every episode is refused by name.
    let figure = dir.path().join("attention.png");
    let (salient, encoder) = (out.join("L8-N12/demos-wksp"), out.join("L8-N12/encoder"));
    let drawn = ok(&["plot", "attention", s(&salient), "--encoder", s(&encoder), "--episodes", "3", "--window", "2", "--out", s(&figure)]);
    assert!(drawn.contains("2 layers over 3 episodes") && std::fs::read(&figure).unwrap().starts_with(b"\x89PNG"), "{drawn}");
    let csv = std::fs::read_to_string(figure.with_extension("csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next().unwrap(), "offset,layer_0,layer_0_raw,layer_1,layer_1_raw,event_share");
    let rows: Vec<Vec<f64>> = lines.map(|r| r.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    assert_eq!(rows.iter().map(|r| r[0]).collect::<Vec<_>>(), [-2.0, -1.0, 0.0, 1.0, 2.0]);
    assert_eq!(rows.iter().map(|r| r[5]).collect::<Vec<_>>(), [0.0, 0.0, 1.0, 0.0, 0.0]);
    assert!(rows.iter().all(|r| r[1..5].iter().all(|v| v.is_finite() && *v > 0.0) && r[2] <= 1.0 && r[4] <= 1.0), "{csv}");
    let refused = fails(&["plot", "attention", s(&salient), "--encoder", s(&encoder), "--window", "10000", "--out", s(&figure)]);
    assert!(refused.contains("demos-wksp") && refused.contains("--window"), "{refused}");
    // The parts run alone: train-policy and eval on the experiment's keyframe demos.
    let run = dir.path().join("policy");
    let trained =
        ok(&["train-policy", s(&out.join("L8-N12/demos-keyframe")), "--method", "keyframe", "--preset", "test", "--max-steps", "3", "--out", s(&run)]);
    assert!(trained.contains("keyframe 3 steps"), "{trained}");
    let evaluated = ok(&["eval", s(&run), "--horizon", "8", "--episodes", "4", "--out", s(&dir.path().join("eval"))]);
    assert!(evaluated.contains("success") && evaluated.contains("/4"), "{evaluated}");
    // The Keyframe rule came from the demos' provenance (RUN/deployment.json): a flag that
    // contradicts it is refused, one that repeats it is fine.
    let record: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("deployment.json")).unwrap()).unwrap();
    let cooldown = record["keyframe"]["cooldown"].as_i64().unwrap();
    let eval = |flag: i64| {
        ["eval", s(&run), "--horizon", "8", "--episodes", "2", "--cooldown", &flag.to_string(), "--out", s(&dir.path().join("eval2"))].map(String::from)
    };
    ok(&eval(cooldown).iter().map(String::as_str).collect::<Vec<_>>());
    let err = fails(&eval(cooldown + 7).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains(&format!("--cooldown {}", cooldown + 7)) && err.contains("deployment.json"), "{err}");
    let err = fails(&["train-policy", s(&out.join("L8-N12/demos-keyframe")), "--method", "wksp", "--preset", "test", "--out", s(&dir.path().join("p2"))]);
    assert!(err.contains("workspace.token"), "{err}");
}

#[test]
fn bench_times_every_quick_case_in_candle() {
    let out = ok(&["bench", "--presets", "quick", "--repeats", "1", "--threads", "1", "--rust-only"]);
    for case in ["encoder train step (quick)", "policy train step (quick)", "policy replan, DDIM 10 (quick)"] {
        let row = out.lines().find(|l| l.contains(case)).unwrap_or_else(|| panic!("{case} missing:\n{out}"));
        let ms: f64 = row.split('|').nth(2).unwrap().trim().parse().unwrap();
        assert!(ms > 0.0, "{row}");
    }
}

#[test]
fn bench_scaling_times_every_data_stage_on_one_and_two_workers() {
    let out = ok(&["bench", "--scaling", "--scaling-episodes", "1", "--repeats", "1"]);
    let report: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    let stages: Vec<&str> = report["stages"].as_array().unwrap().iter().map(|r| r["stage"].as_str().unwrap()).collect();
    assert_eq!(stages, ["collect", "tokenize", "label", "events", "point", "salient", "encode"]);
    for row in report["stages"].as_array().unwrap() {
        let (one, two) = (row["one_worker_s"].as_f64().unwrap(), row["two_workers_s"].as_f64().unwrap());
        assert!(one > 0.0 && two > 0.0 && (row["speedup"].as_f64().unwrap() - one / two).abs() < 1e-9, "{row}");
    }
}

#[test]
fn dash_h_is_help_on_every_verb_and_the_hostfile_is_spelled_out() {
    for verb in ["collect", "label", "events", "point", "salient", "tokenize", "encode", "run", "train-encoder", "eval"] {
        let out = ok(&[verb, "-h"]);
        assert!(out.contains("Usage:") && out.contains("--help"), "{verb} -h: {out}");
    }
    assert!(ok(&["collect", "--help"]).contains("--hostfile"));
}

/// What a reader makes of a dataset directory at some moment: None while it is not there, else
/// its episode count, after checking that every episode reads and that the data files hold
/// exactly the frames its metadata says (DuckDB's count of every data file, where it is
/// installed).
fn read_as_complete(root: &Path) -> Option<usize> {
    if !root.join("meta/info.json").exists() {
        return None;
    }
    let dataset = Dataset::open(root).unwrap_or_else(|e| panic!("{} reads as complete but wrong: {e}", root.display()));
    let frames: usize = dataset.read_episodes().map(|b| b.unwrap().num_rows()).sum();
    assert_eq!(frames, dataset.info().total_frames);
    let query = format!("import duckdb; print(duckdb.sql(\"select count(*) from read_parquet('{}/data/*/*.parquet')\").fetchone()[0])", s(root));
    if let Some(out) = Command::new("python3").args(["-c", &query]).output().ok().filter(|o| o.status.success()) {
        let rows: usize = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
        assert_eq!(rows, dataset.info().total_frames, "DuckDB's count of {}", root.display());
    }
    Some(dataset.episodes().len())
}

#[test]
fn an_append_killed_anywhere_leaves_the_old_or_the_grown_dataset_and_resumes_to_a_full_collection() {
    let dir = tempfile::tempdir().unwrap();
    let args = |episodes: &str, out: &Path, append: bool| -> Vec<String> {
        let mut a: Vec<String> =
            ["collect", "--task", "point-goal", "--horizon", "64", "--episodes", episodes, "--seed", "2", "--data-file-mb", "0.05", "--out", s(out)]
                .iter()
                .map(|a| a.to_string())
                .collect();
        if append {
            a.push("--append".into());
        }
        a
    };
    let run = |a: Vec<String>| ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let reference = dir.path().join("reference");
    run(args("3000", &reference, false));
    let grown = dir.path().join("grown");
    run(args("1000", &grown, false));
    // Kills at several points of one growth to 3000 episodes: as it starts, with files closed,
    // and late; after each, the directory reads as the old dataset or the grown one.
    let progress = dir.path().join("grown.partial/progress.json");
    for closed_beyond_the_base in [0, 3, 12] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_wksp"))
            .args(args("3000", &grown, true))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let start = std::time::Instant::now();
        let mut base_files = None;
        while start.elapsed().as_secs() < 60 {
            // Counted without parsing the whole file (it holds every episode's record, and a
            // slow watcher would see the append commit before its kill).
            let closed = std::fs::read_to_string(&progress).ok().map_or(0, |t| closed_files(&t));
            let base = *base_files.get_or_insert(closed);
            if closed >= base + closed_beyond_the_base && closed > 0 {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        child.kill().unwrap();
        child.wait().unwrap();
        // Each kill comes well before the commit (about 45 new files): the old dataset, whole.
        assert_eq!(read_as_complete(&grown), Some(1000), "killed after {closed_beyond_the_base} new files");
    }
    let out = run(args("3000", &grown, true));
    assert!(out.contains("appended") || out.contains("up to date"), "{out}");
    assert_eq!(read_as_complete(&grown), Some(3000));
    assert_same_dataset(&reference, &grown);
    assert!(run(args("3000", &grown, true)).contains("up to date"));
    // Another pipeline's output, or more episodes than asked, are refused.
    let err = fails(&["collect", "--task", "point-goal", "--horizon", "64", "--episodes", "3001", "--seed", "3", "--out", s(&grown), "--append"]);
    assert!(err.contains("cannot append") && err.contains("another pipeline"), "{err}");
    let err = fails(&args("2000", &grown, true).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("holds 3000 episodes"), "{err}");
}

#[test]
fn a_stage_rerun_with_append_processes_only_the_new_input_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name);
    let collect = |episodes: &str, out: &Path, append: bool| {
        let mut a =
            vec!["collect", "--task", "point-goal", "--horizon", "16", "--episodes", episodes, "--seed", "4", "--data-file-mb", "0.02", "--out", s(out)];
        if append {
            a.push("--append");
        }
        ok(&a);
    };
    let label = |input: &Path, out: &Path| {
        ok(&["label", s(input), "--false-positive-rate", "0.1", "--seed", "3", "--data-file-mb", "0.02", "--out", s(out), "--append"])
    };
    collect("60", &d("demos-all"), false);
    label(&d("demos-all"), &d("labels-all"));
    collect("40", &d("demos"), false);
    label(&d("demos"), &d("labels"));
    collect("60", &d("demos"), true);
    let out = label(&d("demos"), &d("labels"));
    assert!(out.contains("appended 20 episodes to 40"), "{out}");
    assert_same_dataset(&d("demos-all"), &d("demos"));
    assert_same_dataset(&d("labels-all"), &d("labels"));
    // Rerun over the same input: up to date.
    assert!(label(&d("demos"), &d("labels")).contains("up to date"));
}

#[test]
fn a_followed_input_grows_the_output_as_it_is_appended_to_and_ctrl_c_closes_it_as_an_offline_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name);
    let collect = |episodes: &str, out: &Path, append: bool| {
        let mut a =
            vec!["collect", "--task", "point-goal", "--horizon", "16", "--episodes", episodes, "--seed", "6", "--data-file-mb", "0.02", "--out", s(out)];
        if append {
            a.push("--append");
        }
        ok(&a);
    };
    let pipeline = |input: &Path, output: &Path| {
        let file = output.with_extension("toml");
        let text = format!(
            "output = '{}'\n[source]\nkind = 'dataset'\npath = '{}'\n[[stages]]\nstage = 'label'\nlabeler = 'oracle'\nfalse_positive_rate = 0.2\nsample_rate = 2\n\
             [[stages]]\nstage = 'events'\nrule = 'wksp'\n",
            s(output),
            s(input)
        );
        std::fs::write(&file, text).unwrap();
        file
    };
    // Offline, over all 50 episodes at once.
    collect("50", &d("demos-all"), false);
    ok(&["run", s(&pipeline(&d("demos-all"), &d("events-all"))), "--data-file-mb", "0.02"]);
    // Followed: 20 episodes first, then two appends while it runs.
    collect("20", &d("demos"), false);
    let followed = pipeline(&d("demos"), &d("events"));
    let child = Command::new(env!("CARGO_BIN_EXE_wksp"))
        .args(["run", s(&followed), "--follow", "--poll", "0.05", "--workers", "2", "--data-file-mb", "0.02"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let wait_for = |episodes: usize| {
        let start = std::time::Instant::now();
        // Read while the follower commits: a read that straddles a commit can meet the old
        // info.json and the new episodes table, which the reader refuses; the next read is whole.
        while Dataset::open(&d("events")).map(|ds| ds.episodes().len()).ok() != Some(episodes) {
            assert!(start.elapsed().as_secs() < 60, "the followed output never reached {episodes} episodes");
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    };
    wait_for(20);
    collect("35", &d("demos"), true);
    wait_for(35);
    // A correction while it follows (between its batches): the output keeps it as it grows.
    let label_at = |root: &Path, episode: i64, frame: usize| -> Option<bool> {
        let frames = Dataset::open(root).unwrap().read_episodes_where(|e| e == episode).next().unwrap().unwrap();
        let labels = frames.column_by_name("label.event").unwrap().as_boolean().clone();
        labels.is_valid(frame).then(|| labels.value(frame))
    };
    let corrected = label_at(&d("events"), 3, 2) != Some(true);
    let answer = if corrected { "yes" } else { "no" };
    // The follower may still hold the output's lock just after its commit: then try again.
    let start = std::time::Instant::now();
    loop {
        let out = wksp(&["relabel", s(&d("events")), "--episode", "3", "--frame", "2", "--answer", answer]);
        if out.status.success() {
            break;
        }
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains("in use by pid") && start.elapsed().as_secs() < 30, "{stderr}");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    collect("50", &d("demos"), true);
    wait_for(50);
    assert!(Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap().success());
    let out = child.wait_with_output().unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("stopped after") && stdout.contains("15 new episodes, 50 episodes"), "{stdout}\n{stderr}");
    assert_eq!(read_as_complete(&d("events")), Some(50));
    assert_eq!(label_at(&d("events"), 3, 2), Some(corrected), "the correction stays");
    let stages: Vec<String> = Dataset::open(&d("events")).unwrap().info().wksp_stages.iter().map(|r| r.stage.clone()).collect();
    assert_eq!(stages.last().map(String::as_str), Some("relabel"), "{stages:?}");
    // Every other episode is the offline run's, column for column; episode 3's other answers too.
    let (offline, followed) = (Dataset::open(&d("events-all")).unwrap(), Dataset::open(&d("events")).unwrap());
    for (a, b) in offline.read_episodes().zip(followed.read_episodes()) {
        let (a, b) = (a.unwrap(), b.unwrap());
        let episode = wksp::operators::core::batch::episode_of(&a).unwrap();
        if episode != 3 {
            assert_eq!(a, b, "episode {episode}");
            continue;
        }
        let (x, y) = (a.column_by_name("label.event").unwrap().as_boolean(), b.column_by_name("label.event").unwrap().as_boolean());
        for r in (0..x.len()).filter(|&r| r != 2) {
            assert_eq!(x.is_valid(r).then(|| x.value(r)), y.is_valid(r).then(|| y.value(r)), "episode 3, frame {r}");
        }
    }
}

/// How many closed files a writer's compact `progress.json` lists (`"files":[[0,0],[0,1]]`).
fn closed_files(progress: &str) -> usize {
    let Some(at) = progress.find("\"files\":[") else { return 0 };
    let rest = &progress[at + "\"files\":[".len()..];
    if rest.starts_with(']') {
        return 0;
    }
    rest.find("]]").map_or(0, |end| rest[..end].matches('[').count())
}

/// The data files of a dataset (its info.json lists them), relative path -> bytes.
fn data_files(root: &Path) -> Vec<(String, Vec<u8>)> {
    let info = Dataset::open(root).unwrap().info().clone();
    let mut names: Vec<String> = info.wksp_data_sha256.unwrap().keys().cloned().collect();
    names.sort();
    names.into_iter().map(|f| (f.clone(), std::fs::read(root.join(&f)).unwrap())).collect()
}

#[test]
fn a_stream_run_takes_episodes_from_wksp_collect_and_the_python_sender_as_the_offline_run_would() {
    let dir = tempfile::tempdir().unwrap();
    let (demos, offline, streamed) = (dir.path().join("demos"), dir.path().join("offline"), dir.path().join("streamed"));
    ok(&["collect", "--task", "point-goal", "--horizon", "16", "--episodes", "12", "--seed", "4", "--out", s(&demos)]);
    let label = "[[stages]]\nstage = 'label'\nlabeler = 'oracle'\nfalse_positive_rate = 0.1\n";
    let pipeline = dir.path().join("offline.toml");
    std::fs::write(
        &pipeline,
        format!("output = '{}'\n[source]\nkind = 'collect'\ntask = 'point-goal'\nhorizon = 16\nepisodes = 12\nseed = 4\n{label}", s(&offline)),
    )
    .unwrap();
    ok(&["run", s(&pipeline)]);
    let address = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().to_string();
    let pipeline = dir.path().join("stream.toml");
    let toml = format!("output = '{}'\n[source]\nkind = 'stream'\ntask = 'point-goal'\nhorizon = 16\nlisten = '{address}'\nsenders = 2\n{label}", s(&streamed));
    std::fs::write(&pipeline, toml).unwrap();
    let (run_tx, run_rx) = std::sync::mpsc::channel();
    std::thread::spawn({
        let pipeline = pipeline.clone();
        move || run_tx.send(Command::new(env!("CARGO_BIN_EXE_wksp")).args(["run", s(&pipeline), "--workers", "2"]).output()).unwrap()
    });
    // Even episodes from the simulator, odd ones replayed from the dataset's files by pyarrow.
    let collect = std::thread::spawn({
        let address = address.clone();
        move || ok(&["collect", "--task", "point-goal", "--horizon", "16", "--episodes", "12", "--seed", "4", "--stream-to", &address, "--shard", "0/2"])
    });
    let python = Command::new("python3")
        .args(["examples/stream_sender.py", s(&demos), &address, "--shard", "1/2"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(python.status.success(), "{}", String::from_utf8_lossy(&python.stderr));
    assert!(collect.join().unwrap().contains("streamed 6 episodes"));
    let run = run_rx.recv_timeout(std::time::Duration::from_secs(120)).unwrap().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    assert_eq!(data_files(&streamed), data_files(&offline), "the streamed output is the offline run's, file for file");

    // A sender cut mid-stream is named with its episode, which never reaches the output.
    let cut = dir.path().join("cut");
    std::fs::write(&pipeline, format!("output = '{}'\n[source]\nkind = 'stream'\ntask = 'point-goal'\nhorizon = 16\nlisten = '{address}'\n", s(&cut))).unwrap();
    let run = std::thread::spawn({
        let pipeline = pipeline.clone();
        move || wksp(&["run", s(&pipeline)])
    });
    let python = Command::new("python3")
        .args(["examples/stream_sender.py", s(&demos), &address, "--cut-after-bytes", "9000"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(python.status.success(), "{}", String::from_utf8_lossy(&python.stderr));
    let run = run.join().unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    let line = stderr.lines().find(|l| l.contains("broke off")).unwrap_or_else(|| panic!("{stderr}"));
    assert!(line.contains("sender 127.0.0.1:") && line.contains("episode"), "{line}");
    let kept = Dataset::open(&cut).unwrap();
    assert!(kept.episodes().len() < 12 && kept.episodes().iter().all(|e| e.length == 16), "only whole episodes are kept");

    // Ctrl-C while a second sender is awaited closes the output with the episodes that came.
    let stopped = dir.path().join("stopped");
    std::fs::write(
        &pipeline,
        format!("output = '{}'\n[source]\nkind = 'stream'\ntask = 'point-goal'\nhorizon = 16\nlisten = '{address}'\nsenders = 2\n{label}", s(&stopped)),
    )
    .unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_wksp"))
        .args(["run", s(&pipeline)])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    ok(&["collect", "--task", "point-goal", "--horizon", "16", "--episodes", "12", "--seed", "4", "--stream-to", &address]);
    std::thread::sleep(std::time::Duration::from_millis(500));
    assert!(Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap().success());
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(data_files(&stopped), data_files(&offline), "the one sender's episodes, committed at Ctrl-C");
}

#[test]
fn relabel_corrects_one_frame_in_place_and_names_a_bad_correction() {
    let dir = tempfile::tempdir().unwrap();
    let (demos, labels, events) = (dir.path().join("demos"), dir.path().join("labels"), dir.path().join("events"));
    ok(&["collect", "--task", "point-goal", "--horizon", "16", "--episodes", "6", "--seed", "4", "--out", s(&demos)]);
    ok(&["label", s(&demos), "--out", s(&labels)]);
    ok(&["events", s(&labels), "--rule", "wksp", "--min-event-separation-steps", "4", "--max-events", "1", "--out", s(&events)]);
    // The clean oracle says no at frame 15 (the goal is shown early): a yes there is a new event.
    let out = ok(&["relabel", s(&events), "--episode", "2", "--frame", "15", "--answer", "yes"]);
    assert!(out.contains("1 frames changed in 1 episodes") && out.contains("recomputed events for 1 episodes (1 by the differential rule)"), "{out}");
    let info = ok(&["info", s(&events)]);
    assert!(info.contains("relabel"), "{info}");
    let err = fails(&["relabel", s(&events), "--episode", "9", "--frame", "0", "--answer", "yes"]);
    assert!(err.contains("episode 9") && err.contains("no such episode"), "{err}");
    let err = fails(&["relabel", s(&events), "--episode", "1", "--frame", "0", "--answer", "maybe"]);
    assert!(err.contains("--answer maybe"), "{err}");
}

#[test]
fn a_keyframe_policy_on_vlm_labels_asks_its_vlm_in_the_loop() {
    use wksp::operators::stages::label::openai::mock::{MockVlm, MockVlmConfig};
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    std::fs::write(d("task.toml"), "target = 1\nmax_steps = 30\n[station]\nimage_size = 32\n").unwrap();
    ok(&["collect", "--task", "cube-drop", "--config", s(&d("task.toml")), "--episodes", "3", "--seed", "3", "--out", s(&d("demos"))]);
    let server = MockVlm::start(MockVlmConfig::default()).unwrap();
    let (demos, policy, task) = (d("demos"), d("policy"), d("task.toml"));
    let label = ["label", s(&demos), "--labeler", "openai", "--endpoint", server.url(), "--model", "mock", "--prompts", "cube-drop"];
    ok(&[&label[..], &["--sample-rate", "5", "--cache-dir", s(&d("cache")), "--out", s(&d("labels"))]].concat());
    ok(&["events", s(&d("labels")), "--rule", "keyframe", "--task", "cube-drop", "--out", s(&d("keyframes"))]);
    ok(&["train-policy", s(&d("keyframes")), "--method", "keyframe", "--preset", "test", "--max-steps", "2", "--out", s(&d("policy"))]);
    let record: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("policy/deployment.json")).unwrap()).unwrap();
    assert_eq!(
        (record["vlm"]["client"]["model"].as_str(), record["vlm"]["sample_rate"].as_u64(), record["labeler"].is_null()),
        (Some("mock"), Some(5), true),
        "{record}"
    );
    // Without a server to ask, eval says which flag gives it (it used to fall back to the oracle).
    let eval = ["eval", s(&policy), "--task", "cube-drop", "--task-config", s(&task), "--episodes", "2"];
    let err = fails(&[&eval[..], &["--out", s(&d("eval0"))]].concat());
    assert!(err.contains("--vlm-endpoint") && err.contains("mock"), "{err}");
    // With one, every sampled step of every rollout asks it about that step's frame.
    let before = server.stats().requests.load(std::sync::atomic::Ordering::SeqCst);
    ok(&[&eval[..], &["--vlm-endpoint", server.url(), "--out", s(&d("eval"))]].concat());
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("eval/summary.json")).unwrap()).unwrap();
    let steps: u64 = {
        use arrow::array::AsArray;
        let file = std::fs::File::open(d("eval/episodes.parquet")).unwrap();
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
        let batches: Vec<_> = reader.map(Result::unwrap).collect();
        batches
            .iter()
            .flat_map(|b| b.column_by_name("steps").unwrap().as_primitive::<arrow::datatypes::Int64Type>().values().to_vec())
            .map(|n| (n as u64).div_ceil(5))
            .sum()
    };
    let asked = server.stats().requests.load(std::sync::atomic::Ordering::SeqCst) - before;
    assert_eq!((asked, summary["episodes"].as_u64()), (steps, Some(2)), "one question per sampled step: {summary}");
    // A key for the server comes from the variable --vlm-api-key-env names, which must be set.
    let keyed = [&eval[..], &["--vlm-endpoint", server.url(), "--vlm-api-key-env", "WKSP_TEST_VLM_KEY"]].concat();
    let err = fails(&[&keyed[..], &["--out", s(&d("eval-unset"))]].concat());
    assert!(err.contains("WKSP_TEST_VLM_KEY") && err.contains("not set"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_wksp"))
        .args([&keyed[..], &["--out", s(&d("eval-keyed"))]].concat())
        .env("WKSP_TEST_VLM_KEY", "sk-test")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(server.stats().bearers.lock().unwrap().get("sk-test").is_some_and(|&n| n > 0), "the key reached the server");
    // Flags that would change nothing are refused: the oracle's error rates here, and a VLM
    // server for a policy on oracle labels.
    let err = fails(&[&eval[..], &["--vlm-endpoint", server.url(), "--false-positive-rate", "0.1", "--out", s(&d("eval1"))]].concat());
    assert!(err.contains("--false-positive-rate") && err.contains("asks its VLM"), "{err}");
    ok(&["label", s(&demos), "--labeler", "oracle", "--task", "cube-drop", "--out", s(&d("oracle"))]);
    ok(&["events", s(&d("oracle")), "--rule", "keyframe", "--task", "cube-drop", "--out", s(&d("oracle-keyframes"))]);
    ok(&["train-policy", s(&d("oracle-keyframes")), "--method", "keyframe", "--preset", "test", "--max-steps", "2", "--out", s(&d("oracle-policy"))]);
    let err =
        fails(&["eval", s(&d("oracle-policy")), "--task", "cube-drop", "--task-config", s(&task), "--vlm-endpoint", server.url(), "--out", s(&d("eval2"))]);
    assert!(err.contains("--vlm-endpoint") && err.contains("asks no VLM"), "{err}");
    // The policy server refuses such a policy without its VLM, instead of answering with the oracle.
    let err = fails(&["serve", s(&policy), "--listen", "127.0.0.1:0"]);
    assert!(err.contains("--vlm-endpoint") && err.contains("mock"), "{err}");
}
