//! The seam between the glimpse loop and an inference backend. `no_std`, no heap.
//!
//! An engine runs one glimpse of the exported perception step:
//! `(view [S*S], previous move index, state [H]) -> (next state [H], policy logits [M])`.
//! [`super::native::NativeEngine`] runs it in this core on caller-provided memory; the host's
//! `TractEngine` (feature `tract`) runs `perception.onnx` as the reference.

/// Why a glimpse failed. Small and `Copy`, so a device can pass it around freely.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum EngineError {
    /// A buffer handed to [`PerceptionEngine::step`] has the wrong length.
    #[error("the {buffer} buffer has {found} values, the model takes {expected}")]
    Shape { buffer: &'static str, expected: usize, found: usize },
    /// The previous-move index is not below the move count.
    #[error("previous move {index} is not below the move count {moves}")]
    MoveIndex { index: usize, moves: usize },
    /// The backend itself failed (the host engines log the detail).
    #[error("the {0} backend failed to run the glimpse")]
    Backend(&'static str),
}

/// One glimpse of the network.
pub trait PerceptionEngine {
    /// State size H.
    fn hidden(&self) -> usize;
    /// Move count M.
    fn move_count(&self) -> usize;
    /// `view`: `S * S` input values; `previous`: the index of the previous move; `state`: `[H]`,
    /// replaced by the new state; `logits`: `[M]`, filled with the policy's move logits.
    fn step(&mut self, view: &[f32], previous: usize, state: &mut [f32], logits: &mut [f32])
        -> Result<(), EngineError>;
    /// Why the last [`EngineError::Backend`] happened, where the engine keeps a reason (the
    /// host's tract engine does; [`EngineError`] itself is `Copy` and cannot carry one).
    fn failure(&self) -> Option<&str> {
        None
    }
}

impl<E: PerceptionEngine + ?Sized> PerceptionEngine for &mut E {
    fn hidden(&self) -> usize {
        (**self).hidden()
    }
    fn move_count(&self) -> usize {
        (**self).move_count()
    }
    fn step(
        &mut self,
        view: &[f32],
        previous: usize,
        state: &mut [f32],
        logits: &mut [f32],
    ) -> Result<(), EngineError> {
        (**self).step(view, previous, state, logits)
    }
    fn failure(&self) -> Option<&str> {
        (**self).failure()
    }
}

/// Checks the buffers of a [`PerceptionEngine::step`] call against `(S*S, H, M)`.
pub fn check_step_buffers(
    view_len: usize,
    hidden: usize,
    moves: usize,
    view: &[f32],
    previous: usize,
    state: &[f32],
    logits: &[f32],
) -> Result<(), EngineError> {
    let shape = |buffer, expected, found: usize| {
        if expected == found {
            Ok(())
        } else {
            Err(EngineError::Shape { buffer, expected, found })
        }
    };
    shape("view", view_len, view.len())?;
    shape("state", hidden, state.len())?;
    shape("logits", moves, logits.len())?;
    if previous >= moves {
        return Err(EngineError::MoveIndex { index: previous, moves });
    }
    Ok(())
}
