//! Milliseconds per replan of a trained policy as its batch grows: how much the server's
//! batching can save. `cargo run --example replan_batch_timing -- RUN [repeats]` prints the
//! median `act_rows` time per batch size of 1 to 32 (set RAYON_NUM_THREADS to compare candle's
//! thread counts).
use std::time::Instant;

use wksp::operators::learn::policy::train::TrainedPolicy;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let run = args.next().ok_or_else(|| anyhow::anyhow!("usage: replan_batch_timing RUN [repeats]"))?;
    let repeats: usize = args.next().map_or(Ok(30), |s| s.parse())?;
    let policy = TrainedPolicy::load(std::path::Path::new(&run))?;
    let width = policy.run.conditioning.cond_dim();
    println!("RAYON_NUM_THREADS={}", std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "(unset)".into()));
    for batch in [1usize, 2, 4, 8, 16, 32] {
        // Condition rows inside the normalized range; the time does not depend on their values.
        let cond = vec![0.1f32; batch * width];
        let seeds: Vec<u64> = (0..batch as u64).collect();
        let mut ms: Vec<f64> = (0..repeats)
            .map(|_| {
                let started = Instant::now();
                policy.act_rows(&cond, &seeds).map(|_| started.elapsed().as_secs_f64() * 1e3)
            })
            .collect::<Result<_, _>>()?;
        ms.sort_by(f64::total_cmp);
        let median = ms[ms.len() / 2];
        println!("batch {batch:>2}: {median:7.2} ms, {:6.2} ms per row", median / batch as f64);
    }
    Ok(())
}
