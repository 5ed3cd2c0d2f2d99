//! The glimpse that `one_glimpse` and the bare-metal `firmware-m7` both run and report, so that
//! their lines compare bit for bit. Each includes this file (`#[path]`); no std, no heap.

use core::fmt;

use metaview_core::native::format::crc32_words;
use metaview_core::native::NativeEngine;
use metaview_core::perception::{EngineError, PerceptionEngine};
use metaview_core::selection::argmax_allowed;
use metaview_core::{GridSpec, MoveSet};

/// What the first glimpse gave: the outputs (the new state, then the move logits), the best
/// move, and what the report names.
pub struct FirstGlimpse {
    pub outputs: [f32; 256 + 25],
    pub best: usize,
    pub moves: usize,
    pub precision: &'static str,
    pub kernels: &'static str,
}

/// The first glimpse of an object: a view (here mid-gray), the null move, a zero state; then the
/// best move by the core's one tie rule (a firmware would walk on with `walk`).
pub fn first_glimpse<W: AsRef<[f32]>, A: AsMut<[f32]>>(
    engine: &mut NativeEngine<W, A>,
) -> Result<FirstGlimpse, EngineError> {
    let moves = MoveSet::for_grid(&GridSpec::PAPER);
    let view = [0.5f32; 32 * 32];
    let mut outputs = [0f32; 256 + 25];
    let (state, logits) = outputs.split_at_mut(256);
    engine.step(&view, moves.null_index(), state, logits)?;
    let best = argmax_allowed(logits, |_| true).unwrap_or(moves.null_index());
    let (precision, kernels) = (engine.model().precision().name(), engine.kernels().name());
    Ok(FirstGlimpse { outputs, best, moves: engine.move_count(), precision, kernels })
}

impl fmt::Display for FirstGlimpse {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "one glimpse, {} weights on {} kernels: state[0..4] = {:?}, next move {} of {}, outputs crc32 {:#010x}",
            self.precision,
            self.kernels,
            &self.outputs[..4],
            self.best,
            self.moves,
            crc32_words(&self.outputs)
        )
    }
}
