//! Open-loop fit: a trained policy's action chunks beside the expert's on demo episodes, from
//! the demos' own conditions (no rollout, so no drift): does the policy fit its demonstrations?
//! `cargo run --example policy_probe -- POLICY_DIR DATASET_DIR [EPISODES]` (default 3) prints,
//! per action component, the mean absolute error of the executed part of each chunk (its first
//! `action_horizon` actions, replanned every `action_horizon` steps as in closed loop), in the
//! action's units, beside the component's spread in the demos (max - min); and the first
//! chunk of the first episode beside the expert's.
use std::path::PathBuf;

use wksp::operators::dataset::Dataset;
use wksp::operators::learn::policy::train::{TrainedPolicy, load_episodes, window};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [policy_dir, dataset] = [0, 1].map(|i| PathBuf::from(args.get(i).expect("usage: policy_probe POLICY_DIR DATASET_DIR [EPISODES]")));
    let count: usize = args.get(2).map_or(Ok(3), |n| n.parse())?;
    let policy = TrainedPolicy::load(&policy_dir)?;
    let (episodes, _) = load_episodes(&Dataset::open(&dataset)?, &policy.run.conditioning.method, policy.run.training.image.clone().as_mut())?;
    let pc = &policy.run.training.policy;
    let norm = &policy.run.normalizers.action;
    let dims = norm.min.len();
    let (mut error, mut n) = (vec![0f64; dims], 0usize);
    for e in episodes.iter().take(count) {
        for t in (0..e.actions.len()).step_by(pc.action_horizon) {
            let mut cond = Vec::new();
            policy.condition(&e.history, t, &mut cond)?;
            let (mut unused, mut expert) = (Vec::new(), Vec::new());
            window(&policy.run.conditioning, pc, e, t, &mut unused, &mut expert);
            let expert = norm.denormalize(&expert);
            let chunk = &policy.act(&cond, t as u64)?[0];
            if t == 0 && e.episode == episodes[0].episode {
                println!("the first chunk of episode {}, policy | expert:", e.episode);
                let row = |a: &[f32]| a.iter().map(|v| format!("{v:+.3}")).collect::<Vec<_>>().join(" ");
                for (k, action) in chunk.iter().enumerate() {
                    println!("  {k}: {} | {}", row(action), row(&expert[k * dims..(k + 1) * dims]));
                }
            }
            for k in (pc.obs_horizon - 1..pc.obs_horizon - 1 + pc.action_horizon).filter(|&k| t + k < e.actions.len() + pc.obs_horizon - 1) {
                for (d, err) in error.iter_mut().enumerate() {
                    *err += f64::from((chunk[k][d] - expert[k * dims + d]).abs());
                }
                n += 1;
            }
        }
    }
    println!("{n} actions of {} episodes: mean |policy - expert| per action component (demo spread)", count.min(episodes.len()));
    for (d, err) in error.iter().enumerate() {
        println!("  {d}: {:.4} ({:.4})", err / n.max(1) as f64, norm.max[d] - norm.min[d]);
    }
    Ok(())
}
