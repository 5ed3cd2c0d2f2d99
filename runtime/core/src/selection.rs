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
//! The policies are the variants of [`MovePolicy`], the one type that names them; a walk's
//! settings (policy, no revisit, largest-move prior, glimpses) are one [`WalkSettings`], and
//! [`choose_move`] is the one step rule: the runtime's walk calls it per glimpse, the trainer's
//! batched rollout per object.

use crate::geometry::{GridSpec, MoveSet, Pose, ViewSet};

/// How the next view is chosen: MetaView's one move-policy type, shared by the trainer (config
/// `optim.policy`, `eval --policy`), the runtime (`--policy`), the simulator and a firmware. The
/// names the CLIs and configs accept are [`MovePolicy::name`]'s, and `metaview` for
/// [`MovePolicy::Greedy`] (the runtime's name for it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MovePolicy {
    /// A draw from the policy head's distribution over the allowed moves (MetaView while
    /// training).
    Sample,
    /// The policy head's highest-scoring allowed move (MetaView at test time).
    Greedy,
    /// A uniformly random allowed move (RandomMultiView).
    Random,
    /// The set's largest move, every time (LargestMultiView).
    Largest,
    /// One glimpse only (RandomOneView): [`MovePolicy::glimpses`] is 1.
    OneView,
}

/// A name that is not a move policy's.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown move policy: expected one of sample, greedy (or metaview), random, largest, one-view")]
pub struct UnknownPolicy;

impl MovePolicy {
    /// Every policy, in declaration order.
    pub const ALL: [MovePolicy; 5] =
        [MovePolicy::Sample, MovePolicy::Greedy, MovePolicy::Random, MovePolicy::Largest, MovePolicy::OneView];

    /// The policy's name in configs, CLIs and reports.
    pub const fn name(self) -> &'static str {
        match self {
            MovePolicy::Sample => "sample",
            MovePolicy::Greedy => "greedy",
            MovePolicy::Random => "random",
            MovePolicy::Largest => "largest",
            MovePolicy::OneView => "one-view",
        }
    }

    /// Glimpses taken under this policy when the model takes `model_glimpses`.
    pub const fn glimpses(self, model_glimpses: usize) -> usize {
        match self {
            MovePolicy::OneView => 1,
            _ => model_glimpses,
        }
    }

    /// Whether the moves come from the policy head (sampled or greedy).
    pub const fn uses_policy_head(self) -> bool {
        matches!(self, MovePolicy::Sample | MovePolicy::Greedy)
    }
}

impl core::fmt::Display for MovePolicy {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

impl core::str::FromStr for MovePolicy {
    type Err = UnknownPolicy;
    fn from_str(s: &str) -> Result<MovePolicy, UnknownPolicy> {
        if s == "metaview" {
            return Ok(MovePolicy::Greedy);
        }
        MovePolicy::ALL.into_iter().find(|p| p.name() == s).ok_or(UnknownPolicy)
    }
}

/// How a walk chooses and counts its glimpses: the one settings struct of the trainer's rollouts,
/// the runtime's walks, eval and the simulator.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WalkSettings {
    pub policy: MovePolicy,
    /// Never move to a view already seen while an unseen one is reachable (the learned and random
    /// policies; the largest move ignores it).
    pub no_revisit: bool,
    /// Added to the largest move's score before the greedy choice (0: none).
    pub largest_move_prior: f32,
    /// Glimpses of the model (a one-view policy takes 1; [`WalkSettings::glimpses`]).
    pub glimpses: usize,
}

impl WalkSettings {
    /// `policy` with no revisits, no prior and `glimpses` glimpses: the runtime's walks.
    pub const fn new(policy: MovePolicy, glimpses: usize) -> WalkSettings {
        WalkSettings { policy, no_revisit: true, largest_move_prior: 0.0, glimpses }
    }

    /// Glimpses this walk takes.
    pub const fn glimpses(&self) -> usize {
        self.policy.glimpses(self.glimpses)
    }
}

/// Where a move's randomness comes from: a uniform index, and a draw in proportion to weights.
pub trait MoveDraw {
    /// A uniform index below `n` (`n >= 1`).
    fn uniform(&mut self, n: usize) -> usize;
    /// An index drawn in proportion to `weights` (zero for the moves not allowed).
    fn weighted(&mut self, weights: &[f32]) -> usize;
}

/// A draw from a uniform index function alone; a weighted draw takes the highest weight.
pub struct Uniform<F>(pub F);

impl<F: FnMut(usize) -> usize> MoveDraw for Uniform<F> {
    fn uniform(&mut self, n: usize) -> usize {
        (self.0)(n)
    }
    fn weighted(&mut self, weights: &[f32]) -> usize {
        argmax_allowed(weights, |_| true).unwrap_or(0)
    }
}

/// The next move of one object at `pose` having seen `seen`, under `settings`: the one step rule
/// of every walk.
///
/// `scores` (one per move) are the policy head's: for [`MovePolicy::Greedy`] any monotone score
/// (the runtime's logits, the trainer's log-probabilities), the largest move's raised by the
/// prior, the highest allowed by the tie rule; for [`MovePolicy::Sample`] the probabilities over
/// the moves with the disallowed ones at zero, handed to `draw.weighted`. [`MovePolicy::Random`]
/// takes the `draw.uniform(n)`-th of the `n` allowed moves in index order. With `no_revisit` the
/// allowed moves are those of [`unseen_rule`], else every move. [`MovePolicy::OneView`] chooses
/// as greedy, for callers that go on anyway.
pub fn choose_move(
    settings: &WalkSettings,
    grid: &GridSpec,
    moves: &MoveSet,
    pose: Pose,
    seen: &ViewSet,
    scores: &[f32],
    draw: &mut impl MoveDraw,
) -> usize {
    let any_unseen = settings.no_revisit && (0..moves.len()).any(|k| reaches_unseen(grid, moves, pose, seen, k));
    let allowed = |k: usize| k < moves.len() && (!any_unseen || reaches_unseen(grid, moves, pose, seen, k));
    match settings.policy {
        MovePolicy::Largest => largest_move(moves),
        MovePolicy::Random => {
            let count = (0..moves.len()).filter(|&k| allowed(k)).count();
            let i = draw.uniform(count);
            (0..moves.len()).filter(|&k| allowed(k)).nth(i).unwrap_or(moves.null_index())
        }
        MovePolicy::Sample => draw.weighted(&scores[..scores.len().min(moves.len())]),
        MovePolicy::Greedy | MovePolicy::OneView => {
            let largest = largest_move(moves);
            let prior = settings.largest_move_prior;
            let n = scores.len().min(moves.len());
            argmax_by(n, |k| if k == largest { scores[k] + prior } else { scores[k] }, allowed)
                .unwrap_or(moves.null_index())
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
    argmax_by(scores.len(), |k| scores[k], allowed)
}

/// [`argmax_allowed`] over the scores `score(0) .. score(n - 1)`.
fn argmax_by(n: usize, score: impl Fn(usize) -> f32, allowed: impl Fn(usize) -> bool) -> Option<usize> {
    let mut best: Option<(usize, f32)> = None;
    for k in 0..n {
        if !allowed(k) {
            continue;
        }
        let s = score(k);
        match best {
            None => best = Some((k, s)),
            Some((_, b)) if s > b || (b.is_nan() && !s.is_nan()) => best = Some((k, s)),
            Some(_) => {}
        }
    }
    best.map(|(k, _)| k)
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
    fn policies_parse_by_name_and_print_their_name() {
        for p in MovePolicy::ALL {
            assert_eq!(p.name().parse::<MovePolicy>(), Ok(p));
        }
        assert_eq!("metaview".parse::<MovePolicy>(), Ok(MovePolicy::Greedy));
        assert_eq!("Greedy".parse::<MovePolicy>(), Err(UnknownPolicy));
        assert_eq!("".parse::<MovePolicy>(), Err(UnknownPolicy));
        assert!(MovePolicy::Sample.uses_policy_head() && !MovePolicy::Random.uses_policy_head());
    }

    /// A draw that records what it was asked.
    struct Fixed {
        index: usize,
        asked: Option<usize>,
    }

    impl MoveDraw for Fixed {
        fn uniform(&mut self, n: usize) -> usize {
            self.asked = Some(n);
            self.index
        }
        fn weighted(&mut self, weights: &[f32]) -> usize {
            self.asked = Some(weights.len());
            self.index
        }
    }

    #[test]
    fn the_step_rule_matches_each_policy_s_own_function() {
        let grid = GridSpec::PAPER;
        let moves = MoveSet::PAPER;
        let pose = grid.pose(1, 2).unwrap();
        let mut seen = ViewSet::new();
        seen.insert(grid.view_index(pose));
        seen.insert(grid.view_index(grid.apply(pose, Move::new(1, 1))));
        let logits: [f32; 25] = core::array::from_fn(|k| ((k * 7) % 11) as f32);
        let on = |policy| WalkSettings::new(policy, 3);
        let mut draw = Fixed { index: 2, asked: None };
        // Greedy (and one-view) is greedy_move; random is random_unseen_move; largest is largest_move.
        assert_eq!(
            choose_move(&on(MovePolicy::Greedy), &grid, &moves, pose, &seen, &logits, &mut draw),
            greedy_move(&grid, &moves, pose, &seen, &logits)
        );
        assert_eq!(
            choose_move(&on(MovePolicy::OneView), &grid, &moves, pose, &seen, &logits, &mut draw),
            greedy_move(&grid, &moves, pose, &seen, &logits)
        );
        assert_eq!(
            choose_move(&on(MovePolicy::Random), &grid, &moves, pose, &seen, &logits, &mut draw),
            random_unseen_move(&grid, &moves, pose, &seen, |_| 2)
        );
        assert_eq!(
            choose_move(&on(MovePolicy::Largest), &grid, &moves, pose, &seen, &[], &mut draw),
            largest_move(&moves)
        );
        // Sampling hands the scores to the weighted draw.
        draw.asked = None;
        assert_eq!(choose_move(&on(MovePolicy::Sample), &grid, &moves, pose, &seen, &logits, &mut draw), 2);
        assert_eq!(draw.asked, Some(25));
        // Without no-revisit every move is allowed: random draws among all 25, greedy takes the argmax.
        let free = |policy| WalkSettings { no_revisit: false, ..on(policy) };
        draw.asked = None;
        assert_eq!(choose_move(&free(MovePolicy::Random), &grid, &moves, pose, &seen, &logits, &mut draw), 2);
        assert_eq!(draw.asked, Some(25));
        let best = argmax_allowed(&logits, |_| true).unwrap();
        assert_eq!(choose_move(&free(MovePolicy::Greedy), &grid, &moves, pose, &seen, &logits, &mut draw), best);
    }

    #[test]
    fn the_largest_move_prior_raises_only_the_largest_move() {
        let grid = GridSpec::PAPER;
        let moves = MoveSet::PAPER;
        let pose = grid.pose(2, 0).unwrap();
        let seen = ViewSet::new();
        let largest = largest_move(&moves);
        let mut logits = [0f32; 25];
        logits[3] = 2.0;
        logits[largest] = 1.5;
        let mut draw = Uniform(|_| 0);
        let greedy = WalkSettings::new(MovePolicy::Greedy, 3);
        assert_eq!(choose_move(&greedy, &grid, &moves, pose, &seen, &logits, &mut draw), 3);
        let prior = WalkSettings { largest_move_prior: 0.6, ..greedy };
        assert_eq!(choose_move(&prior, &grid, &moves, pose, &seen, &logits, &mut draw), largest);
        let small = WalkSettings { largest_move_prior: 0.4, ..greedy };
        assert_eq!(choose_move(&small, &grid, &moves, pose, &seen, &logits, &mut draw), 3);
        assert_eq!(WalkSettings::new(MovePolicy::OneView, 3).glimpses(), 1);
    }

    #[test]
    fn largest_and_one_view() {
        let moves = MoveSet::PAPER;
        assert_eq!(moves.get(largest_move(&moves)), Some(Move::new(2, 2)));
        assert_eq!(MovePolicy::OneView.glimpses(3), 1);
        assert_eq!(MovePolicy::Greedy.glimpses(3), 3);
    }
}
