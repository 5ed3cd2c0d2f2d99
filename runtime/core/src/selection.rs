//! Move selection: the one place that decides where the camera looks next, for the runtime's
//! recognizer, the trainer's rollouts and its look-ahead teacher alike. `no_std`, no heap.
//!
//! The rules:
//! - **no revisit**: a move whose view was already seen is excluded while a move to an unseen
//!   view is reachable; once every reachable view was seen, every move is allowed again;
//! - **the tie rule** ([`argmax_allowed`]): the highest score wins; among equal scores the lowest
//!   move index; a NaN score never wins over a number (and when every allowed score is NaN, the
//!   lowest allowed index is chosen).
//!
//! The policies: [`MoveRule::Greedy`] (the learned policy's best allowed move),
//! [`MoveRule::RandomUnseen`] (a uniform draw among the allowed moves), [`MoveRule::Largest`]
//! (always the set's largest move) and [`MoveRule::OneView`] (a single glimpse, so no move is
//! ever chosen).

use crate::geometry::{GridSpec, MoveSet, Pose, ViewSet};

/// How the next view is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MoveRule {
    /// The highest policy score among the unseen views' moves ([`greedy_move`]).
    Greedy,
    /// A uniformly random move among the unseen views' moves ([`random_unseen_move`]).
    RandomUnseen,
    /// The largest move of the set, every time (LargestMultiView).
    Largest,
    /// One glimpse only (RandomOneView): [`MoveRule::glimpses`] is 1.
    OneView,
}

impl MoveRule {
    /// Glimpses taken under this rule when the model takes `model_glimpses`.
    pub const fn glimpses(self, model_glimpses: usize) -> usize {
        match self {
            MoveRule::OneView => 1,
            _ => model_glimpses,
        }
    }
}

/// Whether move `k` of `moves` from `pose` reaches a view outside `seen`.
pub fn reaches_unseen(grid: &GridSpec, moves: &MoveSet, pose: Pose, seen: &ViewSet, k: usize) -> bool {
    moves.get(k).is_some_and(|mv| !seen.contains(grid.view_index(grid.apply(pose, mv))))
}

/// The no-revisit rule as a predicate over move indices: `allowed(k)` is true when move `k`
/// reaches an unseen view, or for every move when none does.
pub fn unseen_rule<'a>(
    grid: &'a GridSpec,
    moves: &'a MoveSet,
    pose: Pose,
    seen: &'a ViewSet,
) -> impl Fn(usize) -> bool + 'a {
    let any_unseen = (0..moves.len()).any(|k| reaches_unseen(grid, moves, pose, seen, k));
    move |k| k < moves.len() && (!any_unseen || reaches_unseen(grid, moves, pose, seen, k))
}

/// The index of the highest of `scores` among the indices `allowed` accepts, by the tie rule of
/// this module (lowest index among equals; NaN loses to any number); `None` when nothing is
/// allowed.
pub fn argmax_allowed(scores: &[f32], allowed: impl Fn(usize) -> bool) -> Option<usize> {
    let mut best: Option<usize> = None;
    for (k, &score) in scores.iter().enumerate() {
        if !allowed(k) {
            continue;
        }
        match best {
            None => best = Some(k),
            Some(b) if score > scores[b] || (scores[b].is_nan() && !score.is_nan()) => best = Some(k),
            Some(_) => {}
        }
    }
    best
}

/// The greedy move: the highest of `logits` (one per move) among the moves from `pose` to a view
/// not in `seen` (every move when all reachable views were seen), by the module's tie rule.
pub fn greedy_move(grid: &GridSpec, moves: &MoveSet, pose: Pose, seen: &ViewSet, logits: &[f32]) -> usize {
    let scores = &logits[..logits.len().min(moves.len())];
    argmax_allowed(scores, unseen_rule(grid, moves, pose, seen)).unwrap_or(moves.null_index())
}

/// A uniform draw among the moves from `pose` to an unseen view (every move when all reachable
/// views were seen). `pick(n)` must return a uniform index below `n`; the `i`-th allowed move, in
/// index order, is taken.
pub fn random_unseen_move(
    grid: &GridSpec,
    moves: &MoveSet,
    pose: Pose,
    seen: &ViewSet,
    pick: impl FnOnce(usize) -> usize,
) -> usize {
    let allowed = unseen_rule(grid, moves, pose, seen);
    let count = (0..moves.len()).filter(|&k| allowed(k)).count();
    let i = pick(count);
    (0..moves.len()).filter(|&k| allowed(k)).nth(i).unwrap_or(moves.null_index())
}

/// The index of the set's largest move.
pub fn largest_move(moves: &MoveSet) -> usize {
    moves.index(moves.largest()).unwrap_or(moves.null_index())
}

/// The next move under `rule` ([`MoveRule::OneView`] chooses greedily, for callers that go on
/// anyway). `pick` is only called by [`MoveRule::RandomUnseen`].
pub fn next_move(
    rule: MoveRule,
    grid: &GridSpec,
    moves: &MoveSet,
    pose: Pose,
    seen: &ViewSet,
    logits: &[f32],
    pick: impl FnOnce(usize) -> usize,
) -> usize {
    match rule {
        MoveRule::Greedy | MoveRule::OneView => greedy_move(grid, moves, pose, seen, logits),
        MoveRule::RandomUnseen => random_unseen_move(grid, moves, pose, seen, pick),
        MoveRule::Largest => largest_move(moves),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Move;

    #[test]
    fn prefers_the_best_unseen_view() {
        let grid = GridSpec::PAPER;
        let moves = MoveSet::PAPER;
        let pose = grid.pose(2, 0).unwrap();
        let mut seen = ViewSet::new();
        seen.insert(grid.view_index(pose));
        let mut logits = [0.0f32; 25];
        let up = moves.index(Move::new(1, 0)).unwrap();
        logits[moves.null_index()] = 5.0;
        logits[up] = 3.0;
        assert_eq!(greedy_move(&grid, &moves, pose, &seen, &logits), up, "the null move revisits");
        seen.insert(grid.view_index(grid.apply(pose, Move::new(1, 0))));
        let next = greedy_move(&grid, &moves, pose, &seen, &logits);
        assert!(next != up && next != moves.null_index());
        assert_eq!(logits[next], 0.0);
    }

    #[test]
    fn falls_back_to_the_argmax_when_everything_was_seen() {
        let grid = GridSpec::PAPER;
        let moves = MoveSet::PAPER;
        let mut seen = ViewSet::new();
        for p in grid.poses() {
            seen.insert(grid.view_index(p));
        }
        let mut logits = [0.0f32; 25];
        logits[7] = 1.0;
        assert_eq!(greedy_move(&grid, &moves, grid.pose(0, 3).unwrap(), &seen, &logits), 7);
    }

    #[test]
    fn ties_go_to_the_lowest_index_and_nan_never_wins() {
        assert_eq!(argmax_allowed(&[1.0, 3.0, 3.0, 2.0], |_| true), Some(1));
        assert_eq!(argmax_allowed(&[1.0, 3.0, 3.0, 2.0], |k| k != 1), Some(2));
        assert_eq!(argmax_allowed(&[f32::NAN, -5.0, f32::NAN], |_| true), Some(1));
        assert_eq!(argmax_allowed(&[f32::NAN, f32::NAN], |_| true), Some(0));
        assert_eq!(argmax_allowed(&[1.0, 2.0], |_| false), None);
        // Every score equal: the lowest allowed index.
        assert_eq!(argmax_allowed(&[0.5; 6], |k| k >= 2), Some(2));
    }

    #[test]
    fn random_unseen_draws_only_unseen_views_in_index_order() {
        let grid = GridSpec::PAPER;
        let moves = MoveSet::PAPER;
        let pose = grid.pose(2, 0).unwrap();
        let mut seen = ViewSet::new();
        seen.insert(grid.view_index(pose));
        let allowed: Vec<usize> = (0..moves.len()).filter(|&k| reaches_unseen(&grid, &moves, pose, &seen, k)).collect();
        assert!(!allowed.contains(&moves.null_index()));
        for (i, &k) in allowed.iter().enumerate() {
            let drawn = random_unseen_move(&grid, &moves, pose, &seen, |n| {
                assert_eq!(n, allowed.len());
                i
            });
            assert_eq!(drawn, k);
        }
    }

    #[test]
    fn largest_and_one_view() {
        let moves = MoveSet::PAPER;
        assert_eq!(moves.get(largest_move(&moves)), Some(Move::new(2, 2)));
        assert_eq!(MoveRule::OneView.glimpses(3), 1);
        assert_eq!(MoveRule::Greedy.glimpses(3), 3);
    }
}
