//! Glimpses of the shipped model in a loop on the detected kernels, for a profiler: `perf record`
//! of this program splits a glimpse's time by kernel (`bench/kernel_profile.sh`). Prints the mean
//! time per glimpse. `cargo run --release -p metaview-core --example glimpse_loop -- [N] [--int8]`
//! (N glimpses, default 20,000; `--int8`: the int8 weights, element type 1).

use metaview_core::native::{Arena, Kernels, NativeEngine, NativeModel, PAPER_ARENA};
use metaview_core::perception::PerceptionEngine;

#[path = "shared/shipped_weights.rs"]
mod shipped_weights;
use shipped_weights::{INT8_WEIGHTS, WEIGHTS};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let int8 = std::env::args().any(|a| a == "--int8");
    let n: usize = match std::env::args().skip(1).find(|a| a != "--int8") {
        Some(a) => a.parse().map_err(|_| format!("`{a}`: a count of glimpses"))?,
        None => 20_000,
    };
    let bytes: &'static [u8] = if int8 { &INT8_WEIGHTS.0 } else { &WEIGHTS.0 };
    // SAFETY: both files are 4-byte aligned statics whose lengths are multiples of 4 (checked
    // by `NativeModel::new` with the header and CRC-32); every bit pattern is a valid f32.
    let words: &'static [f32] = unsafe { core::slice::from_raw_parts(bytes.as_ptr().cast::<f32>(), bytes.len() / 4) };
    let mut arena = Box::new(Arena::<PAPER_ARENA>::new());
    let mut engine = NativeEngine::with_kernels(NativeModel::new(words)?, &mut *arena, Kernels::detect())?;
    // A fixed, non-uniform view; the state carried from glimpse to glimpse as a walk carries it.
    let view: Vec<f32> = (0..32 * 32).map(|i| ((i * 37) % 101) as f32 / 101.0).collect();
    let (mut state, mut logits) = ([0f32; 256], [0f32; 25]);
    let start = std::time::Instant::now();
    for _ in 0..n {
        engine.step(&view, 3, &mut state, &mut logits)?;
    }
    let us = start.elapsed().as_secs_f64() * 1e6 / n.max(1) as f64;
    println!(
        "{n} glimpses, {} weights on {} kernels: {us:.2} us a glimpse",
        engine.model().precision().name(),
        engine.kernels().name()
    );
    Ok(())
}
