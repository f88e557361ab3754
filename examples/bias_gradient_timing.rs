//! Why `models::linear` adds biases through a matmul: the backward of a bias added by
//! `broadcast_add` to a `[2128, 64, 64]` layer output (what candle-nn's `Linear` does; the
//! pooler's keys of one batch of 16 BalanceBar episodes, 133 frames x 64 patches) against the
//! same bias added through `repeat_rows` to its `[2128 * 64, 64]` rows. Only the bias is a
//! variable, so `backward()` times its gradient alone. Prints milliseconds, three times.
//! `cargo run --example bias_gradient_timing`.

use std::time::Instant;

use candle_core::{Device, Result, Tensor, Var};
use wksp::operators::models::linear::repeat_rows;

fn main() -> Result<()> {
    let rows = 2128 * 64;
    let x = Tensor::randn(0f32, 1., (rows, 64), &Device::Cpu)?;
    let x3 = x.reshape((2128, 64, 64))?;
    let bias = Var::randn(0f32, 1., 64, &Device::Cpu)?;
    for _ in 0..3 {
        let broadcast = x3.broadcast_add(bias.as_tensor())?.sum_all()?;
        let started = Instant::now();
        let a = broadcast.backward()?;
        let broadcast_ms = started.elapsed().as_secs_f64() * 1e3;
        let repeated = (&x + repeat_rows(bias.as_tensor(), rows)?)?.sum_all()?;
        let started = Instant::now();
        let b = repeated.backward()?;
        let repeated_ms = started.elapsed().as_secs_f64() * 1e3;
        let diff = (a.get(bias.as_tensor()).expect("bias gradient") - b.get(bias.as_tensor()).expect("bias gradient"))?.abs()?.max_all()?.to_scalar::<f32>()?;
        println!("backward: broadcast_add {broadcast_ms:.1} ms, repeat_rows {repeated_ms:.1} ms (bias gradients differ by {diff:.2e})");
    }
    Ok(())
}
