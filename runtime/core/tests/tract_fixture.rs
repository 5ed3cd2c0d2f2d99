//! The native engine against tract's outputs, on whatever CPU this runs on (x86-64 here, AArch64
//! under qemu in `tools/aarch64.sh`, with and without dot products): 1,024 glimpses of real INFOMR
//! views through the shipped model, recorded from tract on x86-64 (`tests/tests/native_engine.rs`,
//! `cargo run -p metaview-tests --example write_tract_fixture`; `the_committed_tract_fixture_replays_on_tract` keeps it current).
//! Every output of every glimpse within 1e-4 for every kernel set this CPU has, and no heap
//! allocation in any glimpse.
//!
//! The fixture, little-endian: `MVTG`, then u32 version (1), the CRC-32 of the shipped
//! `perception.weights` words, walks, glimpses a walk, view side, hidden size and moves, then f32
//! pixel scale and offset; per walk the start state (hidden f32), and per glimpse the view's
//! pixels (side x side u8), the previous move (u32), and tract's new state (hidden f32) and move
//! logits (moves f32). Each glimpse starts from tract's state, so errors do not compound.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use metaview_core::native::format::crc32_words;
use metaview_core::native::{Kernels, NativeEngine, NativeModel};
use metaview_core::perception::PerceptionEngine;

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Whether this thread's allocations are counted: only the glimpses' (the test harness's
    /// other threads allocate too, say for its "running for over 60 seconds" note under qemu).
    static COUNTED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

// SAFETY: every call is passed to the system allocator unchanged; only a counter is added.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTED.try_with(|c| c.get()).unwrap_or(false) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static HEAP: Counting = Counting;

const TOLERANCE: f32 = 1e-4;

fn words_of(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// The kernel sets this CPU can run, by name.
fn kernel_sets() -> Vec<Kernels> {
    let mut sets = vec![Kernels::PORTABLE];
    if Kernels::detect() != Kernels::PORTABLE {
        sets.push(Kernels::detect());
    }
    #[cfg(target_arch = "aarch64")]
    if std::arch::is_aarch64_feature_detected!("dotprod") {
        // SAFETY: the OS reports FEAT_DotProd on this CPU.
        sets.push(unsafe { Kernels::neon_dot_unchecked() });
    }
    sets
}

#[test]
fn native_matches_tracts_recorded_outputs_on_1024_real_glimpses_without_allocating() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let fixture = std::fs::read(root.join("tests/fixtures/tract-glimpses.bin")).expect("the fixture");
    let weights =
        words_of(&std::fs::read(root.join("../../models/default/perception.weights")).expect("the shipped weights"));
    let word = |at: usize| u32::from_le_bytes(fixture[at..at + 4].try_into().unwrap());
    assert_eq!(&fixture[..4], b"MVTG");
    assert_eq!(word(4), 1, "fixture version");
    assert_eq!(word(8), crc32_words(&weights), "the fixture was recorded for another shipped model");
    let (walks, steps, side, h, m) =
        (word(12) as usize, word(16) as usize, word(20) as usize, word(24) as usize, word(28) as usize);
    let (scale, offset) = (f32::from_bits(word(32)), f32::from_bits(word(36)));
    assert_eq!(walks * steps, 1024);
    for kernels in kernel_sets() {
        let model = NativeModel::new(weights.as_slice()).unwrap();
        let arena = vec![0f32; model.architecture().arena_len()];
        let mut engine = NativeEngine::with_kernels(model, arena, kernels).unwrap();
        let (mut view, mut state, mut logits) = (vec![0f32; side * side], vec![0f32; h], vec![0f32; m]);
        let (mut at, mut worst, mut allocations) = (40usize, 0f32, 0usize);
        let float = |at: usize| f32::from_bits(word(at));
        for _ in 0..walks {
            for (i, s) in state.iter_mut().enumerate() {
                *s = float(at + 4 * i);
            }
            at += 4 * h;
            for _ in 0..steps {
                for (v, &p) in view.iter_mut().zip(&fixture[at..at + side * side]) {
                    *v = p as f32 * scale + offset;
                }
                at += side * side;
                let previous = word(at) as usize;
                at += 4;
                let before = ALLOCATIONS.load(Ordering::Relaxed);
                COUNTED.with(|c| c.set(true));
                let stepped = engine.step(&view, previous, &mut state, &mut logits);
                COUNTED.with(|c| c.set(false));
                stepped.unwrap();
                allocations += ALLOCATIONS.load(Ordering::Relaxed) - before;
                for (i, s) in state.iter_mut().enumerate() {
                    let want = float(at + 4 * i);
                    worst = worst.max((*s - want).abs());
                    *s = want; // the next glimpse starts from tract's state
                }
                at += 4 * h;
                for (i, l) in logits.iter().enumerate() {
                    worst = worst.max((l - float(at + 4 * i)).abs());
                }
                at += 4 * m;
            }
        }
        assert_eq!(at, fixture.len(), "the fixture's length");
        println!(
            "tract fixture, {} kernels: 1,024 glimpses, max abs diff {worst:e}, {allocations} allocations",
            kernels.name()
        );
        assert!(worst <= TOLERANCE, "{} kernels against tract: {worst:e}", kernels.name());
        assert_eq!(allocations, 0, "{} kernels allocated during glimpses", kernels.name());
    }
}
