//! The native engine's weights file (`perception.weights`, `metaview_core::native::format`) and the
//! engine run on what it accepts.
//!
//! Input: `[mode] ...`
//! - even `mode`: the rest is the file's bytes as little-endian words; `mode & 2` fixes the last
//!   word to the CRC-32 of the others, so mutated headers get past the checksum.
//! - odd `mode`: `[image] [blocks] [filters] [moves] [embedding] [fusion] [hidden] [prev] payload...`
//!   a small architecture (each dimension in a small range) written with `header_words`, its
//!   payload the input's bytes cycled (as f32 bit patterns every 4th word, small values
//!   otherwise), and a correct CRC.
//!
//! A file that `NativeModel::new` accepts gets an engine (portable and detected kernels) with an
//! arena of `arena_len` values, unless that is above 4 M values or a glimpse above 20 M multiply-adds, and runs two glimpses with a
//! fuzz-chosen view and previous move. `read_header` and `words_from_le_bytes` run on every input.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use metaview_core::perception::PerceptionEngine;
use metaview_core::native::format::{crc32_words, header_words, read_header, words_from_le_bytes};
use metaview_core::native::{Architecture, BlockForm, Kernels, NativeEngine, NativeModel};

fn words_of(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}

fn built(spec: &[u8], payload: &[u8], form: BlockForm) -> Option<Vec<f32>> {
    let pick = |i: usize, choices: &[usize]| choices[spec[i] as usize % choices.len()];
    let blocks = pick(1, &[1, 2, 3, 4]);
    let arch = Architecture {
        image: (1 << blocks) * pick(0, &[1, 2, 3, 4, 5]),
        blocks,
        form,
        filters: pick(2, &[1, 2, 3, 4, 8, 16]),
        moves: pick(3, &[1, 2, 5, 9, 25]),
        move_embedding: pick(4, &[1, 2, 3, 8]),
        fusion: pick(5, &[1, 2, 5, 16]),
        hidden: pick(6, &[1, 2, 3, 16]),
    };
    let mut words: Vec<f32> = header_words(&arch).ok()?.iter().map(|&w| f32::from_bits(w)).collect();
    let n = arch.layout().ok()?.payload;
    if n > 1 << 20 {
        return None;
    }
    words.extend((0..n).map(|i| {
        if payload.is_empty() {
            return 0.01 * (i % 13) as f32;
        }
        let b = |k: usize| payload[(4 * i + k) % payload.len()];
        if i % 4 == 3 {
            f32::from_le_bytes([b(0), b(1), b(2), b(3)])
        } else {
            (b(0) as i8) as f32 / 64.0
        }
    }));
    words.push(f32::from_bits(crc32_words(&words)));
    Some(words)
}

fn run(words: &[f32], prev: usize, view_bytes: &[u8]) {
    let _ = read_header(words);
    let Ok(model) = NativeModel::new(words) else { return };
    let arch = *model.architecture();
    arch.validate().expect("an accepted file has a valid architecture");
    assert_eq!(model.bytes(), words.len() * 4);
    let arena = arch.arena_len();
    // Keep each execution fast: skip huge arenas and glimpses (the engine is linear in both).
    if arena > 4 << 20 || arch.macs() > 20_000_000 {
        return;
    }
    let side = arch.image;
    let view: Vec<f32> = (0..side * side)
        .map(|i| if view_bytes.is_empty() { 0.5 } else { view_bytes[i % view_bytes.len()] as f32 / 255.0 })
        .collect();
    for kernels in [Kernels::PORTABLE, Kernels::detect()] {
        let model = NativeModel::new(words).unwrap();
        let mut engine = NativeEngine::with_kernels(model, vec![0f32; arena], kernels).expect("arena_len suffices");
        assert_eq!(engine.hidden(), arch.hidden);
        assert_eq!(engine.move_count(), arch.moves);
        let mut state = vec![0f32; arch.hidden];
        let mut logits = vec![0f32; arch.moves];
        for step in 0..2 {
            let previous = if step == 0 { prev % (arch.moves + 1) } else { prev % arch.moves };
            let r = engine.step(&view, previous, &mut state, &mut logits);
            assert_eq!(r.is_ok(), previous < arch.moves, "{r:?}");
        }
        // Wrong buffer sizes are errors.
        assert!(engine.step(&view[1..], 0, &mut state, &mut logits).is_err() || side * side == 0);
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    let _ = words_from_le_bytes(rest);
    if mode % 2 == 0 {
        let mut words = words_of(rest);
        if mode & 2 != 0 && !words.is_empty() {
            let n = words.len();
            words[n - 1] = f32::from_bits(crc32_words(&words[..n - 1]));
        }
        let prev = rest.first().copied().unwrap_or(0) as usize;
        run(&words, prev, rest);
    } else {
        if rest.len() < 8 {
            return;
        }
        // The mode's second bit picks the block form.
        let form = if mode & 2 != 0 { BlockForm::Residual } else { BlockForm::Conv };
        let Some(words) = built(&rest[..7], &rest[8..], form) else { return };
        run(&words, rest[7] as usize, &rest[8..]);
    }
});
