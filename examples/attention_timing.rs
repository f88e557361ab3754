//! Times the attention op, forward and backward, on one batch of whole-episode heads:
//! `cargo run --example attention_timing [-- BATCH TOKENS HEAD_WIDTH]` (defaults 8 1437 16: 8
//! five-cube CubeDrop episodes of 479 steps, 3 tokens each, 4 heads of 16). Prints the best of 5.
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use wksp::operators::models::flash_attention::attention;

fn main() -> candle_core::Result<()> {
    let args: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let (b, t, d) = (args.first().copied().unwrap_or(8), args.get(1).copied().unwrap_or(1437), args.get(2).copied().unwrap_or(16));
    let shape = (b, 4, t, d);
    let [q, k, v] = [0, 1, 2].map(|_| Var::from_tensor(&Tensor::randn(0f32, 1., shape, &Device::Cpu).unwrap()).unwrap());
    let (mut fwd, mut bwd) = (f64::MAX, f64::MAX);
    for _ in 0..5 {
        let start = Instant::now();
        let out = attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), 0.25, true)?;
        let mid = Instant::now();
        let grads = out.sqr()?.sum_all()?.backward()?;
        let end = Instant::now();
        assert!(grads.get(q.as_tensor()).is_some());
        fwd = fwd.min((mid - start).as_secs_f64() * 1e3);
        bwd = bwd.min((end - mid).as_secs_f64() * 1e3);
    }
    println!("attention [{b}, 4, {t}, {d}] causal: forward {fwd:.1} ms, backward {bwd:.1} ms (best of 5)");
    Ok(())
}
