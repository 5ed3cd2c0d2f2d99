//! The device core's one glimpse on a bare-metal Cortex-M7, as the core's `one_glimpse` example
//! runs it on a host: the shipped model's int8 weights in flash (`include_bytes!` into `.rodata`),
//! the activations in a `static` arena sized by a `const fn`, no heap, no OS, the portable kernels
//! (a Cortex-M7 has no NEON). Output goes to the host through semihosting.
//!
//! `bash tools/cortex-m7.sh` builds it (`-Zbuild-std=core`), runs it on `qemu-system-arm -machine
//! mps2-an500`, and compares its line with `cargo run -p metaview-core --example one_glimpse --
//! --int8-portable` on the host: the same bits.

#![no_std]
#![no_main]

use cortex_m_rt::entry;
use cortex_m_semihosting::{debug, hprintln};
use metaview_core::native::{Arena, Kernels, NativeEngine, NativeModel, PAPER_ARENA};

/// The host example's glimpse and report line, shared so that the two compare bit for bit.
#[path = "../../runtime/core/examples/shared/first_glimpse.rs"]
mod shared;
use shared::first_glimpse;

/// The int8 weights file, 4-byte aligned so that it can be read as `f32` words in place.
#[repr(C, align(4))]
struct Aligned<const N: usize>([u8; N]);
static WEIGHTS: Aligned<{ include_bytes!("../../models/default/perception.int8.weights").len() }> =
    Aligned(*include_bytes!("../../models/default/perception.int8.weights"));

/// The activation arena: `Architecture::PAPER.arena_len()` values, computed by a `const fn`.
static mut ARENA: Arena<PAPER_ARENA> = Arena::new();

#[entry]
fn main() -> ! {
    match glimpse() {
        Ok(()) => debug::exit(debug::EXIT_SUCCESS),
        Err(why) => {
            hprintln!("error: {}", why);
            debug::exit(debug::EXIT_FAILURE);
        }
    }
    loop {}
}

fn glimpse() -> Result<(), &'static str> {
    // SAFETY: `WEIGHTS` is 4-byte aligned, its length a multiple of 4 (checked by
    // `NativeModel::new`, with the header, the length and the CRC-32), every bit pattern is a
    // valid f32, and the words are read-only for the program's life.
    let words: &'static [f32] =
        unsafe { core::slice::from_raw_parts(WEIGHTS.0.as_ptr().cast::<f32>(), WEIGHTS.0.len() / 4) };
    // SAFETY: the only reference to the arena, taken once, before any other use.
    let arena: &'static mut Arena<PAPER_ARENA> = unsafe { &mut *core::ptr::addr_of_mut!(ARENA) };
    let model = NativeModel::new(words).map_err(|_| "the weights file does not check")?;
    let mut engine =
        NativeEngine::with_kernels(model, arena, Kernels::PORTABLE).map_err(|_| "the arena is too small")?;
    let glimpse = first_glimpse(&mut engine).map_err(|_| "the glimpse failed")?;
    hprintln!("{}", glimpse);
    Ok(())
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    hprintln!("panic: {}", info);
    debug::exit(debug::EXIT_FAILURE);
    loop {}
}
