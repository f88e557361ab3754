//! The label-noise experiments run in-process at tiny sizes: clean labels give exact events and
//! complete salient sets, noise degrades them, the report renders and round-trips as JSON, and
//! a rerun reuses every dataset.

use wksp_pipelines::experiments::image_label_noise::{ImageLabelNoiseConfig, ImageLabelNoiseReport, run_image_label_noise};
use wksp_pipelines::experiments::label_noise::{LabelNoiseConfig, LabelNoiseReport, run_label_noise};

#[test]
fn label_noise_scores_both_rules_and_a_rerun_gives_the_same_report() {
    let dir = tempfile::tempdir().unwrap();
    let config = LabelNoiseConfig { horizon: 8, episodes: 12, noise_rates: vec![0.0, 0.3], burst_frames: vec![1, 4], ..Default::default() };
    let report = run_label_noise(&config, dir.path(), &|_| {}).unwrap();
    assert_eq!(
        report.rows.iter().map(|r| (r.burst_frames, r.noise_rate, r.rule.as_str())).collect::<Vec<_>>(),
        [
            (1, 0.0, "wksp"),
            (1, 0.0, "keyframe"),
            (1, 0.3, "wksp"),
            (1, 0.3, "keyframe"),
            (4, 0.0, "wksp"),
            (4, 0.0, "keyframe"),
            (4, 0.3, "wksp"),
            (4, 0.3, "keyframe")
        ]
    );
    for clean in report.rows.iter().filter(|r| r.noise_rate == 0.0) {
        assert_eq!((clean.events.truth_events, clean.events.exact, clean.events.missed()), (12, 12, 0), "{}", clean.rule);
    }
    assert!(report.rows.iter().filter(|r| r.noise_rate > 0.0).all(|r| r.events.exact < 12), "30% noise moves some events: {:?}", report.rows);
    // Bursts are other labels than independent errors at the same rate.
    assert_ne!(report.rows[2].events, report.rows[6].events);
    let markdown = report.to_markdown();
    assert!(markdown.contains("| clean | 0 | 1 | wksp | 0.000 | 12/12 |"), "{markdown}");
    let saved: LabelNoiseReport = serde_json::from_str(&std::fs::read_to_string(dir.path().join("report.json")).unwrap()).unwrap();
    assert_eq!(saved, report);
    assert_eq!(std::fs::read_to_string(dir.path().join("report.md")).unwrap(), markdown);
    assert_eq!(run_label_noise(&config, dir.path(), &|_| {}).unwrap(), report);
    let err = run_label_noise(&LabelNoiseConfig { noise_rates: vec![1.5], ..config }, dir.path(), &|_| {}).unwrap_err().to_string();
    assert!(err.contains("[1.5]"), "{err}");
    let err = run_label_noise(&LabelNoiseConfig { burst_frames: vec![0], ..LabelNoiseConfig::default() }, dir.path(), &|_| {}).unwrap_err().to_string();
    assert!(err.contains("burst_frames"), "{err}");
}

#[test]
fn image_label_noise_gives_complete_salient_sets_for_clean_labels() {
    let dir = tempfile::tempdir().unwrap();
    let config = ImageLabelNoiseConfig { episodes: 2, target: 1, image_size: 32, noise_rates: vec![0.0, 0.3], salient_max_size: 4, workers: 2 };
    let report = run_image_label_noise(&config, dir.path(), &|_| {}).unwrap();
    assert_eq!(report.rows.len(), 4);
    let clean_wksp = &report.rows[0];
    assert_eq!((clean_wksp.rule.as_str(), clean_wksp.salient_recall), ("wksp", Some(1.0)), "the truth is the clean wksp pipeline");
    assert_eq!(clean_wksp.events.missed(), 0);
    let noisy_wksp = &report.rows[2];
    assert!(noisy_wksp.salient_recall.unwrap() < 1.0, "30% label noise and point drops lose members: {noisy_wksp:?}");
    let saved: ImageLabelNoiseReport = serde_json::from_str(&std::fs::read_to_string(dir.path().join("report.json")).unwrap()).unwrap();
    assert_eq!(saved, report);
    assert!(report.to_markdown().contains("| 0 | 0, 0 | wksp |"), "{}", report.to_markdown());
}

#[test]
fn the_manipulation_experiment_runs_every_method_on_a_franka_task_and_reuses_its_cells() {
    use wksp_pipelines::experiments::manipulation::{ManipulationExperimentConfig, ManipulationReport, run_manipulation_experiment};
    let dir = tempfile::tempdir().unwrap();
    let mut config = ManipulationExperimentConfig::preset("test").unwrap();
    config.latency.vlm_reply_ms = 20;
    let report = run_manipulation_experiment(&config, dir.path(), &|_| {}).unwrap();
    let cells: Vec<(&str, &str)> = report.cells.iter().map(|c| (c.task.as_str(), c.method.as_str())).collect();
    assert_eq!(cells, [("cube-drop", "vanilla-dp"), ("cube-drop", "history-dp"), ("cube-drop", "keyframe"), ("cube-drop", "wksp")]);
    for c in &report.cells {
        assert_eq!(c.eval.episodes, 2, "{c:?}");
        assert_eq!(c.eval.outcomes.values().sum::<usize>(), 2);
        assert!(c.final_loss.is_finite() && c.training_steps >= 2, "{c:?}");
        // The first rollout of each outcome, drawn.
        assert!(c.filmstrips.keys().eq(c.eval.outcomes.keys()), "{c:?}");
        for path in c.filmstrips.values() {
            assert!(std::fs::read(dir.path().join(path)).unwrap().starts_with(b"\x89PNG"), "{}", path.display());
        }
    }
    for file in [
        "report.md",
        "cube-drop/encoder/model.safetensors",
        "cube-drop/wksp/eval/episodes.parquet",
        "cube-drop/keyframe/policy/deployment.json",
        "cube-drop/demos-keyframe/meta/info.json",
        "success_by_task.png",
    ] {
        assert!(dir.path().join(file).exists(), "{file} missing");
    }
    // The baselines see frames through a pooler trained with each policy; Wksp through its tokens.
    for (method, pooler) in [("vanilla-dp", true), ("history-dp", true), ("keyframe", true), ("wksp", false)] {
        let run: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join(format!("cube-drop/{method}/policy/config.json"))).unwrap()).unwrap();
        assert_eq!(run["conditioning"]["image_pooler"].is_object(), pooler, "{method}: {}", run["conditioning"]);
    }
    // The latency table: every row of the paper's, and Wksp stepwise with its cache (what
    // `wksp eval` runs); each chunk's time is the sum of its parts.
    let latency = report.latency.as_ref().expect("a latency table");
    let rows: Vec<&str> = latency.rows.iter().map(|r| r.variant.as_str()).collect();
    assert_eq!(rows, ["vanilla-dp", "history-dp", "keyframe", "keyframe+batch", "wksp", "wksp+batch", "wksp+kv", "wksp+batch+kv"]);
    for r in &latency.rows {
        assert!(r.chunks > 0 && r.replan_ms > 0.0 && r.perception_ms > 0.0, "{r:?}");
        assert!((r.mean_ms - r.perception_ms - r.vlm_ms - r.replan_ms).abs() < 1e-9, "{r:?}");
        // Only Keyframe asks the VLM; one question after another costs at least the server's
        // reply time each.
        assert_eq!(r.questions > 0, r.variant.starts_with("keyframe"), "{r:?}");
    }
    let (stepwise, batched) = (&latency.rows[2], &latency.rows[3]);
    assert_eq!(stepwise.questions, batched.questions, "the same frames are asked about");
    assert!(stepwise.vlm_ms >= 20.0 * stepwise.questions as f64 / stepwise.chunks as f64, "{stepwise:?}");
    assert!(batched.vlm_ms > 0.0, "{batched:?}");
    let markdown = report.to_markdown();
    assert!(markdown.contains("## Filmstrips") && markdown.contains("- cube-drop: "), "{markdown}");
    assert!(markdown.contains("## Latency") && markdown.contains("a loopback mock server answering after 20 ms"), "{markdown}");
    assert!(markdown.contains("| wksp+batch+kv |") && markdown.contains("| 49.2 | 1.19x |"), "{markdown}");
    deployed_chunks_observe_what_single_steps_do(dir.path());
    the_workspace_figures_draw_an_encoded_episode(dir.path());
    a_baselines_pooled_view_is_probed_like_a_column(dir.path());
    assert!(markdown.contains("| cube-drop |") && markdown.contains("average (± s.e.)"), "{markdown}");
    assert!(markdown.contains("64-wide attention pooler trained with the policy"), "{markdown}");
    let saved: ManipulationReport = serde_json::from_str(&std::fs::read_to_string(dir.path().join("report.json")).unwrap()).unwrap();
    assert_eq!(saved.cells, report.cells);
    // `load_episodes` spills the image episodes' patch tokens, and they read back as the
    // dataset holds them.
    {
        use wksp_operators::dataset::Dataset;
        use wksp_operators::learn::encoder::{EncoderInput, episode_from_batch, load_episodes};
        use wksp_operators::vision::patch::SupervisionTarget;
        let salient = Dataset::open(&dir.path().join("cube-drop/demos-wksp")).unwrap();
        let mut input = EncoderInput { tokens: Some("tokens.global".into()), supervision: SupervisionTarget::Patch, tokenizer: None };
        let loaded = load_episodes(&salient, &mut input).unwrap();
        let held: Vec<_> = salient.read_episodes().map(|b| episode_from_batch(&b.unwrap(), &input).unwrap()).collect();
        assert!(!loaded.is_empty() && loaded.iter().all(|e| !e.obs.in_memory()) && held.iter().all(|e| e.obs.in_memory()));
        assert_eq!(loaded, held);
    }
    // The figure again from the report (`wksp plot manipulation`), and a file that is not one.
    let figure = dir.path().join("again.png");
    wksp_pipelines::plot::manipulation_figure(&dir.path().join("report.json"), &figure).unwrap();
    assert_eq!(std::fs::read(&figure).unwrap(), std::fs::read(dir.path().join("success_by_task.png")).unwrap());
    let err = wksp_pipelines::plot::manipulation_figure(&dir.path().join("config.json"), &figure).unwrap_err().to_string();
    assert!(err.contains("config.json") && err.contains("not a manipulation report"), "{err}");
    let logged = std::sync::Mutex::new(Vec::new());
    let again = run_manipulation_experiment(&config, dir.path(), &|line| logged.lock().unwrap().push(line.to_string())).unwrap();
    assert_eq!(again.cells, report.cells);
    assert_eq!(logged.lock().unwrap().iter().filter(|l| l.contains("reused")).count(), 4);
    // Fewer methods (or other tasks beside) reuse the cells they share.
    let logged = std::sync::Mutex::new(Vec::new());
    let fewer = ManipulationExperimentConfig { methods: vec!["wksp".into(), "vanilla-dp".into()], ..config.clone() };
    let subset = run_manipulation_experiment(&fewer, dir.path(), &|line| logged.lock().unwrap().push(line.to_string())).unwrap();
    assert_eq!(subset.cells, vec![report.cells[3].clone(), report.cells[0].clone()]);
    assert_eq!(logged.lock().unwrap().iter().filter(|l| l.contains("reused")).count(), 2);
    the_ablations_share_the_experiments_cells(dir.path(), &config, &report);
}

/// `wksp experiment supervision` and `noise-success` on the experiment's directory: the
/// paper's default variant (patch targets, clean labels) is the experiment's own cell, reused;
/// the others train beside it in their own directories, and a rerun reuses them all.
fn the_ablations_share_the_experiments_cells(
    dir: &std::path::Path,
    config: &wksp_pipelines::experiments::manipulation::ManipulationExperimentConfig,
    report: &wksp_pipelines::experiments::manipulation::ManipulationReport,
) {
    use wksp_operators::vision::patch::SupervisionTarget;
    use wksp_pipelines::experiments::jitter::{JitterConfig, JitterReport, run_jitter_experiment};
    use wksp_pipelines::experiments::manipulation::ManipulationExperimentConfig;
    use wksp_pipelines::experiments::noise_success::{NoiseSuccessConfig, NoiseSuccessReport, run_noise_success};
    use wksp_pipelines::experiments::supervision::{SupervisionExperimentConfig, SupervisionReport, run_supervision_experiment};
    let (wksp, keyframe) = (&report.cells[3], &report.cells[2]);
    let reused = |logged: &std::sync::Mutex<Vec<String>>| logged.lock().unwrap().iter().filter(|l| l.contains("reused")).count();

    let supervision = SupervisionExperimentConfig { manipulation: config.clone(), ..SupervisionExperimentConfig::preset("test").unwrap() };
    assert_eq!(supervision.targets, SupervisionTarget::ALL);
    let logged = std::sync::Mutex::new(Vec::new());
    let ablation = run_supervision_experiment(&supervision, dir, &|line| logged.lock().unwrap().push(line.to_string())).unwrap();
    assert_eq!(reused(&logged), 1, "{:?}", logged.lock().unwrap());
    let targets: Vec<SupervisionTarget> = ablation.cells.iter().map(|c| c.target).collect();
    assert_eq!(targets, SupervisionTarget::ALL);
    assert_eq!(&ablation.cells[0].cell, wksp);
    for target in ["point", "image"] {
        let encoder: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(format!("cube-drop/encoder-{target}/config.json"))).unwrap()).unwrap();
        assert_eq!(encoder["input"]["supervision"], target, "{encoder}");
        assert!(dir.join(format!("cube-drop/wksp-{target}/cell.json")).exists() && dir.join(format!("cube-drop/demos-encoded-{target}")).exists());
    }
    assert!(
        ablation.cells[1].cell.fingerprint != wksp.fingerprint && ablation.cells[1].cell.filmstrips.values().all(|p| p.starts_with("cube-drop/wksp-point"))
    );
    let markdown = ablation.to_markdown();
    assert!(markdown.contains("| task | patch | point | image |") && markdown.contains("| cube-drop |") && markdown.contains("(92) |"), "{markdown}");
    let saved: SupervisionReport = serde_json::from_str(&std::fs::read_to_string(dir.join("supervision.json")).unwrap()).unwrap();
    assert_eq!(saved.cells, ablation.cells);
    assert!(std::fs::read(dir.join("supervision.png")).unwrap().starts_with(b"\x89PNG"));

    let noise = NoiseSuccessConfig { manipulation: config.clone(), noise_rates: vec![0.0, 0.2], ..NoiseSuccessConfig::preset("test").unwrap() };
    let logged = std::sync::Mutex::new(Vec::new());
    let ablation = run_noise_success(&noise, dir, &|line| logged.lock().unwrap().push(line.to_string())).unwrap();
    assert_eq!(reused(&logged), 2, "{:?}", logged.lock().unwrap());
    let cells: Vec<(f64, &str)> = ablation.cells.iter().map(|c| (c.noise, c.cell.method.as_str())).collect();
    assert_eq!(cells, [(0.0, "wksp"), (0.0, "keyframe"), (0.2, "wksp"), (0.2, "keyframe")]);
    assert_eq!((&ablation.cells[0].cell, &ablation.cells[1].cell), (wksp, keyframe));
    // The noisy Keyframe policy is labeled in the loop by the noisy oracle it was trained on.
    let deployment: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cube-drop/keyframe-noise0.2/policy/deployment.json")).unwrap()).unwrap();
    assert!(deployment.to_string().contains("\"false_positive_rate\":0.2"), "{deployment}");
    for path in ["demos-wksp-noise0.2", "demos-keyframe-noise0.2", "encoder-noise0.2/model.safetensors", "wksp-noise0.2/cell.json"] {
        assert!(dir.join("cube-drop").join(path).exists(), "{path} missing");
    }
    let markdown = ablation.to_markdown();
    assert!(markdown.contains("| cube-drop | 0.2 |") && markdown.contains("| wksp | memory / control errors | keyframe |"), "{markdown}");
    let saved: NoiseSuccessReport = serde_json::from_str(&std::fs::read_to_string(dir.join("noise-success.json")).unwrap()).unwrap();
    assert_eq!(saved.cells, ablation.cells);
    // An ablation on another configuration than the run that made the directory would retrain
    // its cells in place: refused, naming the run's config.
    let other =
        ManipulationExperimentConfig { eval: wksp_operators::learn::policy::rollout::EvalConfig { episodes: 3, ..config.eval.clone() }, ..config.clone() };
    let err = run_noise_success(&NoiseSuccessConfig { manipulation: other, ..noise.clone() }, dir, &|_| {}).unwrap_err().to_string();
    assert!(err.contains("config.json") && err.contains("another manipulation configuration"), "{err}");
    // A method that reads no labels is refused: noise cannot change it.
    let err = run_noise_success(&NoiseSuccessConfig { methods: vec!["vanilla-dp".into()], ..noise.clone() }, dir, &|_| {}).unwrap_err().to_string();
    assert!(err.contains("vanilla-dp reads no labels"), "{err}");

    let jitter = JitterConfig { manipulation: config.clone(), shift_frames: vec![0.0, 3.0] };
    let logged = std::sync::Mutex::new(Vec::new());
    let study = run_jitter_experiment(&jitter, dir, &|line| logged.lock().unwrap().push(line.to_string())).unwrap();
    assert_eq!(reused(&logged), 1, "{:?}", logged.lock().unwrap());
    let shorts: Vec<&str> = study.rows.iter().map(|r| r.short.as_str()).collect();
    assert_eq!(shorts, ["rule", "rule, oracle at test", "oracle, σ = 0", "oracle, σ = 3"]);
    assert_eq!(&study.rows[0].cell, keyframe);
    for cell in ["keyframe-oracle-deployment", "keyframe-oracle", "keyframe-oracle-shift3"] {
        assert!(dir.join("cube-drop").join(cell).join("cell.json").exists(), "{cell} missing");
    }
    // The keyframes come from the training labels alone: oracle timings ask every frame, the
    // jitter shifts the true segments; deployment with oracle timings makes no dataset.
    let label_stage = |dataset: &str| -> serde_json::Value {
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("cube-drop").join(dataset).join("meta/info.json")).unwrap()).unwrap();
        info["wksp_stages"].as_array().unwrap().iter().find(|s| s["stage"] == "label").unwrap()["config"]["oracle"].clone()
    };
    assert_eq!(label_stage("demos-keyframe-oracle-training")["sample_rate"], 1);
    assert_eq!(label_stage("demos-keyframe-oracle-training-shift3")["shift_frames"], 3.0);
    assert!(label_stage("demos-keyframe")["sample_rate"].as_u64().unwrap() > 1);
    assert!(!dir.join("cube-drop/demos-keyframe-oracle-deployment").exists());
    // Nor a policy: it rolls out the main Keyframe cell's, trained on the same keyframes.
    assert!(!dir.join("cube-drop/keyframe-oracle-deployment/policy").exists());
    assert!(dir.join("cube-drop/keyframe-oracle-deployment/eval").exists());
    // Oracle timings in training too: its own policy, in its own cell.
    assert!(dir.join("cube-drop/keyframe-oracle/policy/model.safetensors").exists());
    assert!(!dir.join("cube-drop/keyframe-oracle-training").exists());
    let markdown = study.to_markdown();
    assert!(markdown.contains("| cube-drop | oracle timings jittered by σ = 3, deployed with oracle timings |"), "{markdown}");
    assert!(std::fs::read(dir.join("jitter.png")).unwrap().starts_with(b"\x89PNG"));
    let saved: JitterReport = serde_json::from_str(&std::fs::read_to_string(dir.join("jitter.json")).unwrap()).unwrap();
    assert_eq!(saved.rows, study.rows);

    // Rerun from the cells: nothing trains.
    let logged = std::sync::Mutex::new(Vec::new());
    run_supervision_experiment(&supervision, dir, &|line| logged.lock().unwrap().push(line.to_string())).unwrap();
    run_noise_success(&noise, dir, &|line| logged.lock().unwrap().push(line.to_string())).unwrap();
    run_jitter_experiment(&jitter, dir, &|line| logged.lock().unwrap().push(line.to_string())).unwrap();
    assert_eq!(reused(&logged), 11, "{:?}", logged.lock().unwrap());

    // The Wksp rule's minimum segment, beyond the paper: its own cells and report beside the
    // paper rule's, Keyframe's reused.
    let k3 = NoiseSuccessConfig {
        noise_rates: vec![0.2],
        manipulation: ManipulationExperimentConfig { wksp_min_segment_positives: 3, ..noise.manipulation.clone() },
        ..noise.clone()
    };
    let logged = std::sync::Mutex::new(Vec::new());
    let ablation = run_noise_success(&k3, dir, &|line| logged.lock().unwrap().push(line.to_string())).unwrap();
    assert_eq!(reused(&logged), 1, "{:?}", logged.lock().unwrap());
    assert_eq!(ablation.cells.len(), 2);
    let info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("cube-drop/demos-wksp-noise0.2-k3/meta/info.json")).unwrap()).unwrap();
    let events = info["wksp_stages"].as_array().unwrap().iter().find(|s| s["stage"] == "events").unwrap().clone();
    assert_eq!(events["config"]["wksp"]["min_segment_positives"], 3, "{events}");
    assert!(dir.join("cube-drop/wksp-noise0.2-k3/cell.json").exists());
    assert!(ablation.to_markdown().contains("fewer than 3 positive frames"));
    assert!(dir.join("noise-success-k3.md").exists() && dir.join("noise-success.md").exists());
}

/// `pooled:RUN` probes a baseline policy's pooled view of each frame as it would a column;
/// a run that does not load is named before anything is read.
fn a_baselines_pooled_view_is_probed_like_a_column(dir: &std::path::Path) {
    use wksp_operators::core::error::Location;
    use wksp_operators::learn::policy::train::TrainedPolicy;
    use wksp_pipelines::probe::{ProbeConfig, feature_rows, probe};
    let demos = wksp_operators::dataset::Dataset::open(&dir.join("cube-drop/demos")).unwrap();
    let batch = demos.read_episodes().next().unwrap().unwrap();
    let policy = TrainedPolicy::load(&dir.join("cube-drop/vanilla-dp/policy")).unwrap();
    let (rows, width) = feature_rows(&batch, "pooled:whatever", Some(&policy), &Location::default()).unwrap();
    assert_eq!((rows.clone(), width), policy.pooled_observations(&batch).unwrap());
    assert_eq!(rows.len(), batch.num_rows() * width);
    let (tokens, token_width) = feature_rows(&batch, "tokens.global", None, &Location::default()).unwrap();
    assert_eq!(tokens.len(), batch.num_rows() * token_width);
    assert_ne!(width, token_width, "the pooled view is the pooler's width, not the patches'");
    let missing = ProbeConfig { features: vec!["tokens.global".into(), "pooled:/nonexistent/run".into()], ..ProbeConfig::default() };
    let err = probe(&dir.join("cube-drop/demos"), &missing).unwrap_err().to_string();
    assert!(err.contains("/nonexistent/run"), "{err}");
}

/// `wksp plot decoder` and `wksp plot tokens` on the experiment's encoded demos: a PNG and a
/// CSV with a row per frame, the tokens from the dataset or encoded anew by the encoder run.
fn the_workspace_figures_draw_an_encoded_episode(dir: &std::path::Path) {
    use wksp_pipelines::workspace_figures::{WorkspaceFigureRequest, decoder_firing, token_trajectory};
    let encoded = dir.join("cube-drop/demos-encoded");
    let frames = wksp_operators::dataset::Dataset::open(&encoded).unwrap().read_episodes().next().unwrap().unwrap().num_rows();
    let slots = 4; // the test preset's salient_max_size
    for (encoder, figure) in [(None, "tokens"), (Some(dir.join("cube-drop/encoder")), "tokens"), (Some(dir.join("cube-drop/encoder")), "decoder")] {
        let out = dir.join(format!("{figure}-{}.png", encoder.is_some()));
        let request = WorkspaceFigureRequest { dir: encoded.clone(), episode: 0, encoder, policy: None, out: out.clone() };
        let line = if figure == "decoder" { decoder_firing(&request) } else { token_trajectory(&request) }.unwrap();
        assert!(std::fs::read(&out).unwrap().starts_with(b"\x89PNG"), "{line}");
        let csv = std::fs::read_to_string(out.with_extension("csv")).unwrap();
        let header = csv.lines().next().unwrap();
        let want = if figure == "decoder" {
            (0..slots).fold("frame".to_string(), |h, k| format!("{h},slot_{k}"))
        } else {
            "frame,token_pc1,token_pc2,camera_pc1,camera_pc2".into()
        };
        assert_eq!((header, csv.lines().count()), (want.as_str(), frames + 1), "{line}");
        assert!(csv.lines().skip(1).all(|l| l.split(',').skip(1).all(|v| v.parse::<f32>().is_ok_and(f32::is_finite))), "{csv}");
    }
    // The dataset's own tokens and the encoder's agree (the encode stage's seed 0).
    let [own, anew] = ["tokens-false.csv", "tokens-true.csv"].map(|f| std::fs::read_to_string(dir.join(f)).unwrap());
    assert_eq!(own, anew);
    // Demos without tokens need the encoder; a decoder figure needs it for slot probabilities.
    // A baseline's pooled view of each frame beside them; a policy without a pooler is refused.
    let out = dir.join("tokens-pooled.png");
    let request =
        WorkspaceFigureRequest { dir: encoded.clone(), episode: 0, encoder: None, policy: Some(dir.join("cube-drop/vanilla-dp/policy")), out: out.clone() };
    let line = token_trajectory(&request).unwrap();
    let csv = std::fs::read_to_string(out.with_extension("csv")).unwrap();
    assert_eq!(csv.lines().next().unwrap(), "frame,token_pc1,token_pc2,camera_pc1,camera_pc2,pooled_pc1,pooled_pc2", "{line}");
    assert!(csv.lines().skip(1).all(|l| l.split(',').skip(1).all(|v| v.parse::<f32>().is_ok_and(f32::is_finite))), "{csv}");
    // The pooled columns are not a copy of the camera's mean token.
    let column = |i: usize| csv.lines().skip(1).map(|l| l.split(',').nth(i).unwrap().to_string()).collect::<Vec<_>>();
    assert_ne!(column(3), column(5));
    let wksp = WorkspaceFigureRequest { policy: Some(dir.join("cube-drop/wksp/policy")), ..request };
    let err = token_trajectory(&wksp).unwrap_err().to_string();
    assert!(err.contains("--policy") && err.contains("no image features"), "{err}");
    let request = WorkspaceFigureRequest { dir: dir.join("cube-drop/demos"), episode: 0, encoder: None, policy: None, out: dir.join("x.png") };
    let err = decoder_firing(&request).unwrap_err().to_string();
    assert!(err.contains("demos episode 0") && err.contains("--encoder"), "{err}");
    let request = WorkspaceFigureRequest { dir: encoded, encoder: None, ..request };
    assert!(decoder_firing(&request).unwrap_err().to_string().contains("--encoder"));
}

/// The experiment's Wksp and pooled VanillaDP policies observe a chunk of steps at once (one
/// backbone batch, one encoder call) as they observe them one at a time, and the Wksp encoder
/// without its KV cache gives the tokens it gives with it.
fn deployed_chunks_observe_what_single_steps_do(dir: &std::path::Path) {
    use wksp_operators::learn::policy::deployment::KeyframeFlags;
    use wksp_operators::learn::policy::memory::KeyframeLoop;
    use wksp_operators::learn::policy::session::{CapturedSensors, Controller, EnvSensors, Sensors};
    let task = wksp_pipelines::experiments::manipulation::ManipulationExperimentConfig::preset("test").unwrap();
    let env_task = serde_json::from_value::<wksp_pipelines::TaskConfig>(serde_json::json!({
        "task": "cube-drop", "target": task.cube_drop_target, "max_steps": 40, "station": { "image_size": task.image_size }
    }))
    .unwrap()
    .build()
    .unwrap();
    let close = |a: &[Vec<f32>], b: &[Vec<f32>], what: &str| {
        assert_eq!(a.len(), b.len(), "{what}");
        let worst = a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-4, "{what}: differs by {worst}");
    };
    for method in ["vanilla-dp", "wksp"] {
        let loaded = wksp_pipelines::eval::load_policy(&dir.join(format!("cube-drop/{method}/policy")), None, None, None, KeyframeFlags::default(), 1).unwrap();
        let keyframe = KeyframeLoop { labeler: &loaded.labeler, rule: &loaded.keyframe, vlm: None };
        let controller = Controller::new(&loaded.policy, &loaded.deployment, keyframe, "test").unwrap();
        let uncached = Controller::new(&loaded.policy, &loaded.deployment, keyframe, "test").unwrap().without_encoder_cache();
        let (mut one, mut chunked, mut reencoded) = (controller.session(1, 0).unwrap(), controller.session(1, 0).unwrap(), uncached.session(1, 0).unwrap());
        let mut env = env_task.env(3);
        let mut captured = Vec::new();
        for t in 0..11 {
            let raw = env.observation();
            controller.observe(&mut one, &EnvSensors(env.as_ref()), t, &raw).unwrap();
            uncached.observe(&mut reencoded, &EnvSensors(env.as_ref()), t, &raw).unwrap();
            captured.push((CapturedSensors::capture(env.as_ref(), &controller.cameras()), raw));
            env.step(&[0.0; 10]);
        }
        let sensors: Vec<&dyn Sensors> = captured.iter().map(|(c, _)| c as &dyn Sensors).collect();
        let raws: Vec<&[f32]> = captured.iter().map(|(_, r)| r.as_slice()).collect();
        controller.observe_chunk(&mut chunked, &sensors[..1], 0, &raws[..1]).unwrap();
        controller.observe_chunk(&mut chunked, &sensors[1..], 1, &raws[1..]).unwrap();
        let (a, b) = (one.history(), chunked.history());
        assert_eq!(a.obs, b.obs, "{method}");
        close(&a.patches, &b.patches, method);
        close(&a.tokens, &b.tokens, method);
        close(&a.tokens, &reencoded.history().tokens, method);
        assert_eq!(a.patches.is_empty(), method == "wksp");
        assert_eq!(a.tokens.len(), if method == "wksp" { 11 } else { 0 });
        // A chunk that starts at the wrong step is refused and leaves the session as it was.
        let err = controller.observe_chunk(&mut chunked, &sensors[..2], 3, &raws[..2]).unwrap_err().to_string();
        assert!(err.contains("step 3 observed") && err.contains("at step 11"), "{err}");
        assert_eq!(chunked.history().len(), 11);
        // So is one whose last frame is missing: a retry with it gives what one pass gives
        // (the encoder's cache and slot noise untouched by the failure).
        let (mut retried, blind) = (controller.session(1, 0).unwrap(), CapturedSensors::capture(env.as_ref(), &[]));
        let mut missing = sensors.clone();
        missing[10] = &blind;
        let err = controller.observe_chunk(&mut retried, &missing, 0, &raws).unwrap_err().to_string();
        assert!(err.contains("no such camera frame"), "{err}");
        assert!(retried.history().is_empty());
        controller.observe_chunk(&mut retried, &sensors, 0, &raws).unwrap();
        close(&retried.history().tokens, &one.history().tokens, method);
        close(&retried.history().patches, &one.history().patches, method);
    }
}

#[test]
fn the_manipulation_experiment_tokenizes_with_the_configured_backbone() {
    use wksp_operators::vision::{BackboneConfig, BuiltinConfig};
    use wksp_pipelines::experiments::manipulation::{ManipulationExperimentConfig, run_manipulation_experiment};
    let default = ManipulationExperimentConfig::preset("test").unwrap();
    // Cells fingerprinted before the field (the built-in backbone without position embedding)
    // are reused; today's default backbone tokenizes differently, so it is fingerprinted.
    let legacy = ManipulationExperimentConfig { backbone: BackboneConfig::Builtin(BuiltinConfig { position: false, ..Default::default() }), ..default.clone() };
    assert!(serde_json::to_value(&legacy).unwrap().get("backbone").is_none());
    assert!(serde_json::to_value(&default).unwrap()["backbone"]["position"] == true);
    let config = ManipulationExperimentConfig {
        methods: vec!["vanilla-dp".into()],
        backbone: BackboneConfig::Builtin(BuiltinConfig { patch_size: 4, ..Default::default() }),
        ..default
    };
    let dir = tempfile::tempdir().unwrap();
    run_manipulation_experiment(&config, dir.path(), &|_| {}).unwrap();
    let info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("cube-drop/demos/meta/info.json")).unwrap()).unwrap();
    // 32x32 frames in 4x4 patches: an 8x8 grid (the default 8x8 patches give 4x4).
    assert_eq!(info["features"]["tokens.global"]["shape"][0], 64, "{}", info["features"]["tokens.global"]);
}
