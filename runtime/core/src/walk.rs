//! The glimpse loop: observe, select, move, T times. `no_std`, no heap.
//!
//! [`walk`] drives a [`Camera`] (anything that can move over the view grid and hand over the
//! network's input view) and a [`PerceptionEngine`], choosing each next move by a
//! [`WalkSettings`] with [`choose_move`], the one step rule of [`crate::selection`]. The host's recognizer, the simulated firmware and a
//! device all run this one loop.

use heapless::Vec;

use crate::geometry::{GridSpec, Move, MoveSet, Pose, ViewSet};
use crate::perception::{EngineError, PerceptionEngine};
use crate::selection::{choose_move, MovePolicy, Uniform, WalkSettings};

/// Most glimpses a walk (and a model manifest) may have.
pub const MAX_GLIMPSES: usize = 64;

/// A camera over the view grid. `view` is the network's input, `S * S` values, filled by the
/// camera (capture and preprocessing are the camera's business).
pub trait Camera {
    type Error;
    /// Captures the view in front of the camera; returns its pose.
    fn start(&mut self, view: &mut [f32]) -> Result<Pose, Self::Error>;
    /// Makes `mv`, captures the view there; returns the pose reached.
    fn step(&mut self, mv: Move, view: &mut [f32]) -> Result<Pose, Self::Error>;
}

/// Where a walk went.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Walk {
    /// The pose of each glimpse.
    pub poses: Vec<Pose, MAX_GLIMPSES>,
    /// The move index that led to each glimpse after the first.
    pub moves: Vec<usize, MAX_GLIMPSES>,
}

/// Why a walk stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WalkError<C> {
    #[error("camera: {0}")]
    Camera(C),
    #[error("perception: {0}")]
    Engine(EngineError),
    #[error("{0} glimpses: a walk takes 1..={MAX_GLIMPSES}")]
    Glimpses(usize),
    #[error("the camera reported a pose off the model's grid")]
    OffGrid,
    #[error("the {0} policy needs the policy's probabilities, which only the trainer's rollout has")]
    Policy(MovePolicy),
}

/// What the loop knows after glimpse `step`.
#[derive(Clone, Copy, Debug)]
pub struct GlimpseEvent<'a> {
    /// 0-based glimpse number.
    pub step: usize,
    pub pose: Pose,
    /// The move index that led here (none for the first glimpse).
    pub moved: Option<usize>,
    /// The policy's logits after this glimpse.
    pub logits: &'a [f32],
}

/// Takes `settings.glimpses()` glimpses: the camera's first view, then per glimpse the engine
/// step (state in `state`, zeroed first) and the next move by [`choose_move`] (`pick(n)`: a uniform
/// index below `n`, for [`MovePolicy::Random`]; [`MovePolicy::Sample`] is the trainer's and is
/// refused). `view` and `logits` are scratch of `S * S` and `M` values. `on_glimpse` sees every
/// glimpse before the next move.
#[allow(clippy::too_many_arguments)]
pub fn walk<E: PerceptionEngine + ?Sized, C: Camera + ?Sized>(
    grid: &GridSpec,
    moves: &MoveSet,
    settings: &WalkSettings,
    engine: &mut E,
    camera: &mut C,
    view: &mut [f32],
    state: &mut [f32],
    logits: &mut [f32],
    pick: impl FnMut(usize) -> usize,
    mut on_glimpse: impl FnMut(&GlimpseEvent),
) -> Result<Walk, WalkError<C::Error>> {
    let glimpses = settings.glimpses();
    if glimpses == 0 || glimpses > MAX_GLIMPSES {
        return Err(WalkError::Glimpses(glimpses));
    }
    if settings.policy == MovePolicy::Sample {
        return Err(WalkError::Policy(settings.policy));
    }
    let mut draw = Uniform(pick);
    state.fill(0.0);
    let mut seen = ViewSet::new();
    let mut record = Walk::default();
    let mut previous = moves.null_index();
    let mut moved = None;
    for t in 0..glimpses {
        let pose = match moved {
            None => camera.start(view),
            Some(k) => camera.step(moves.get(k).ok_or(WalkError::OffGrid)?, view),
        }
        .map_err(WalkError::Camera)?;
        if !grid.contains(pose) {
            return Err(WalkError::OffGrid);
        }
        engine.step(view, previous, state, logits).map_err(WalkError::Engine)?;
        seen.insert(grid.view_index(pose));
        // Capacity is MAX_GLIMPSES, checked above.
        let _ = record.poses.push(pose);
        if let Some(k) = moved {
            let _ = record.moves.push(k);
        }
        on_glimpse(&GlimpseEvent { step: t, pose, moved, logits });
        if t + 1 < glimpses {
            let k = choose_move(settings, grid, moves, pose, &seen, logits, &mut draw);
            moved = Some(k);
            previous = k;
        }
    }
    Ok(record)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An engine whose logits favour one move, and whose state counts glimpses.
    struct Favour(usize);

    impl PerceptionEngine for Favour {
        fn hidden(&self) -> usize {
            1
        }
        fn move_count(&self) -> usize {
            25
        }
        fn step(&mut self, _: &[f32], _: usize, state: &mut [f32], logits: &mut [f32]) -> Result<(), EngineError> {
            state[0] += 1.0;
            logits.fill(0.0);
            logits[self.0] = 1.0;
            Ok(())
        }
    }

    /// A camera that tracks its pose on the paper grid.
    struct Rig(Pose);

    impl Camera for Rig {
        type Error = ();
        fn start(&mut self, _: &mut [f32]) -> Result<Pose, ()> {
            Ok(self.0)
        }
        fn step(&mut self, mv: Move, _: &mut [f32]) -> Result<Pose, ()> {
            self.0 = GridSpec::PAPER.apply(self.0, mv);
            Ok(self.0)
        }
    }

    #[test]
    fn greedy_walk_follows_the_logits_and_never_revisits() {
        let (grid, moves) = (GridSpec::PAPER, MoveSet::PAPER);
        let start = grid.pose(2, 0).unwrap();
        // Favour the null move: the loop must avoid revisiting and take another.
        let mut engine = Favour(moves.null_index());
        let (mut view, mut state, mut logits) = ([0f32; 4], [0f32; 1], [0f32; 25]);
        let mut events = 0;
        let w = walk(
            &grid,
            &moves,
            &WalkSettings::new(MovePolicy::Greedy, 3),
            &mut engine,
            &mut Rig(start),
            &mut view,
            &mut state,
            &mut logits,
            |_| 0,
            |_| events += 1,
        )
        .unwrap();
        assert_eq!((w.poses.len(), w.moves.len(), events, state[0]), (3, 2, 3, 3.0));
        assert!(w.poses[1] != w.poses[0] && w.poses[2] != w.poses[1] && w.poses[2] != w.poses[0]);
        // The other policies' walks, with no glimpse callback.
        let mut walk_with = |policy, glimpses| {
            walk(
                &grid,
                &moves,
                &WalkSettings::new(policy, glimpses),
                &mut engine,
                &mut Rig(start),
                &mut view,
                &mut state,
                &mut logits,
                |_| 0,
                |_| {},
            )
        };
        assert_eq!(walk_with(MovePolicy::OneView, 3).unwrap().poses.len(), 1);
        assert_eq!(walk_with(MovePolicy::Largest, MAX_GLIMPSES + 1), Err(WalkError::Glimpses(MAX_GLIMPSES + 1)));
        let sampled = walk_with(MovePolicy::Sample, 3);
        assert_eq!(sampled, Err(WalkError::Policy(MovePolicy::Sample)));
    }
}
