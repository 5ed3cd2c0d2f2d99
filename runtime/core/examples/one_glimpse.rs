//! One glimpse of the shipped model on the device core alone, as a firmware runs it: the weights
//! file in read-only memory (here `include_bytes!`, on a board a flash section), the activations
//! in a `static` arena sized at compile time, no heap. The core's README shows this file.
//!
//! `cargo run -p metaview-core --example one_glimpse` (CI runs it). With `-- --int8-portable` it
//! runs the int8 weights on the portable kernels, as the bare-metal Cortex-M7 build does
//! (`firmware-m7/`, `tools/cortex-m7.sh`), and prints the same line: the two must agree bit for
//! bit (the outputs' CRC-32).

use metaview_core::native::{Arena, Kernels, NativeEngine, NativeModel, PAPER_ARENA};

#[path = "shared/first_glimpse.rs"]
mod shared;
use shared::first_glimpse;

// The weights files in read-only memory (the int8 one for `--int8-portable`).
#[path = "shared/shipped_weights.rs"]
mod shipped_weights;
use shipped_weights::{INT8_WEIGHTS, WEIGHTS};

/// The activation arena: `Architecture::PAPER.arena_len()` values, computed by a `const fn`.
static mut ARENA: Arena<PAPER_ARENA> = Arena::new();

fn main() -> Result<(), Box<dyn core::error::Error>> {
    let int8_portable = std::env::args().any(|a| a == "--int8-portable");
    let bytes: &'static [u8] = if int8_portable { &INT8_WEIGHTS.0 } else { &WEIGHTS.0 };
    // SAFETY: both files are 4-byte aligned statics, their lengths multiples of 4 (checked below
    // by `NativeModel::new`, which also checks the header, the length and the CRC-32), every bit
    // pattern is a valid f32, and the words are read-only for the program's life.
    let words: &'static [f32] = unsafe { core::slice::from_raw_parts(bytes.as_ptr().cast::<f32>(), bytes.len() / 4) };
    // SAFETY: the only reference to the arena, taken once, before any other use.
    let arena: &'static mut Arena<PAPER_ARENA> = unsafe { &mut *core::ptr::addr_of_mut!(ARENA) };

    let model = NativeModel::new(words)?;
    // On a board the firmware picks the kernels it was built for; `detect` asks this CPU.
    let kernels = if int8_portable { Kernels::PORTABLE } else { Kernels::detect() };
    let mut engine = NativeEngine::with_kernels(model, arena, kernels)?;

    let glimpse = first_glimpse(&mut engine)?;
    println!("{glimpse}");
    if !glimpse.outputs.iter().all(|v| v.is_finite()) {
        return Err("the glimpse gave a non-finite output".into());
    }
    Ok(())
}
