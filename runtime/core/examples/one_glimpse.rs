//! One glimpse of the shipped model on the device core alone, as a firmware runs it: the weights
//! file in read-only memory (here `include_bytes!`, on a board a flash section), the activations
//! in a `static` arena sized at compile time, no heap. The core's README shows this file.
//!
//! `cargo run -p metaview-core --example one_glimpse` (CI runs it).

use metaview_core::native::{Arena, Kernels, NativeEngine, NativeModel, PAPER_ARENA};
use metaview_core::perception::PerceptionEngine;
use metaview_core::selection::argmax_allowed;
use metaview_core::{GridSpec, MoveSet};

/// The weights file, 4-byte aligned so that it can be read as `f32` words in place.
#[repr(C, align(4))]
struct Aligned<const N: usize>([u8; N]);
static WEIGHTS: Aligned<{ include_bytes!("../../../models/default/perception.weights").len() }> =
    Aligned(*include_bytes!("../../../models/default/perception.weights"));

/// The activation arena: `Architecture::PAPER.arena_len()` values, computed by a `const fn`.
static mut ARENA: Arena<PAPER_ARENA> = Arena::new();

fn main() -> Result<(), Box<dyn core::error::Error>> {
    // SAFETY: `WEIGHTS` is 4-byte aligned, its length is a multiple of 4 (checked below by
    // `NativeModel::new`, which also checks the header, the length and the CRC-32), every bit
    // pattern is a valid f32, and the words are read-only for the program's life.
    let words: &'static [f32] =
        unsafe { core::slice::from_raw_parts(WEIGHTS.0.as_ptr().cast::<f32>(), WEIGHTS.0.len() / 4) };
    // SAFETY: the only reference to the arena, taken once, before any other use.
    let arena: &'static mut Arena<PAPER_ARENA> = unsafe { &mut *core::ptr::addr_of_mut!(ARENA) };

    let model = NativeModel::new(words)?;
    // On a board the firmware picks the kernels it was built for; `detect` asks this CPU.
    let mut engine = NativeEngine::with_kernels(model, arena, Kernels::detect())?;

    // The first glimpse of an object: a view (here mid-gray), the null move, a zero state.
    let grid = GridSpec::PAPER;
    let moves = MoveSet::for_grid(&grid);
    let view = [0.5f32; 32 * 32];
    let mut state = [0f32; 256];
    let mut logits = [0f32; 25];
    engine.step(&view, moves.null_index(), &mut state, &mut logits)?;

    // The best move by the core's one tie rule (a firmware would walk on with `walk`).
    let best = argmax_allowed(&logits, |_| true).unwrap_or(moves.null_index());
    println!(
        "one glimpse on {} kernels: state[0..4] = {:?}, next move {} of {}",
        engine.kernels().name(),
        &state[..4],
        best,
        engine.move_count()
    );
    if !state.iter().chain(&logits).all(|v| v.is_finite()) {
        return Err("the glimpse gave a non-finite output".into());
    }
    Ok(())
}
