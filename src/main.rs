//! The `wksp` command line: parses arguments ([`cli`]), resolves each verb's configuration
//! (defaults or preset, then `--config`, then flags: `wksp::pipelines::resolve`) and calls the
//! library. Progress bars and printing live here; everything else is in the two crates.

mod bench;
mod cli;

use std::io::IsTerminal;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use serde::de::DeserializeOwned;
use wksp::operators::dataset::Dataset;
use wksp::operators::learn::policy::{Method, MethodParams};
use wksp::operators::tasks::builtin_labeling;
use wksp::operators::tasks::manipulation::Labeling;
use wksp::pipelines::resolve::{resolve, resolve_table, table_of};
use wksp::pipelines::{CollectConfig, EventsConfig, LabelConfig, PipelineConfig, Progress, RunSummary, SourceConfig, StageConfig, inspect, run_pipeline};

use cli::{Cli, Command, DataflowArgs, ExperimentArgs, ExperimentName, RuleName};

fn main() {
    keep_freed_memory();
    let cli = Cli::parse();
    candle_threads_for(&cli.command);
    let result = match &cli.command {
        Command::Quickstart(a) => quickstart(&a.out),
        Command::Collect(a) => collect(a),
        Command::Tokenize(a) => tokenize(a),
        Command::Label(a) => label(a),
        Command::Point(a) => point(a),
        Command::Events(a) => events(a),
        Command::Salient(a) => salient(a),
        Command::Relabel(a) => relabel(a),
        Command::TrainEncoder(a) => train_encoder(a),
        Command::Encode(a) => {
            let stage = StageConfig::Encode(wksp::operators::stages::encode::EncodeConfig { run: a.run.clone(), seed: a.seed });
            one_stage("encode", &a.input, stage, &a.out, &a.dataflow)
        }
        Command::TrainPolicy(a) => train_policy(a),
        Command::Eval(a) => eval(a),
        Command::Serve(a) => serve(a),
        Command::Latency(a) => latency(a),
        Command::ExportPolicy(a) => export_policy(a),
        Command::Experiment(a) => experiment(a),
        Command::Bench(a) if a.vision => bench::vision(a.repeats),
        Command::Bench(a) if a.sim => bench::sim(a.repeats),
        Command::Bench(a) if a.scaling => bench::scaling(a.scaling_episodes, a.repeats),
        Command::Bench(a) if a.online => bench::online(a.online_episodes, 10, 1, a.repeats),
        Command::Bench(a) if a.serve.is_some() => bench_serve(a),
        Command::Bench(a) => bench::bench(&a.presets, a.repeats, a.threads, &a.python, a.rust_only),
        Command::Render(a) if a.mp4 => inspect::episode_video(&a.dir, a.episode, &a.camera, &a.out).map(|line| println!("{line}")).map_err(Into::into),
        Command::Render(a) => {
            let request = inspect::FilmstripRequest {
                dir: a.dir.clone(),
                episode: a.episode,
                camera: a.camera.clone(),
                every: a.every,
                columns: a.columns,
                out: a.out.clone(),
            };
            inspect::episode_filmstrip(&request).map(|line| println!("{line}")).map_err(Into::into)
        }
        Command::View(a) => {
            let request = wksp::pipelines::view::ViewRequest { dir: a.dir.clone(), episode: a.episode, encoder: a.encoder.clone(), out: a.out.clone() };
            wksp::pipelines::view::episode_view(&request).map(|line| println!("{line}")).map_err(Into::into)
        }
        Command::Probe(a) => probe(a),
        Command::Plot(a) => match &a.figure {
            cli::PlotFigure::Events { dir, episode, out } => inspect::events_figure(dir, *episode, out).map(|line| println!("{line}")).map_err(Into::into),
            cli::PlotFigure::Decoder { dir, episode, encoder, out } => {
                use wksp::pipelines::workspace_figures::{WorkspaceFigureRequest, decoder_firing};
                let request = WorkspaceFigureRequest { dir: dir.clone(), episode: *episode, encoder: encoder.clone(), policy: None, out: out.clone() };
                decoder_firing(&request).map(|line| println!("{line}")).map_err(Into::into)
            }
            cli::PlotFigure::Tokens { dir, episode, encoder, policy, out } => {
                use wksp::pipelines::workspace_figures::{WorkspaceFigureRequest, token_trajectory};
                let request =
                    WorkspaceFigureRequest { dir: dir.clone(), episode: *episode, encoder: encoder.clone(), policy: policy.clone(), out: out.clone() };
                token_trajectory(&request).map(|line| println!("{line}")).map_err(Into::into)
            }
            cli::PlotFigure::Attention { dir, encoder, episodes, window, out } => {
                use wksp::pipelines::workspace_figures::{AttentionRequest, encoder_attention};
                let request = AttentionRequest { dir: dir.clone(), encoder: encoder.clone(), episodes: *episodes, window: *window, out: out.clone() };
                encoder_attention(&request).map(|line| println!("{line}")).map_err(Into::into)
            }
            cli::PlotFigure::Manipulation { report, out } => {
                wksp::pipelines::plot::manipulation_figure(report, out).map(|line| println!("{line}")).map_err(Into::into)
            }
        },
        Command::Info(a) => Dataset::open(&a.dir).and_then(|d| inspect::summary(&d, true)).map_err(anyhow::Error::from).and_then(|text| write_stdout(&text)),
        Command::Run(a) => run(a),
        Command::CachePrune(a) => cache_prune(a),
    };
    if let Err(e) = result {
        eprintln!("error: {}", error_line(&e));
        std::process::exit(1);
    }
}

/// `wksp relabel`: corrections from a file or the flags, applied in place.
fn relabel(a: &cli::RelabelArgs) -> Result<()> {
    use wksp::pipelines::relabel::{self, Correction};
    let started = std::time::Instant::now();
    let (corrections, origin) = match (&a.corrections, a.episode, a.frame, &a.answer) {
        (Some(file), ..) => (relabel::read_corrections(file)?, file.display().to_string()),
        (None, Some(episode), Some(frame), Some(answer)) => {
            let answer = relabel::parse_answer(answer).with_context(|| format!("--answer {answer}: expected yes or no"))?;
            (vec![Correction { episode, frame, answer }], "--episode/--frame/--answer".to_string())
        }
        _ => bail!("give --corrections FILE, or --episode E --frame F --answer yes|no"),
    };
    let summary = relabel::relabel(&a.dir, &corrections, &origin)?;
    let seconds = started.elapsed().as_secs_f64();
    if summary.info.is_none() {
        println!("{}: {} corrections, no answer changed; nothing written ({seconds:.2} s)", a.dir.display(), summary.corrections);
        return Ok(());
    }
    println!(
        "relabeled {}: {} frames changed in {} episodes ({} with new events); recomputed {} for {} episodes ({} by the differential rule) in {seconds:.2} s",
        a.dir.display(),
        summary.changed_frames,
        summary.rewritten.len(),
        summary.events_changed,
        if summary.stages.is_empty() { "nothing".to_string() } else { summary.stages.join(" -> ") },
        summary.rewritten.len(),
        summary.recomputed.len(),
    );
    Ok(())
}

/// The error and its causes on one line. wksp's own errors already end with their cause
/// (`path: No such file or directory`), so a cause the line ends with is not repeated.
fn error_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.ends_with(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

/// `base`, then the `--config` file, then the flags `flags` serializes to.
fn resolve_flags<T: Serialize + DeserializeOwned>(base: &T, file: Option<&Path>, flags: &impl Serialize) -> Result<T> {
    Ok(resolve(base, file, flags)?)
}

/// The keys `keys` takes from the labeling parameters of the Franka task `task` (`--task` of
/// label, events and point), as the base table; empty without one.
fn labeling_of(task: Option<&str>, keys: impl Fn(&Labeling) -> toml::Table) -> Result<toml::Table> {
    let Some(task) = task else { return Ok(toml::Table::new()) };
    let labeling = builtin_labeling(task)
        .with_context(|| format!("--task {task}: no labeling parameters for it (cube-drop, drawer-recall, balance-bar, half-and-half)"))?;
    Ok(keys(&labeling))
}

/// `flags` as a table, with `key = default` added when neither the flags nor a config file set it.
fn with_default(flags: &impl Serialize, file: Option<&Path>, key: &str, default: &str) -> Result<toml::Table> {
    let mut table = table_of(flags, "the flags")?;
    if file.is_none() && !table.contains_key(key) {
        table.insert(key.into(), toml::Value::String(default.into()));
    }
    Ok(table)
}

fn collect(args: &cli::CollectArgs) -> Result<()> {
    let config: CollectConfig = resolve_table(toml::Table::new(), args.config.as_deref(), args)
        .or_else(|e| if args.task.is_none() && args.config.is_none() { bail!("--task is required (e.g. --task point-goal): {e}") } else { Err(e.into()) })?;
    let Some(out) = &args.out else { return stream_to(&config, args) };
    let pipeline = PipelineConfig { source: SourceConfig::Collect(config), stages: vec![], output: out.clone(), append: args.dataflow.append };
    let start = std::time::Instant::now();
    let summary = run_with_progress("collect", &pipeline, &args.dataflow)?;
    let wall = start.elapsed().as_secs_f64();
    // The speed figure of the simulator: simulated seconds per wall second, per worker (core).
    if let Some(info) = summary.info.as_ref().filter(|_| !summary.up_to_date && summary.resumed_episodes == 0 && summary.grown_from.is_none()) {
        let simulated = info.total_frames as f64 / f64::from(info.fps);
        let workers = (args.dataflow.workers * args.dataflow.processes) as f64;
        println!(
            "speed: {simulated:.1} s simulated in {wall:.1} s wall on {workers} worker(s): {:.1}x real time, {:.1}x per worker",
            simulated / wall,
            simulated / wall / workers
        );
    }
    Ok(())
}

/// `wksp collect --stream-to ADDR`: this shard's expert episodes streamed to a stream source.
fn stream_to(config: &CollectConfig, args: &cli::CollectArgs) -> Result<()> {
    let address = args.stream_to.as_deref().context("--out or --stream-to is required")?;
    let (k, n) = args
        .shard
        .split_once('/')
        .and_then(|(k, n)| Some((k.trim().parse::<usize>().ok()?, n.trim().parse::<usize>().ok()?)))
        .filter(|(k, n)| k < n)
        .with_context(|| format!("--shard {}: expected K/N with K < N, such as 0/2", args.shard))?;
    let task = config.task.build()?;
    let schema = task.schema();
    let episodes = (k..config.episodes).step_by(n).map(|e| task.demonstrate(config.seed, e as i64).map(|d| d.frames));
    let sent = wksp::pipelines::stream::send_episodes(address, &schema, episodes)?;
    println!("streamed {sent} episodes of {} to {address} (shard {k}/{n})", task.name());
    Ok(())
}

fn tokenize(args: &cli::TokenizeArgs) -> Result<()> {
    use wksp::operators::stages::tokenize::TokenizeConfig;
    let mut config: TokenizeConfig = resolve_flags(&TokenizeConfig::default(), args.config.as_deref(), args)?;
    if let Some(b) = &args.backbone {
        config.backbone = wksp::operators::vision::BackboneConfig::parse(b)?;
    }
    one_stage("tokenize", &args.input, StageConfig::Tokenize(config), &args.out, &args.dataflow)
}

fn label(args: &cli::LabelArgs) -> Result<()> {
    let openai = matches!(args.labeler, Some(cli::LabelerName::OpenAi));
    if openai && (args.false_positive_rate.is_some() || args.false_negative_rate.is_some() || args.seed.is_some()) {
        bail!("--false-positive-rate, --false-negative-rate and --seed are oracle flags; --labeler openai asks a server");
    }
    if !openai && args.vlm.given() {
        bail!("--endpoint, --model, --prompts, --max-in-flight, --cache-dir and --api-key-env need --labeler openai");
    }
    let base = labeling_of(args.task.as_deref(), |l| toml::toml! { sample_rate = (l.sample_rate as i64) })?;
    let config: LabelConfig = resolve_table(base, args.config.as_deref(), &with_default(args, args.config.as_deref(), "labeler", "oracle")?)?;
    one_stage("label", &args.input, StageConfig::Label(config), &args.out, &args.dataflow)
}

fn point(args: &cli::PointArgs) -> Result<()> {
    let p = &args.pointer;
    let openai = matches!(p.kind, Some(cli::PointerName::OpenAi));
    let oracle = matches!(p.kind, Some(cli::PointerName::Oracle)) || (p.kind.is_none() && args.config.is_none());
    if openai && (p.jitter_px.is_some() || p.drop_rate.is_some() || p.seed.is_some()) {
        bail!("--jitter-px, --drop-rate and --seed are oracle flags; --pointer openai asks a server");
    }
    if oracle && (p.vlm.given() || p.format.is_some()) {
        bail!("--format, --endpoint, --model, --prompts, --max-in-flight, --cache-dir and --api-key-env need --pointer openai");
    }
    let mut flags = table_of(args, "the flags")?;
    if args.config.is_none() && args.pointer.kind.is_none() {
        // Without a file or --pointer, the oracle.
        let pointer = flags.entry("pointer").or_insert_with(|| toml::Value::Table(toml::Table::new()));
        if let toml::Value::Table(t) = pointer {
            t.insert("kind".into(), toml::Value::String("oracle".into()));
        }
    }
    let base = labeling_of(args.task.as_deref(), |l| toml::toml! { tracking_interval = (l.tracking_interval) })?;
    let config: wksp::operators::stages::label::PointConfig = resolve_table(base, args.config.as_deref(), &flags)?;
    one_stage("point", &args.input, StageConfig::Point(config), &args.out, &args.dataflow)
}

fn events(args: &cli::EventsArgs) -> Result<()> {
    let rule = args.rule.unwrap_or(RuleName::Wksp);
    let wksp_only = [
        ("min_event_separation_steps", args.min_event_separation_steps.is_some()),
        ("min_segment_positives", args.min_segment_positives.is_some()),
        ("vote_radius", args.vote_radius.is_some()),
    ];
    let keyframe_only = [("ignore_before", args.ignore_before.is_some()), ("cooldown", args.cooldown.is_some()), ("sample_rate", args.sample_rate.is_some())];
    let misplaced = if rule == RuleName::Wksp { &keyframe_only[..] } else { &wksp_only[..] };
    if let Some((flag, _)) = misplaced.iter().find(|(_, given)| *given) {
        let name = if rule == RuleName::Wksp { "wksp" } else { "keyframe" };
        bail!("--{} does not apply to --rule {name}", flag.replace('_', "-"));
    }
    let base = labeling_of(args.task.as_deref(), |l| {
        let config = if rule == RuleName::Wksp { EventsConfig::Wksp(l.wksp) } else { EventsConfig::Keyframe(l.keyframe) };
        toml::Table::try_from(config).unwrap_or_default()
    })?;
    let config: EventsConfig = resolve_table(base, args.config.as_deref(), &with_default(args, args.config.as_deref(), "rule", "wksp")?)?;
    one_stage("events", &args.input, StageConfig::Events(config), &args.out, &args.dataflow)
}

fn salient(args: &cli::SalientArgs) -> Result<()> {
    let config = resolve_flags(&wksp::operators::stages::salient::SalientSetsConfig::default(), args.config.as_deref(), args)?;
    one_stage("salient", &args.input, StageConfig::Salient(config), &args.out, &args.dataflow)
}

fn train_encoder(args: &cli::TrainEncoderArgs) -> Result<()> {
    let flags = &args.training;
    let dataset = Dataset::open(&args.input)?;
    let preset = wksp::pipelines::train::encoder_preset(&dataset, &flags.preset)?;
    let config = resolve_flags(&preset, flags.config.as_deref(), args)?;
    let ((state, episodes), seconds) =
        with_step_bar("train-encoder", config.max_steps, |progress| wksp::pipelines::train::train_encoder_on(&dataset, config.clone(), &flags.out, progress))?;
    let (best, at) = state.best_val.unwrap_or((f64::NAN, 0));
    println!(
        "{}: {} steps on {episodes} episodes in {seconds:.1} s{}; best validation loss {best:.4} at step {at} (model.safetensors); metrics in metrics.parquet",
        flags.out.display(),
        state.step,
        peak_memory(),
    );
    Ok(())
}

/// ", peak resident memory N MB" where the system tells it.
fn peak_memory() -> String {
    wksp::operators::learn::training::peak_resident_mb().map_or_else(String::new, |mb| format!(", peak resident memory {mb:.0} MB"))
}

fn train_policy(args: &cli::TrainPolicyArgs) -> Result<()> {
    let flags = &args.training;
    let params = MethodParams { frames: args.history_frames, stride: args.history_stride, keyframes: args.keyframes };
    let method = Method::from_name(&args.method, &params).map_err(anyhow::Error::msg)?;
    let config = resolve_flags(&wksp::pipelines::train::policy_preset(&flags.preset, method)?, flags.config.as_deref(), args)?;
    let dataset = Dataset::open(&args.input)?;
    let ((state, episodes), seconds) =
        with_step_bar("train-policy", config.max_steps, |progress| wksp::pipelines::train::train_policy_on(&dataset, config.clone(), &flags.out, progress))?;
    let last = state.metrics.last().map_or(f64::NAN, |m| m.loss);
    println!(
        "{}: {} {} steps on {episodes} episodes in {seconds:.1} s{}; last loss {last:.4}; EMA weights in model.safetensors",
        flags.out.display(),
        config.method.name(),
        state.step,
        peak_memory(),
    );
    Ok(())
}

fn latency(args: &cli::LatencyArgs) -> Result<()> {
    use wksp::operators::stages::label::openai::ClientConfig;
    use wksp::pipelines::latency::{LatencyConfig, measure};
    let task = resolve_table(toml::Table::new(), args.rollout.task_config.as_deref(), &args.rollout.task_flags())?;
    let vlm = args.vlm_endpoint.as_ref().map(|url| ClientConfig {
        endpoints: vec![url.clone()],
        model: args.vlm_model.clone().unwrap_or_default(),
        api_key_env: args.vlm_api_key_env.clone().unwrap_or_default(),
        ..ClientConfig::default()
    });
    let config = LatencyConfig { episodes: args.episodes, seed: args.seed, vlm_reply_ms: args.vlm_reply_ms, vlm };
    let report = measure(&args.policies, &task, &config)?;
    print!("{}", report.to_markdown());
    if let Some(out) = &args.out {
        wksp::operators::dataset::writer::write_json(out, &report)?;
        println!("table: {}", out.display());
    }
    Ok(())
}

fn eval(args: &cli::EvalArgs) -> Result<()> {
    use wksp::operators::learn::policy::deployment::KeyframeFlags;
    use wksp::pipelines::eval::{EvalRequest, run_eval, run_remote_eval};
    let task = resolve_table(toml::Table::new(), args.rollout.task_config.as_deref(), &args.rollout.task_flags())?;
    let bar = ProgressBar::new(args.episodes as u64);
    bar.set_style(
        ProgressStyle::with_template("eval [{bar:30}] {pos}/{len} episodes {elapsed}").unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> "),
    );
    let (summary, who) = match (&args.server, &args.policy) {
        (Some(server), _) => {
            let result = run_remote_eval(server, &task, args.episodes, args.seed, args.wave, &args.out, |done, _| bar.set_position(done as u64));
            bar.finish_and_clear();
            (result?, format!("{server} (served)"))
        }
        (None, Some(policy)) => {
            let request = EvalRequest {
                policy: policy.clone(),
                task,
                encoder: args.encoder.clone(),
                episodes: args.episodes,
                seed: args.seed,
                false_positive_rate: args.false_positive_rate,
                false_negative_rate: args.false_negative_rate,
                vlm_endpoint: args.vlm_endpoint.clone(),
                vlm_api_key_env: args.vlm_api_key_env.clone(),
                keyframe: KeyframeFlags {
                    ignore_before: args.ignore_before,
                    sample_rate: args.sample_rate,
                    cooldown: args.cooldown,
                    max_events: args.max_events,
                },
                wave: args.wave,
                workers: args.workers,
                out: args.out.clone(),
                record: args.record.clone(),
                videos: args.videos,
            };
            let shown = bar.clone();
            let result = run_eval(&request, Some(std::sync::Arc::new(move |done, _| shown.set_position(done as u64))));
            bar.finish_and_clear();
            let (summary, recorded) = result?;
            if let (Some(dir), Some(info)) = (&args.record, recorded) {
                println!("{}: {} rollouts, {} frames", dir.display(), info.total_episodes, info.total_frames);
            }
            (summary, policy.display().to_string())
        }
        (None, None) => anyhow::bail!("eval needs a policy run directory or --server"),
    };
    println!(
        "{who}: {} success {}/{} = {:.1}% (95% interval {:.1}% to {:.1}%), outcomes {:?}, {:.2} ms per replan; per episode: {}",
        summary.method,
        summary.successes,
        summary.episodes,
        100.0 * summary.success_rate,
        100.0 * summary.interval[0],
        100.0 * summary.interval[1],
        summary.outcomes,
        summary.mean_replan_ms,
        args.out.join("episodes.parquet").display()
    );
    Ok(())
}

/// `wksp export-policy RUN --lerobot OUT`.
fn export_policy(a: &cli::ExportPolicyArgs) -> Result<()> {
    let summary = wksp::pipelines::export::export_lerobot_policy(&a.policy, &a.lerobot, a.robot_state_dims)?;
    println!(
        "{}: LeRobot diffusion policy, {} tensors; observation.state {} and observation.environment_state {} components",
        summary.out.display(),
        summary.tensors,
        summary.split.0,
        summary.split.1
    );
    Ok(())
}

/// `wksp bench --serve`: the policy server under N clients.
fn bench_serve(args: &cli::BenchArgs) -> Result<()> {
    use wksp::operators::learn::policy::deployment::KeyframeFlags;
    let policy = args.serve.as_deref().context("--serve names the policy run")?;
    let table: toml::Table = toml::from_str(&format!("task = \"{}\"", args.serve_task))?;
    let task: wksp::pipelines::TaskConfig = resolve_table(table, args.serve_task_config.as_deref(), &toml::Table::new())?;
    let task = task.build()?;
    let loaded = wksp::pipelines::eval::load_policy(policy, args.encoder.as_deref(), None, None, KeyframeFlags::default(), 0)?;
    let report = wksp::pipelines::serve::load::measure(&loaded, task.as_ref(), &args.clients, args.serve_episodes, 1_000_003)?;
    println!(
        "{} policy {} on {}, {} episodes per client; in process: {:.2} ms per replanning step (p50)",
        loaded.policy.run.conditioning.method.name(),
        policy.display(),
        task.name(),
        args.serve_episodes,
        report.in_process_p50_ms
    );
    println!("| clients | replans | replans/s | p50 ms | p99 ms | mean batch |");
    println!("|---|---|---|---|---|---|");
    for r in &report.rows {
        println!("| {} | {} | {:.1} | {:.2} | {:.2} | {:.2} |", r.clients, r.replans, r.replans_per_s, r.p50_ms, r.p99_ms, r.mean_batch);
    }
    Ok(())
}

/// `wksp serve`: until SIGINT or SIGTERM, after which the requests in flight finish.
fn serve(args: &cli::ServeArgs) -> Result<()> {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use wksp::operators::learn::policy::deployment::KeyframeFlags;
    use wksp::pipelines::serve::{ServeConfig, serve};
    let idle_ok = args.idle_timeout.is_finite() && args.idle_timeout > 0.0 && args.idle_timeout <= 1e7;
    if !(idle_ok && (0.0..=1000.0).contains(&args.batch_window_ms)) {
        anyhow::bail!("--idle-timeout must be a number of seconds in (0, 1e7] and --batch-window-ms in [0, 1000]");
    }
    let loaded = wksp::pipelines::eval::load_policy(
        &args.policy,
        args.encoder.as_deref(),
        args.false_positive_rate,
        args.false_negative_rate,
        KeyframeFlags::default(),
        0,
    )?;
    let config = ServeConfig {
        listen: args.listen.clone(),
        threads: args.threads,
        idle_timeout: std::time::Duration::from_secs_f64(args.idle_timeout),
        max_sessions: args.max_sessions,
        batch_window: std::time::Duration::from_secs_f64(args.batch_window_ms / 1e3),
        vlm_endpoint: args.vlm_endpoint.clone(),
        vlm_api_key_env: args.vlm_api_key_env.clone(),
        ..ServeConfig::default()
    };
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed)).context("installing the SIGINT/SIGTERM handler")?;
    let method = loaded.policy.run.conditioning.method.name().to_string();
    let stats = serve(&loaded, &config, &stop, |addr| eprintln!("wksp serve: {method} policy {} on http://{addr}/v1 (Ctrl-C stops)", args.policy.display()))?;
    eprintln!(
        "wksp serve: stopped after {} requests ({} refused), {} replans in {} batches, {} sessions expired",
        stats.requests, stats.refused, stats.replans, stats.batches, stats.expired
    );
    Ok(())
}

fn probe(args: &cli::ProbeArgs) -> Result<()> {
    use wksp::pipelines::probe::{ProbeConfig, probe};
    let config = resolve_flags(&ProbeConfig::default(), None, args)?;
    let report = probe(&args.dir, &config)?;
    let markdown = report.to_markdown();
    print!("{markdown}");
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        wksp::pipelines::experiments::write_report(out, &report, &markdown)?;
    }
    Ok(())
}

fn run(args: &cli::RunArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.pipeline).with_context(|| format!("reading {}", args.pipeline.display()))?;
    let mut config = PipelineConfig::from_toml(&text, &args.pipeline.display().to_string())?;
    if let Some(out) = &args.out {
        config.output = out.clone();
    }
    config.append |= args.dataflow.append;
    if args.follow {
        return follow(&config, args);
    }
    if let SourceConfig::Stream(stream) = &config.source {
        // Ctrl-C ends the streams; the episodes complete by then are committed.
        ctrlc::set_handler(wksp::pipelines::stream::stop_streams).context("installing the Ctrl-C handler")?;
        eprintln!("wksp run: listening on {} for {} sender(s) (Ctrl-C stops)", stream.listen, stream.senders);
    }
    let summary = run_with_progress("run", &config, &args.dataflow)?;
    if summary.info.is_some() {
        write_stdout(&inspect::summary(&Dataset::open(&summary.output)?, false)?)?;
    }
    if !summary.failures.is_empty() {
        eprintln!("wksp run: {} stream(s) failed (above); their episodes in progress were dropped, the rest is committed", summary.failures.len());
    }
    Ok(())
}

/// `wksp run --follow`: one line per batch appended, until Ctrl-C.
fn follow(config: &PipelineConfig, args: &cli::RunArgs) -> Result<()> {
    use std::sync::atomic::{AtomicBool, Ordering};
    use wksp::pipelines::follow::{FollowOptions, follow_pipeline};
    if args.dataflow.processes > 1 {
        bail!("--follow runs in one process (its worker threads: --workers); the processes of a cluster would each see the input at their own moments");
    }
    if !(args.poll.is_finite() && args.poll > 0.0 && args.poll <= 3600.0) {
        bail!("--poll must be a number of seconds in (0, 3600], not {}", args.poll);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed)).context("installing the SIGINT/SIGTERM handler")?;
    let options = FollowOptions { poll: std::time::Duration::from_secs_f64(args.poll), stop };
    eprintln!("wksp run: following {} into {} (Ctrl-C stops)", source_path(config), config.output.display());
    let mut report = |summary: &RunSummary| {
        if let Some(info) = summary.info.as_ref().filter(|_| !summary.up_to_date) {
            let from = summary.grown_from.unwrap_or(0);
            println!(
                "{}: {} new episodes, {} episodes, {} frames",
                summary.output.display(),
                info.total_episodes - from,
                info.total_episodes,
                info.total_frames
            );
        }
    };
    let workers = || args.dataflow.workers().map_err(|e| wksp::operators::Error::Config(e.to_string()));
    let batches = follow_pipeline(config, &workers, args.dataflow.writer(), None, &options, &mut report)?;
    eprintln!("wksp run: stopped after {batches} batches; {} is complete", config.output.display());
    Ok(())
}

fn source_path(config: &PipelineConfig) -> String {
    match &config.source {
        SourceConfig::Dataset { path } => path.display().to_string(),
        SourceConfig::Collect(_) => "a collect source".into(),
        SourceConfig::Stream(stream) => format!("a stream on {}", stream.listen),
    }
}

fn cache_prune(args: &cli::CachePruneArgs) -> Result<()> {
    if !(args.max_mb.is_finite() && args.max_mb >= 0.0) {
        bail!("--max-mb must be a size in MB (>= 0), got {}", args.max_mb);
    }
    let report = wksp::operators::stages::label::openai::cache::prune(&args.dir, (args.max_mb * 1e6) as u64)?;
    let mb = |b: u64| b as f64 / 1e6;
    println!(
        "{}: kept {} replies ({:.1} MB), removed {} ({:.1} MB), least recently used first",
        args.dir.display(),
        report.kept,
        mb(report.kept_bytes),
        report.removed,
        mb(report.removed_bytes)
    );
    Ok(())
}

fn quickstart(out: &Path) -> Result<()> {
    println!("PointGoal (paper section 2): does each method remember a goal shown once, as the horizon L grows?");
    println!("Collect, label, events, salient sets, workspace encoder, four diffusion policies, closed-loop rollouts (preset quick).\n");
    point_goal_experiment("quick", None, &toml::Table::new(), out)
}

/// An ablation's report, and where its files are (beside the manipulation run's in `dir`).
fn print_ablation(markdown: &str, dir: &Path, stem: &str) {
    println!("\n{markdown}\nReport: {0}/{stem}.md, {0}/{stem}.json, {0}/{stem}.png.", dir.display());
}

/// The manipulation experiment's config from `preset`, with `--config`'s keys, the flags and
/// `--backbone` laid over it.
fn manipulation_config(
    args: &ExperimentArgs,
    preset: wksp::pipelines::experiments::manipulation::ManipulationExperimentConfig,
) -> Result<wksp::pipelines::experiments::manipulation::ManipulationExperimentConfig> {
    let mut config = resolve_flags(&preset, args.config.as_deref(), &args.flags())?;
    if let Some(b) = &args.backbone {
        config.backbone = wksp::operators::vision::BackboneConfig::parse(b)?;
    }
    Ok(config)
}

fn experiment(args: &ExperimentArgs) -> Result<()> {
    use wksp::operators::vision::patch::SupervisionTarget;
    use wksp::pipelines::experiments::image_label_noise::{ImageLabelNoiseConfig, run_image_label_noise};
    use wksp::pipelines::experiments::jitter::{JitterConfig, run_jitter_experiment};
    use wksp::pipelines::experiments::label_noise::{LabelNoiseConfig, run_label_noise};
    use wksp::pipelines::experiments::manipulation::{ManipulationExperimentConfig, run_manipulation_experiment};
    use wksp::pipelines::experiments::noise_success::{NoiseSuccessConfig, run_noise_success};
    use wksp::pipelines::experiments::supervision::{SupervisionExperimentConfig, run_supervision_experiment};
    let started = std::time::Instant::now();
    let log = |line: &str| println!("[{:>5.0} s] {line}", started.elapsed().as_secs_f64());
    let (file, flags) = (args.config.as_deref(), args.flags());
    let markdown = match args.experiment {
        ExperimentName::PointGoal => return point_goal_experiment(&args.preset, file, &flags, &args.out),
        ExperimentName::LabelNoise => {
            println!("PointGoal (paper section 2): collect expert demos, label them with a noisy oracle, post-process events with both rules.\n");
            run_label_noise(&resolve_flags(&LabelNoiseConfig::default(), file, &flags)?, &args.out, &log)?.to_markdown()
        }
        ExperimentName::Manipulation => {
            let config = manipulation_config(args, ManipulationExperimentConfig::preset(&args.preset)?)?;
            run_manipulation_experiment(&config, &args.out, &log)?.to_markdown()
        }
        ExperimentName::Supervision => {
            let preset = SupervisionExperimentConfig::preset(&args.preset)?;
            let targets = match &args.targets {
                Some(names) => names
                    .iter()
                    .map(|n| {
                        serde_json::from_value::<SupervisionTarget>(serde_json::Value::String(n.clone()))
                            .with_context(|| format!("--targets: '{n}' is not a supervision target (patch, point, image)"))
                    })
                    .collect::<Result<_>>()?,
                None => preset.targets,
            };
            let config = SupervisionExperimentConfig { manipulation: manipulation_config(args, preset.manipulation)?, targets };
            let markdown = run_supervision_experiment(&config, &args.out, &log)?.to_markdown();
            print_ablation(&markdown, &args.out, "supervision");
            return Ok(());
        }
        ExperimentName::NoiseSuccess => {
            let preset = NoiseSuccessConfig::preset(&args.preset)?;
            let config = NoiseSuccessConfig {
                manipulation: manipulation_config(args, preset.manipulation)?,
                noise_rates: args.noise_rates.clone().unwrap_or(preset.noise_rates),
                methods: args.methods.clone().unwrap_or(preset.methods),
            };
            let markdown = run_noise_success(&config, &args.out, &log)?.to_markdown();
            print_ablation(&markdown, &args.out, &config.stem());
            return Ok(());
        }
        ExperimentName::Jitter => {
            let preset = JitterConfig::preset(&args.preset)?;
            let config = JitterConfig {
                manipulation: manipulation_config(args, preset.manipulation)?,
                shift_frames: args.shift_frames.clone().unwrap_or(preset.shift_frames),
            };
            let markdown = run_jitter_experiment(&config, &args.out, &log)?.to_markdown();
            print_ablation(&markdown, &args.out, "jitter");
            return Ok(());
        }
        ExperimentName::ImageLabelNoise => {
            run_image_label_noise(&resolve_flags(&ImageLabelNoiseConfig::default(), file, &flags)?, &args.out, &log)?.to_markdown()
        }
    };
    println!("\n{markdown}");
    println!(
        "Report: {0}/report.md, {0}/report.json; datasets under {0}/ (read them with DuckDB, Polars or pandas; `wksp info DIR` summarizes one).",
        args.out.display()
    );
    Ok(())
}

fn point_goal_experiment(preset: &str, file: Option<&Path>, flags: &toml::Table, out: &Path) -> Result<()> {
    use wksp::pipelines::experiments::point_goal::{PointGoalExperimentConfig, render_markdown, run_point_goal_experiment};
    let config = resolve_flags(&PointGoalExperimentConfig::preset(preset)?, file, flags)?;
    let started = std::time::Instant::now();
    let log = |line: &str| println!("[{:>5.0} s] {line}", started.elapsed().as_secs_f64());
    let report = run_point_goal_experiment(&config, out, &log)?;
    println!("\n{}", render_markdown(&report));
    println!("Report: {0}/report.md, {0}/report.json; plot: {0}/success_vs_horizon.png", out.display());
    Ok(())
}

/// Runs one stage over a dataset into `out` and prints the output's summary: what every
/// single-stage verb does.
fn one_stage(label: &str, input: &Path, stage: StageConfig, out: &Path, dataflow: &DataflowArgs) -> Result<()> {
    let pipeline =
        PipelineConfig { source: SourceConfig::Dataset { path: input.to_path_buf() }, stages: vec![stage], output: out.to_path_buf(), append: dataflow.append };
    let summary = run_with_progress(label, &pipeline, dataflow)?;
    write_stdout(&inspect::summary(&Dataset::open(&summary.output)?, false)?)
}

fn run_with_progress(label: &str, config: &PipelineConfig, dataflow: &DataflowArgs) -> Result<RunSummary> {
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} episodes {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(label.to_string());
    let b = bar.clone();
    let progress: Progress = Arc::new(move |done, total| {
        b.set_length(total as u64);
        b.set_position(done as u64);
    });
    let summary = run_pipeline(config, dataflow.workers()?, dataflow.writer(), Some(progress));
    bar.finish_and_clear();
    let summary = summary?;
    if summary.up_to_date {
        println!("{}: up to date (same pipeline and input); nothing to do", summary.output.display());
    } else if let Some(info) = &summary.info {
        let resumed = if summary.resumed_episodes > 0 { format!(", resumed after {} episodes", summary.resumed_episodes) } else { String::new() };
        match summary.grown_from {
            Some(from) => println!(
                "{}: appended {} episodes to {}: {} episodes, {} frames{resumed}",
                summary.output.display(),
                info.total_episodes - from,
                from,
                info.total_episodes,
                info.total_frames
            ),
            None => println!("{}: wrote {} episodes, {} frames{resumed}", summary.output.display(), info.total_episodes, info.total_frames),
        }
    }
    if let Some((ok, n)) = summary.expert_success.filter(|(_, n)| *n > 0) {
        println!("expert success: {ok}/{n} = {:.1}%", 100.0 * ok as f64 / n as f64);
    }
    Ok(summary)
}

/// Runs `train` with a progress bar over `steps` showing the loss; returns its result and the seconds it took.
fn with_step_bar<S>(label: &str, steps: u64, train: impl FnOnce(&mut dyn FnMut(u64, u64, f64) -> bool) -> wksp::operators::Result<S>) -> Result<(S, f64)> {
    let bar = ProgressBar::new(steps);
    bar.set_style(
        ProgressStyle::with_template(&format!("{label} [{{bar:30}}] {{pos}}/{{len}} steps {{msg}} {{elapsed}}"))
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let started = std::time::Instant::now();
    // Logs (stderr not a terminal) get no bar: a line every twentieth of the run instead.
    let plain = !std::io::stderr().is_terminal();
    let every = steps.div_ceil(20).max(1);
    let result = train(&mut |step, _, loss| {
        bar.set_position(step);
        bar.set_message(format!("loss {loss:.4}"));
        if plain && (step.is_multiple_of(every) || step == steps) {
            eprintln!("{label}: step {step}/{steps}, loss {loss:.4}, {:.0} s", started.elapsed().as_secs_f64());
        }
        true
    });
    bar.finish_and_clear();
    Ok((result?, started.elapsed().as_secs_f64()))
}

/// Writes `text` to stdout; a reader that closed the pipe early (`wksp info D | head`) is not
/// an error.
fn write_stdout(text: &str) -> Result<()> {
    use std::io::Write;
    match std::io::stdout().lock().write_all(text.as_bytes()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        other => Ok(other?),
    }
}

/// The PointGoal experiment (and the quickstart) runs its cells on parallel threads (`jobs`), so
/// each candle op runs on one thread there; the other experiments train one model at a time and
/// keep candle's pool: measured on 2 cores with 2 jobs, a policy step takes 104 ms this way and 158 ms with
/// candle's 2-thread pool spinning against the other job (`examples/policy_step_timing.rs`).
/// `wksp bench --threads N` runs candle's pool on N threads. A dataflow verb on W timely workers
/// sets RAYON_NUM_THREADS to cores / W, which the W workers' candle ops then share, instead of
/// each spinning a pool of all cores against the others: `wksp tokenize D --workers 2` over 30
/// CubeDrop episodes took 21.9-23.5 s with candle's default pool and 9.7-11.1 s with
/// RAYON_NUM_THREADS=1 (2 cores, another build running). On many cores this leaves cores idle
/// (the workers share cores / W threads); RAYON_NUM_THREADS, where set, wins.
fn candle_threads_for(command: &Command) {
    let unset = std::env::var_os("RAYON_NUM_THREADS").is_none();
    let threads = match command {
        Command::Quickstart(_) | Command::Experiment(ExperimentArgs { experiment: ExperimentName::PointGoal, .. }) if unset => 1,
        Command::Bench(a) => a.threads.max(1),
        command if unset => match dataflow_workers(command) {
            Some(workers) if workers > 1 => (std::thread::available_parallelism().map_or(1, |n| n.get()) / workers).max(1),
            _ => return,
        },
        _ => return,
    };
    // SAFETY: called at the start of `main`, before this process starts any thread, so no
    // other thread can read the environment concurrently.
    #[allow(unsafe_code)]
    unsafe {
        std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    }
}

/// The timely workers per process of a verb that runs a dataflow.
fn dataflow_workers(command: &Command) -> Option<usize> {
    Some(match command {
        Command::Collect(a) => a.dataflow.workers,
        Command::Tokenize(a) => a.dataflow.workers,
        Command::Label(a) => a.dataflow.workers,
        Command::Point(a) => a.dataflow.workers,
        Command::Events(a) => a.dataflow.workers,
        Command::Salient(a) => a.dataflow.workers,
        Command::Encode(a) => a.dataflow.workers,
        Command::Run(a) => a.dataflow.workers,
        Command::Eval(a) => a.workers,
        _ => return None,
    })
}

/// Keeps freed memory in the heap instead of returning it to the kernel, unless
/// `WKSP_KEEP_FREED_MEMORY=0`. candle allocates a fresh buffer per op, and whole-episode batches
/// make many of them tens of megabytes: glibc would map and unmap each, and the kernel zero
/// every page again (`wksp bench --presets image` with and without it measures the cost).
fn keep_freed_memory() {
    if std::env::var_os("WKSP_KEEP_FREED_MEMORY").is_some_and(|v| v == "0") {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called at the start of `main`, before
    // any thread exists.
    #[allow(unsafe_code)]
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}
