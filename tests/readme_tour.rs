//! The README's CLI tour runs as written, at tiny sizes: every `wksp` command of the first `sh`
//! block under "## CLI tour", in order, in one working directory, so the tour cannot drift from
//! the code. Sizes shrink by the rewrites in [`shrink`]; a line that needs what a test machine
//! lacks runs as the alternative its own comment gives, or is skipped, each named in
//! [`substitute`].

use std::path::Path;
use std::process::Command;

/// The tour's commands: continuation lines joined, comments dropped, `;` split, `&` dropped.
fn tour_commands(readme: &str) -> Vec<Vec<String>> {
    let section = readme.split("## CLI tour").nth(1).expect("README has a CLI tour");
    let block = section.split("```sh").nth(1).and_then(|b| b.split("```").next()).expect("the tour has an sh block");
    let joined = block.replace("\\\n", " ");
    joined
        .lines()
        .map(|l| l.split(" #").next().unwrap_or(""))
        .filter(|l| !l.trim_start().starts_with('#'))
        .flat_map(|l| l.split(';').map(str::to_string).collect::<Vec<_>>())
        .map(|c| c.trim().trim_end_matches('&').trim().to_string())
        .filter(|c| !c.is_empty())
        .map(|c| c.split_whitespace().map(String::from).collect())
        .collect()
}

/// A command the test machine cannot run as written: its documented alternative, or None to
/// skip it (with the reason).
fn substitute(args: &[String], repo: &Path) -> Option<Vec<String>> {
    let line = args.join(" ");
    let to = |s: &str| Some(s.split_whitespace().map(String::from).collect());
    if args[1] == "bench" && line.contains("--online") {
        return to("wksp bench --online --online-episodes 20"); // the same steps over a small dataset
    }
    if args[1] == "bench" {
        return None; // timings: `bench_times_every_quick_case_in_candle` in tests/cli.rs; PyTorch needs bench/requirements.txt
    }
    if line.contains(" -n 2 ") {
        return None; // two processes over TCP: `two_processes_write_the_same_dataset_as_one` in tests/cli.rs
    }
    if line.contains("--labeler openai") {
        return to("wksp label T --labeler oracle --task cube-drop --out L"); // no VLM server: the line's "or --labeler oracle"
    }
    if line.contains("--pointer openai") {
        return to("wksp point EV --pointer oracle --jitter-px 2 --drop-rate 0.1 --task cube-drop --out PT"); // no pointing server: the line's alternative
    }
    if line.contains("dinov3:") {
        // No downloaded weights: the tiny DINOv3 ConvNeXt directory of the goldens, on the 64x64 frames.
        let dino = repo.join("data/golden/dinov3-convnext-tiny");
        return Some(vec![
            "wksp".into(),
            "tokenize".into(),
            "CD".into(),
            "--backbone".into(),
            format!("dinov3:{}", dino.display()),
            "--out".into(),
            "T2".into(),
        ]);
    }
    Some(args.to_vec())
}

/// Tiny sizes: few episodes, short training, short Franka rollouts.
fn shrink(mut args: Vec<String>, dir: &Path) -> Vec<String> {
    let verb = args[1].clone();
    for i in 0..args.len().saturating_sub(1) {
        match args[i].as_str() {
            "--episodes" => {
                let n: usize = args[i + 1].parse().unwrap();
                args[i + 1] = n.min(if verb == "eval" { 2 } else { 3 }).to_string();
            }
            "--preset" if args[i + 1] == "quick" => args[i + 1] = "test".into(),
            "--max-steps" if verb == "train-encoder" || verb == "train-policy" => args[i + 1] = "2".into(),
            _ => {}
        }
    }
    let has = |args: &[String], flag: &str| args.iter().any(|a| a == flag);
    if verb == "train-encoder" || verb == "train-policy" {
        if !has(&args, "--preset") {
            args.extend(["--preset".into(), "test".into()]);
        }
        if !has(&args, "--max-steps") {
            args.extend(["--max-steps".into(), "2".into()]);
        }
    }
    if verb == "eval" && !has(&args, "--episodes") {
        args.extend(["--episodes".into(), "2".into()]);
    }
    if (verb == "eval" || verb == "latency") && has(&args, "--task") {
        args.extend(["--max-steps".into(), "20".into()]);
    }
    if verb == "experiment" && args[2] == "point-goal" {
        let config = dir.join("tiny-experiment.toml");
        std::fs::write(
            &config,
            "demos = [12]\nmethods = [\"keyframe\", \"wksp\"]\n[encoder]\nmax_steps = 4\neval_every = 2\n[policy]\nmax_steps = 3\n[eval]\nepisodes = 5\n",
        )
        .unwrap();
        args.extend(["--horizons".into(), "8".into(), "--config".into(), config.display().to_string()]);
    }
    args
}

#[test]
fn the_readme_cli_tour_runs_as_written_at_tiny_sizes() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(repo.join("README.md")).unwrap();
    let commands = tour_commands(&readme);
    assert!(commands.len() > 30, "{} commands found", commands.len());
    let dir = tempfile::tempdir().unwrap();
    // `wksp run data/pipelines/...` reads the repository's pipeline files.
    std::os::unix::fs::symlink(repo.join("data"), dir.path().join("data")).unwrap();
    let (mut ran, mut skipped) = (0, 0);
    for args in &commands {
        assert_eq!(args[0], "wksp", "the tour's commands are wksp commands: {args:?}");
        let Some(args) = substitute(args, repo) else {
            skipped += 1;
            continue;
        };
        let args = shrink(args, dir.path());
        let out = Command::new(env!("CARGO_BIN_EXE_wksp")).args(&args[1..]).current_dir(dir.path()).output().unwrap();
        assert!(out.status.success(), "README tour: `{}` failed:\n{}", args.join(" "), String::from_utf8_lossy(&out.stderr));
        ran += 1;
    }
    assert!(ran >= 30 && skipped <= 4, "ran {ran}, skipped {skipped}");
}
