//! Greedy view selection: the policy's most likely move, never to a view already seen while an
//! unseen view is reachable. `no_std`, no heap.

use crate::geometry::{GridSpec, MoveSet, Pose, ViewSet};

/// Index (into `moves`) of the highest of `logits` (one per move) among the moves from `pose`
/// that reach a view not in `seen`; among all moves when every reachable view was seen. Ties go
/// to the lower index, as the trainer's argmax.
pub fn greedy_move(grid: &GridSpec, moves: &MoveSet, pose: Pose, seen: &ViewSet, logits: &[f32]) -> usize {
    let unseen = |k: usize| moves.get(k).is_some_and(|mv| !seen.contains(grid.view_index(grid.apply(pose, mv))));
    let any_unseen = (0..moves.len()).any(unseen);
    let mut best: Option<usize> = None;
    for (k, &logit) in logits.iter().enumerate().take(moves.len()) {
        if any_unseen && !unseen(k) {
            continue;
        }
        if best.is_none_or(|b| logit > logits[b]) {
            best = Some(k);
        }
    }
    best.unwrap_or(moves.null_index())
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
}
