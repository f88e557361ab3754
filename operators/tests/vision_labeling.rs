//! The vision path on real CubeDrop frames: tokenization, the openai labeler and pointer
//! against a loopback server (slow, failing, throttling and malformed replies, the cache, the
//! in-flight bound, timeouts, fatal errors), the oracle pointer, and salient sets by patch
//! lookup.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::Int32Type;
use wksp_operators::core::batch;
use wksp_operators::core::op::{StageRef, run_episodes};
use wksp_operators::stages::events::WkspEventsConfig;
use wksp_operators::stages::label::openai::mock::{MockVlm, MockVlmConfig, mock_answer};
use wksp_operators::stages::label::openai::{
    ChatRequest, ClientConfig, OpenAiLabelerConfig, OpenAiPointerConfig, PointFormat, PromptsConfig, VlmClient, parse_points, parse_yes_no,
};
use wksp_operators::stages::label::{OracleLabelerConfig, OraclePointerConfig, PointConfig, PointerConfig};
use wksp_operators::stages::salient::{SALIENT_KIND, SALIENT_PATCH, SALIENT_STEP, SalientSetsConfig};
use wksp_operators::stages::tokenize::TokenizeConfig;
use wksp_operators::tasks::Task;
use wksp_operators::tasks::cube_drop::{CubeDrop, CubeDropConfig};
use wksp_operators::tasks::manipulation::StationConfig;
use wksp_operators::vision::{BackboneConfig, RgbImage, TokenGrid, patch_of};

fn demo(episode: i64) -> (RecordBatch, arrow::datatypes::SchemaRef) {
    let task = CubeDrop::new(CubeDropConfig { target: 1, max_steps: 400, station: StationConfig { image_size: 32, ..Default::default() } }).unwrap();
    (task.demonstrate(100 + episode as u64, episode).unwrap().frames, task.schema())
}

fn run(stages: Vec<StageRef>, frames: &[RecordBatch]) -> Vec<RecordBatch> {
    run_episodes(&stages, &frames[0].schema(), frames.iter().cloned().map(Ok)).unwrap()
}

fn client(url: &str, cache: &std::path::Path) -> ClientConfig {
    ClientConfig {
        endpoints: vec![url.to_string()],
        model: "mock".into(),
        max_in_flight: 8,
        backoff_ms: 1,
        timeout_s: 5.0,
        cache_dir: cache.to_path_buf(),
        ..Default::default()
    }
}

fn pngs(frames: &RecordBatch) -> Vec<Vec<u8>> {
    let images = frames.column_by_name("observation.images.global").unwrap().as_struct().column_by_name("bytes").unwrap().as_binary::<i32>().clone();
    (0..frames.num_rows()).map(|r| images.value(r).to_vec()).collect()
}

#[test]
fn tokens_match_the_backbone_and_do_not_depend_on_batching() {
    let (frames, _) = demo(0);
    let config = TokenizeConfig { batch_size: 7, ..Default::default() };
    let whole = run(vec![Arc::new(config.clone())], std::slice::from_ref(&frames));
    let field = whole[0].schema().field_with_name("tokens.global").unwrap().clone();
    assert_eq!(TokenGrid::of_field(&field), Some(TokenGrid::full([4, 4])));
    let (tokens, patches, dim) = wksp_operators::stages::tokenize::tensor_rows(&whole[0], "tokens.global").unwrap();
    assert_eq!((patches, dim), (16, 64));
    let backbone = BackboneConfig::default().build().unwrap();
    let t = 5;
    let image = RgbImage::from_png(&pngs(&frames)[t], "frame").unwrap();
    let direct: Vec<f32> = backbone.tokens(&[image]).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(&tokens[t * 16 * 64..(t + 1) * 16 * 64], &direct[..]);
    let single = run(vec![Arc::new(TokenizeConfig { batch_size: 1, ..Default::default() })], &[frames.slice(0, 3), frames.slice(3, frames.num_rows() - 3)]);
    // Other batch sizes change only the matmul's blocking: equal to float rounding.
    let (split, _, _) = wksp_operators::stages::tokenize::tensor_rows(&single[0], "tokens.global").unwrap();
    let worst = split.iter().zip(&tokens).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(worst < 1e-4, "{worst}");
}

#[test]
fn the_openai_labeler_asks_each_sampled_frame_once_and_survives_a_flaky_server() {
    let (frames, _) = demo(1);
    let cache = tempfile::tempdir().unwrap();
    // Each frame's first three attempts get a 500, a 429 and a 200 that is not JSON.
    let server = MockVlm::start(MockVlmConfig { delay_ms: 5, flaky_first: 3, ..Default::default() }).unwrap();
    let config = OpenAiLabelerConfig {
        client: client(server.url(), cache.path()),
        prompts: PromptsConfig { task: "cube-drop".into(), ..Default::default() },
        sample_rate: 5,
        ..Default::default()
    };
    let out = run(vec![Arc::new(config.clone())], std::slice::from_ref(&frames));
    let labels = out[0].column_by_name("label.event").unwrap().as_boolean().clone();
    let prompts = config.prompts.resolve("test").unwrap();
    for (r, png) in pngs(&frames).iter().enumerate() {
        let want = (r % 5 == 0).then(|| parse_yes_no(&mock_answer(&prompts.event_prompt(r as i64), png)).unwrap());
        assert_eq!(labels.is_valid(r).then(|| labels.value(r)), want, "frame {r}");
    }
    let asked = frames.num_rows().div_ceil(5) as u64;
    assert_eq!(server.stats().answered.lock().unwrap().len() as u64, asked);
    assert_eq!(server.most_repeats(), 1, "no answered request is asked again");
    assert_eq!(server.stats().requests.load(Ordering::SeqCst), 4 * asked, "three failures per frame, each retried");
    // A rerun is served from the cache: the server hears nothing.
    let before = server.stats().requests.load(Ordering::SeqCst);
    let again = run(vec![Arc::new(config)], std::slice::from_ref(&frames));
    assert_eq!(again[0].column_by_name("label.event"), out[0].column_by_name("label.event"));
    assert_eq!(server.stats().requests.load(Ordering::SeqCst), before);
}

#[test]
fn requests_in_flight_are_bounded_and_overlap() {
    let server = MockVlm::start(MockVlmConfig { delay_ms: 30, ..Default::default() }).unwrap();
    let cache = tempfile::tempdir().unwrap();
    let c = VlmClient::new(&ClientConfig { max_in_flight: 6, ..client(server.url(), cache.path()) }, 0, "test").unwrap();
    let images: Vec<Vec<u8>> = (0..24u8).map(|i| vec![i; 10]).collect();
    let requests: Vec<ChatRequest<'_>> = images.iter().map(|png| ChatRequest { prompt: "yes or no?", png }).collect();
    let replies = c.complete_all(&requests);
    for (png, reply) in images.iter().zip(replies) {
        assert_eq!(reply.unwrap(), mock_answer("yes or no?", png));
    }
    let peak = server.stats().peak_active.load(Ordering::SeqCst);
    assert!((2..=6).contains(&peak), "peak in flight {peak}");
}

#[test]
fn timeouts_fatal_statuses_and_missing_keys_are_clear_errors() {
    let cache = tempfile::tempdir().unwrap();
    let slow = MockVlm::start(MockVlmConfig { delay_ms: 400, ..Default::default() }).unwrap();
    let c = VlmClient::new(&ClientConfig { timeout_s: 0.05, max_retries: 1, ..client(slow.url(), cache.path()) }, 0, "test").unwrap();
    let err = c.complete(&ChatRequest { prompt: "p", png: b"x" }).unwrap_err().to_string();
    assert!(err.contains("gave up after 1 retries"), "{err}");
    let server = MockVlm::start(MockVlmConfig::default()).unwrap();
    let wrong = format!("{}/nope", server.url());
    let c = VlmClient::new(&client(&wrong, cache.path()), 0, "test").unwrap();
    let err = c.complete(&ChatRequest { prompt: "p", png: b"x" }).unwrap_err().to_string();
    assert!(err.contains("HTTP 404") && c.stats.sent.load(Ordering::SeqCst) == 1, "a 404 is not retried: {err}");
    let err = VlmClient::new(&ClientConfig { api_key_env: "WKSP_TEST_SURELY_UNSET_KEY".into(), ..client(server.url(), cache.path()) }, 0, "label (openai)")
        .unwrap_err()
        .to_string();
    assert!(err.contains("WKSP_TEST_SURELY_UNSET_KEY is not set"), "{err}");
}

#[test]
fn workers_use_their_own_endpoints() {
    let (a, b) = (MockVlm::start(MockVlmConfig::default()).unwrap(), MockVlm::start(MockVlmConfig::default()).unwrap());
    let cache = tempfile::tempdir().unwrap();
    let config = ClientConfig {
        worker_endpoints: vec![vec![a.url().into()], vec![b.url().into()]],
        cache_dir: Default::default(),
        ..client("http://unused", cache.path())
    };
    for (worker, server) in [(0, &a), (1, &b), (2, &a)] {
        let before = server.stats().requests.load(Ordering::SeqCst);
        VlmClient::new(&config, worker, "test").unwrap().complete(&ChatRequest { prompt: "p", png: b"x" }).unwrap();
        assert_eq!(server.stats().requests.load(Ordering::SeqCst), before + 1, "worker {worker}");
    }
}

#[test]
fn points_become_salient_patches() {
    let (frames, _) = demo(2);
    let n = frames.num_rows();
    let label: StageRef = Arc::new(OracleLabelerConfig::default());
    let events: StageRef = Arc::new(WkspEventsConfig::paper(20, 5));
    let tokenize: StageRef = Arc::new(TokenizeConfig::default());
    let point = |pointer: PointerConfig| -> StageRef { Arc::new(PointConfig { pointer, tracking_interval: 2, ..Default::default() }) };
    let salient: StageRef = Arc::new(SalientSetsConfig { max_size: 8, ..Default::default() });
    let out = run(
        vec![tokenize.clone(), label.clone(), events.clone(), point(PointerConfig::Oracle(OraclePointerConfig::default())), salient.clone()],
        std::slice::from_ref(&frames),
    );
    let b = &out[0];
    let event_index = b.column_by_name("event.index").unwrap().as_primitive::<Int32Type>().clone();
    let event_frames: Vec<usize> = (0..n).filter(|&r| event_index.is_valid(r)).collect();
    assert_eq!(event_frames.len(), 1, "one cube, one placement");
    let grid = TokenGrid::full([4, 4]);
    let (truth, _) = batch::f32_vector_rows(b, "privileged.point.event").unwrap();
    let bowl = patch_of([truth[2 * event_frames[0]], truth[2 * event_frames[0] + 1]], &grid).unwrap() as i32;
    let (truth_t, _) = batch::f32_vector_rows(b, "privileged.point.transient").unwrap();
    let steps = b.column_by_name(SALIENT_STEP).unwrap().as_list::<i32>().clone();
    let kinds = b.column_by_name(SALIENT_KIND).unwrap().as_list::<i32>().clone();
    let patches = b.column_by_name(SALIENT_PATCH).unwrap().as_list::<i32>().clone();
    for t in 0..n {
        let steps: Vec<i64> = steps.value(t).as_primitive::<arrow::datatypes::Int64Type>().values().to_vec();
        let kinds: Vec<i8> = kinds.value(t).as_primitive::<arrow::datatypes::Int8Type>().values().to_vec();
        let patches: Vec<i32> = patches.value(t).as_primitive::<Int32Type>().values().to_vec();
        let mut want = Vec::new();
        if t >= event_frames[0] {
            want.push((event_frames[0] as i64, 0i8, bowl));
        }
        let cube = [truth_t[2 * t], truth_t[2 * t + 1]];
        if t % 2 == 0
            && let Some(p) = patch_of(cube, &grid).filter(|_| cube[0].is_finite())
            && !want.iter().any(|w| w.0 == t as i64 && w.2 == p as i32)
        {
            want.push((t as i64, 1, p as i32));
        }
        let got: Vec<(i64, i8, i32)> = steps.into_iter().zip(kinds).zip(patches).map(|((s, k), p)| (s, k, p)).collect();
        assert_eq!(got, want, "frame {t}");
    }
    // The openai pointer against the loopback server: its points, parsed, on the same frames.
    let server = MockVlm::start(MockVlmConfig::default()).unwrap();
    let cache = tempfile::tempdir().unwrap();
    let pointer = OpenAiPointerConfig {
        client: client(server.url(), cache.path()),
        prompts: PromptsConfig { task: "cube-drop".into(), ..Default::default() },
        format: PointFormat::Molmo,
        ..Default::default()
    };
    let out = run(vec![label, events, point(PointerConfig::OpenAi(pointer.clone()))], std::slice::from_ref(&frames));
    let got = batch::points_rows(&out[0], "label.point.event").unwrap();
    let png = &pngs(&frames)[event_frames[0]];
    assert_eq!(got[event_frames[0]].as_deref(), Some(&parse_points(&mock_answer(&pointer.prompt("gray bowl"), png), PointFormat::Molmo).unwrap()[..]));
    assert!(got.iter().enumerate().all(|(r, p)| p.is_some() == (r == event_frames[0])));
    let transient = batch::points_rows(&out[0], "label.point.transient").unwrap();
    assert!(transient.iter().enumerate().all(|(r, p)| p.is_some() == (r % 2 == 0)));
}
