//! Prints a trained policy's action chunks beside the expert's on a few demo episodes.
//! `cargo run --example policy_probe -- POLICY_DIR DATASET_DIR`
use std::path::PathBuf;

use wksp::operators::dataset::Dataset;
use wksp::operators::learn::policy::train::{TrainedPolicy, load_episodes, window};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<PathBuf> = std::env::args().skip(1).map(PathBuf::from).collect();
    let policy = TrainedPolicy::load(&args[0])?;
    let (episodes, _) = load_episodes(&Dataset::open(&args[1])?, &policy.run.conditioning.method, policy.run.training.image.clone().as_mut())?;
    let pc = &policy.run.training.policy;
    for e in episodes.iter().take(3) {
        for t in (0..e.actions.len()).step_by(pc.action_horizon) {
            let (mut cond, mut actions) = (Vec::new(), Vec::new());
            window(&policy.run.conditioning, pc, e, t, &mut cond, &mut actions);
            let chunk = policy.act(&cond, t as u64)?;
            let got: Vec<String> = chunk[0].iter().map(|a| format!("{:+.2}", a[0])).collect();
            let want: Vec<String> = policy.run.normalizers.action.denormalize(&actions).iter().map(|a| format!("{a:+.2}")).collect();
            println!(
                "episode {} t {t}: cond {:?}\n  policy {}\n  expert {}",
                e.episode,
                cond.iter().map(|c| format!("{c:+.2}")).collect::<Vec<_>>().join(" "),
                got.join(" "),
                want.join(" ")
            );
        }
    }
    Ok(())
}
