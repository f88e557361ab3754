//! `wksp serve` and `wksp eval --server`: rollouts through the policy server give the same
//! episodes as in-process evaluation (PointGoal with a Keyframe policy, whose in-loop labeler
//! needs the event answers; CubeDrop with an image encoder's Wksp policy, whose frames travel
//! as raw RGB; CubeDrop with a Keyframe policy on VLM labels, whose VLM the server asks);
//! malformed requests get a 4xx with one line and the server serves on; SIGINT stops it after
//! the requests in flight.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};

fn wksp(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_wksp")).args(args).output().expect("wksp runs");
    assert!(out.status.success(), "wksp {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A running `wksp serve` and its address.
struct Server {
    child: Child,
    addr: String,
}

impl Server {
    fn start(policy: &Path) -> Self {
        Self::start_with(policy, &[])
    }
    fn start_with(policy: &Path, flags: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_wksp"))
            .args([&["serve", s(policy), "--listen", "127.0.0.1:0", "--idle-timeout", "60"], flags].concat())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let first = lines.next().unwrap().unwrap();
        let addr = first.split("http://").nth(1).and_then(|r| r.split('/').next()).unwrap_or_else(|| panic!("no address in {first:?}")).to_string();
        // The rest of stderr drains in the background, so the server never blocks on it.
        std::thread::spawn(move || for _ in lines {});
        Self { child, addr }
    }
    /// A raw HTTP request; the status and the body.
    fn raw(&self, request: &[u8]) -> (u16, String) {
        let mut stream = TcpStream::connect(&self.addr).unwrap();
        stream.set_read_timeout(Some(std::time::Duration::from_secs(5))).unwrap();
        stream.write_all(request).unwrap();
        let mut reply = Vec::new();
        let _ = stream.read_to_end(&mut reply);
        let reply = String::from_utf8_lossy(&reply).to_string();
        let status = reply.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
        (status, reply.split("\r\n\r\n").nth(1).unwrap_or("").to_string())
    }
    fn post(&self, path: &str, body: &str) -> (u16, String) {
        self.raw(format!("POST {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Length: {}\r\n\r\n{body}", body.len()).as_bytes())
    }
    /// SIGINT, then the exit status.
    fn stop(mut self) -> std::process::ExitStatus {
        Command::new("kill").args(["-INT", &self.child.id().to_string()]).status().unwrap();
        self.child.wait().unwrap()
    }
}

impl Drop for Server {
    /// A failed test leaves no server behind (it would hold the test's output open).
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The columns of `episodes.parquet` that must agree (not `replan_ms`, a wall time).
fn episodes(dir: &Path) -> Vec<(i64, String, i64, i64)> {
    use arrow::array::AsArray;
    let file = std::fs::File::open(dir.join("episodes.parquet")).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
    let mut rows = Vec::new();
    for batch in reader {
        let b = batch.unwrap();
        let int = |name: &str| b.column_by_name(name).unwrap().as_primitive::<arrow::datatypes::Int64Type>().clone();
        let outcome = b.column_by_name("outcome").unwrap().as_string::<i32>().clone();
        let (episode, steps, replans) = (int("episode"), int("steps"), int("replans"));
        for i in 0..b.num_rows() {
            rows.push((episode.value(i), outcome.value(i).to_string(), steps.value(i), replans.value(i)));
        }
    }
    rows
}

#[test]
fn a_keyframe_policy_served_to_point_goal_rollouts_gives_the_in_process_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    wksp(&["collect", "--task", "point-goal", "--horizon", "8", "--episodes", "12", "--seed", "3", "--out", s(&d("demos"))]);
    wksp(&["label", s(&d("demos")), "--labeler", "oracle", "--false-positive-rate", "0.1", "--out", s(&d("labels"))]);
    wksp(&["events", s(&d("labels")), "--rule", "keyframe", "--sample-rate", "2", "--out", s(&d("events"))]);
    wksp(&["train-policy", s(&d("events")), "--method", "keyframe", "--preset", "test", "--max-steps", "3", "--out", s(&d("policy"))]);
    wksp(&["eval", s(&d("policy")), "--task", "point-goal", "--horizon", "8", "--episodes", "6", "--out", s(&d("local"))]);
    let server = Server::start(&d("policy"));
    let remote =
        wksp(&["eval", "--server", &server.addr, "--task", "point-goal", "--horizon", "8", "--episodes", "6", "--wave", "3", "--out", s(&d("remote"))]);
    assert!(remote.contains("keyframe success"), "{remote}");
    assert_eq!(episodes(&d("remote")), episodes(&d("local")));
    // A rollout the server refuses (another task's observations) still closes its session.
    let sessions = || {
        let (_, body) = server.raw(b"GET /v1/health HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
        serde_json::from_str::<serde_json::Value>(&body).unwrap()["sessions"].as_u64().unwrap()
    };
    assert_eq!(sessions(), 0, "every served rollout closed its session");
    let refused = Command::new(env!("CARGO_BIN_EXE_wksp"))
        .args(["eval", "--server", &server.addr, "--task", "cube-drop", "--max-steps", "4", "--episodes", "2", "--out", s(&d("refused"))])
        .output()
        .unwrap();
    assert!(!refused.status.success() && String::from_utf8_lossy(&refused.stderr).contains("wide"), "{}", String::from_utf8_lossy(&refused.stderr));
    assert_eq!(sessions(), 0, "a failed rollout closed its session");

    // Malformed requests: a 4xx and one line each; the server serves on.
    // Sessions keep to themselves: a session's actions are the same alone and interleaved
    // with another session's steps on other states.
    let open = |seed: u64| -> String {
        let (status, body) = server.post("/v1/sessions", &format!("{{\"seed\": {seed}, \"episode\": 0}}"));
        assert_eq!(status, 201, "{body}");
        serde_json::from_str::<serde_json::Value>(&body).unwrap()["session"].as_str().unwrap().to_string()
    };
    let act = |session: &str, t: usize, x: f32| -> String {
        let body = format!("{{\"t\": {t}, \"state\": [{x}, 0.5, -0.25], \"event\": {}}}", t == 2);
        let (status, reply) = server.post(&format!("/v1/sessions/{session}/step"), &body);
        assert_eq!(status, 200, "{reply}");
        reply
    };
    let alone = open(11);
    let expected: Vec<String> = (0..6).map(|t| act(&alone, t, 0.1 * t as f32)).collect();
    let (a, b) = (open(11), open(12));
    let interleaved: Vec<String> = (0..6)
        .map(|t| {
            act(&b, t, -0.3);
            act(&a, t, 0.1 * t as f32)
        })
        .collect();
    assert_eq!(interleaved, expected);

    let (status, body) = server.post("/v1/sessions", r#"{"seed": 1, "episode": 0}"#);
    assert_eq!(status, 201, "{body}");
    let info: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!((info["method"].as_str(), info["needs_event"].as_bool(), info["event_every"].as_u64()), (Some("keyframe"), Some(true), Some(1)));
    let session = info["session"].as_str().unwrap().to_string();
    let step = format!("/v1/sessions/{session}/step");
    for (path, body, want) in [
        (step.as_str(), "{\"t\": 0, \"state\": [0.1, 0.2]", 400),
        (step.as_str(), "{\"t\": 0, \"state\": [0.1, 0.2, 0.3]}", 400),
        (step.as_str(), "{\"t\": 0, \"state\": [0.1], \"event\": false}", 400),
        (step.as_str(), "{\"t\": 3, \"state\": [0.1, 0.2, 0.3], \"event\": false}", 409),
        (step.as_str(), "{\"t\": 0, \"state\": [0.1, 0.2, 0.3], \"event\": false, \"frames\": {\"c\": {\"rgb\": \"%%%\", \"width\": 2, \"height\": 2}}}", 400),
        ("/v1/sessions/0123456789abcdef/step", "{\"t\": 0, \"state\": [0.1, 0.2, 0.3]}", 404),
        ("/v1/nothing", "", 404),
    ] {
        let (status, reply) = server.post(path, body);
        assert_eq!(status, want, "{path} {body}: {reply}");
        let error: serde_json::Value = serde_json::from_str(&reply).unwrap();
        assert!(error["error"].as_str().is_some_and(|e| !e.is_empty() && !e.contains('\n')), "{reply}");
    }
    // The Python example client, standard library only.
    let example =
        Command::new("python3").args([concat!(env!("CARGO_MANIFEST_DIR"), "/examples/policy_client.py"), &server.addr, "--steps", "5"]).output().unwrap();
    let printed = String::from_utf8_lossy(&example.stdout);
    assert!(
        example.status.success() && printed.contains("t=4 action=") && printed.contains("(new chunk)"),
        "{printed}{}",
        String::from_utf8_lossy(&example.stderr)
    );
    // A body declared at 2^64 - 1 bytes would make tiny_http allocate that much: refused
    // unanswered, and the server lives.
    let mut huge = TcpStream::connect(&server.addr).unwrap();
    huge.write_all(format!("POST {step} HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\n\r\n{{", u64::MAX).as_bytes()).unwrap();
    std::thread::sleep(std::time::Duration::from_millis(200));
    drop(huge);
    let (status, _) = server.raw(b"GET /v1/health HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
    assert_eq!(status, 200, "the server answers after a huge declared body");
    let (status, _) = server.raw(b"GARBAGE\r\n\r\n");
    assert!((400..500).contains(&status) || status == 0, "a request line that is not HTTP");
    let (status, reply) = server.post(&step, "{\"t\": 0, \"state\": [0.1, 0.2, 0.3], \"event\": false}");
    assert_eq!(status, 200, "the refused steps left the session at step 0: {reply}");
    // A step sent again (a lost reply) gets the same reply and does not advance the session.
    let (status, again) = server.post(&step, "{\"t\": 0, \"state\": [0.1, 0.2, 0.3], \"event\": false}");
    assert_eq!((status, &again), (200, &reply));
    let (status, next) = server.post(&step, "{\"t\": 1, \"state\": [0.1, 0.2, 0.3], \"event\": false}");
    assert_eq!(status, 200, "{next}");
    let status = server.stop();
    assert!(status.success(), "SIGINT stops the server cleanly: {status:?}");
}

#[test]
fn an_image_wksp_policy_served_to_cube_drop_rollouts_gives_the_in_process_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    wksp(&["collect", "--task", "cube-drop", "--target", "1", "--image-size", "32", "--episodes", "4", "--seed", "5", "--out", s(&d("demos"))]);
    wksp(&["tokenize", s(&d("demos")), "--out", s(&d("tokens"))]);
    wksp(&["label", s(&d("tokens")), "--labeler", "oracle", "--task", "cube-drop", "--out", s(&d("labels"))]);
    wksp(&["events", s(&d("labels")), "--task", "cube-drop", "--max-events", "1", "--out", s(&d("events"))]);
    wksp(&["point", s(&d("events")), "--pointer", "oracle", "--task", "cube-drop", "--out", s(&d("points"))]);
    wksp(&["salient", s(&d("points")), "--max-size", "2", "--out", s(&d("salient"))]);
    let enc = d("encoder");
    wksp(&["train-encoder", s(&d("salient")), "--tokens", "tokens.global", "--proprio-dims", "10", "--preset", "test", "--max-steps", "2", "--out", s(&enc)]);
    wksp(&["encode", s(&d("salient")), "--run", s(&enc), "--out", s(&d("encoded"))]);
    wksp(&["train-policy", s(&d("encoded")), "--method", "wksp", "--proprio-dims", "10", "--preset", "test", "--max-steps", "2", "--out", s(&d("policy"))]);
    std::fs::write(d("task.toml"), "target = 1\n[station]\nimage_size = 32\n").unwrap();
    let (config, policy, local, remote) = (d("task.toml"), d("policy"), d("local"), d("remote"));
    let task = ["--task", "cube-drop", "--task-config", s(&config), "--max-steps", "12", "--episodes", "2"];
    let mut args = vec!["eval", s(&policy)];
    args.extend(task);
    args.extend(["--out", s(&local)]);
    wksp(&args);
    let server = Server::start(&d("policy"));
    let (status, body) = server.post("/v1/sessions", "");
    assert_eq!(status, 201, "{body}");
    assert!(body.contains("\"cameras\":[\"observation.images.global\"]"), "an image encoder asks for its camera: {body}");
    let mut args = vec!["eval", "--server", server.addr.as_str()];
    args.extend(task);
    args.extend(["--out", s(&remote)]);
    wksp(&args);
    assert_eq!(episodes(&remote), episodes(&local));
    assert!(server.stop().success());
}

#[test]
fn a_keyframe_policy_on_vlm_labels_served_with_its_vlm_gives_the_in_process_episodes() {
    use wksp::operators::stages::label::openai::mock::{MockVlm, MockVlmConfig};
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    std::fs::write(d("task.toml"), "target = 1\nmax_steps = 30\n[station]\nimage_size = 32\n").unwrap();
    let vlm = MockVlm::start(MockVlmConfig::default()).unwrap();
    wksp(&["collect", "--task", "cube-drop", "--config", s(&d("task.toml")), "--episodes", "3", "--seed", "3", "--out", s(&d("demos"))]);
    let cache = d("cache");
    let ask = ["--labeler", "openai", "--endpoint", vlm.url(), "--model", "mock", "--prompts", "cube-drop", "--sample-rate", "5", "--cache-dir", s(&cache)];
    wksp(&[&["label", s(&d("demos"))], &ask[..], &["--out", s(&d("labels"))]].concat());
    wksp(&["events", s(&d("labels")), "--rule", "keyframe", "--task", "cube-drop", "--out", s(&d("keyframes"))]);
    wksp(&["train-policy", s(&d("keyframes")), "--method", "keyframe", "--preset", "test", "--max-steps", "2", "--out", s(&d("policy"))]);
    let config = d("task.toml");
    let task = ["--task", "cube-drop", "--task-config", s(&config), "--episodes", "2"];
    wksp(&[&["eval", s(&d("policy"))], &task[..], &["--vlm-endpoint", vlm.url(), "--out", s(&d("local"))]].concat());
    let asked = || vlm.stats().requests.load(std::sync::atomic::Ordering::SeqCst);
    let before_local = asked();
    wksp(&[&["eval", s(&d("policy"))], &task[..], &["--vlm-endpoint", vlm.url(), "--out", s(&d("local-again"))]].concat());
    let asked_locally = asked() - before_local;
    let server = Server::start_with(&d("policy"), &["--vlm-endpoint", vlm.url()]);
    let (status, body) = server.post("/v1/sessions", "");
    assert_eq!(status, 201, "{body}");
    assert!(body.contains("\"cameras\":[\"observation.images.global\"]"), "the server asks its VLM about the camera's frames: {body}");
    wksp(&[&["eval", "--server", server.addr.as_str()], &task[..], &["--out", s(&d("remote"))]].concat());
    assert_eq!(episodes(&d("remote")), episodes(&d("local")));
    assert_eq!(asked() - before_local - asked_locally, asked_locally, "the served rollouts ask the VLM as often as the in-process ones");
    assert!(server.stop().success());
}
