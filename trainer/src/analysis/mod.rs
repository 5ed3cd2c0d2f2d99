//! The research analyses of walk choice: every walk of a task's objects scored ([`walks`]), what
//! walk choice could give a run's recognizer over many tasks ([`evaluate_walks`]: fixed walks,
//! oracles that know the label, rules that have seen every view), a fixed walk chosen on other
//! tasks ([`choose_matched_walk`]), and the report of it all ([`walk_ceiling_report`]).
//!
//! Diagnostics only: training, [`crate::run::evaluate`] and checkpoints do not depend on this
//! module.

use crate::run::Result;
use metaview_core::MoveSet;
use metaview_runtime::data::split::SplitPart;
use serde::Serialize;

use crate::learner::Learner;
use crate::run::EvalTasks;
use metaview_core::selection::MovePolicy;
use metaview_runtime::data::episode::mean_ci95;

pub mod walks;

pub use walks::*;

/// What walk choice could give the recognizer of a run, on the same tasks as
/// [`evaluate`](crate::run::evaluate) (support objects walked by the evaluated policy): fixed
/// walks, two oracles that know the label, and one that has seen every view. Mean and 95%
/// interval over tasks each.
#[derive(Clone, Debug, Serialize)]
pub struct WalkCeiling {
    pub tasks: usize,
    /// The evaluated policy, support and queries walked by it (as
    /// [`evaluate`](crate::run::evaluate) scores it).
    pub policy: (f64, f64),
    /// The fixed walk always taking the largest move.
    pub largest_walk: (f64, f64),
    /// The fixed walk with the best accuracy on these very tasks (chosen in hindsight), and its
    /// moves `(d_elevation, d_azimuth)`.
    pub best_fixed_walk: (f64, f64),
    pub best_fixed_walk_moves: Vec<(i8, i8)>,
    /// Per query, the walk that gives its true class the highest probability.
    pub oracle_best_walk: (f64, f64),
    /// Per query, right if any walk classifies it right.
    pub oracle_any_walk: (f64, f64),
    /// Per query, the walk with the most confident prediction: no label, but every view seen.
    pub most_confident_walk: (f64, f64),
    /// Per query, the class most walks predict: no label, every view seen, all walks pooled.
    pub majority_vote: (f64, f64),
    /// The best fixed walk chosen on the other half of the tasks (even and odd tasks choose for
    /// each other): the hindsight choice without its selection bias.
    pub best_fixed_walk_cross_fitted: (f64, f64),
    /// Per start elevation the walk with the best accuracy on these tasks (in hindsight), and
    /// those walks, lowest elevation first: what a label-free rule that knows only the camera's
    /// elevation could give.
    pub best_walk_per_start_elevation: (f64, f64),
    pub best_walk_per_start_elevation_moves: Vec<Vec<(i8, i8)>>,
    /// The same, each half of the tasks scored with the walks chosen on the other half.
    pub best_walk_per_start_elevation_cross_fitted: (f64, f64),
    /// Per task, each half of its queries walked by the walk that is right most often on the
    /// other half (ties to the walk right most often on the other half of the tasks): what
    /// choosing a walk per task from labelled objects of its classes could give.
    pub best_walk_per_task_cross_fitted: (f64, f64),
    /// The support side, the queries walked by the evaluated policy: every support object
    /// taking the fixed walk best on these tasks (in hindsight, and its moves) and chosen on the
    /// other half of the tasks, and every support object enrolled with its mean state over all
    /// walks (every view seen at enrolment).
    pub best_fixed_support_walk: (f64, f64),
    pub best_fixed_support_walk_moves: Vec<(i8, i8)>,
    pub best_fixed_support_walk_cross_fitted: (f64, f64),
    pub support_pooled_over_every_walk: (f64, f64),
    /// A fixed-walk policy on both sides: support objects and queries all taking the walk best
    /// on these tasks (in hindsight, and its moves), and the walk chosen on the other half of
    /// the tasks. The evaluated policy plays no part: this is the comparator for a learned
    /// policy evaluated as deployed, enrolment walked by the policy too.
    pub best_fixed_matched_walk: (f64, f64),
    pub best_fixed_matched_walk_moves: Vec<(i8, i8)>,
    pub best_fixed_matched_walk_cross_fitted: (f64, f64),
    /// Paired over tasks: the evaluated policy's accuracy minus the cross-fitted best fixed
    /// matched walk's, mean and 95% interval.
    pub policy_minus_best_fixed_matched_walk: (f64, f64),
    /// Where a fixed walk was chosen beforehand on other tasks ([`choose_matched_walk`]): that
    /// walk taken by the support objects and the queries alike, on these tasks.
    pub chosen_matched_walk: Option<ChosenMatchedWalk>,
    /// A walk drawn uniformly among all of them (revisits included), per query.
    pub random_walk: (f64, f64),
    /// Where the dataset records visibility: per query a walk drawn uniformly among its walks
    /// with the fewest hidden glimpses (an oracle that knows where the board stands, not the
    /// label), and the hidden glimpses per query walk of the rules.
    pub least_hidden_walk: Option<(f64, f64)>,
    pub hidden_glimpses: Option<HiddenGlimpses>,
}

/// A fixed walk for the support objects and the queries alike, chosen on the tasks of another
/// split part (meta-validation, say): the fixed-walk policy one would deploy, its choice free of
/// the tasks it is scored on.
#[derive(Clone, Debug, Serialize)]
pub struct MatchedWalkChoice {
    /// The walk's index among all walks (move indices, the first move most significant).
    #[serde(skip)]
    pub walk: usize,
    /// Its moves `(d_elevation, d_azimuth)`.
    pub moves: Vec<(i8, i8)>,
    /// The tasks it was chosen on, and its accuracy there (in hindsight on those tasks).
    pub choice_tasks: usize,
    pub accuracy_where_chosen: (f64, f64),
}

/// A [`MatchedWalkChoice`] scored on the tasks of a [`WalkCeiling`].
#[derive(Clone, Debug, Serialize)]
pub struct ChosenMatchedWalk {
    pub choice: MatchedWalkChoice,
    /// Its accuracy on these tasks, support and queries walked by it.
    pub accuracy: (f64, f64),
    /// Paired over tasks: the evaluated policy's accuracy minus the walk's.
    pub policy_minus_walk: (f64, f64),
}

/// Hidden glimpses per query walk
/// ([`ViewGridDataset::hidden`](metaview_runtime::data::dataset::ViewGridDataset::hidden)) under the
/// rules of [`WalkCeiling`], on average.
#[derive(Clone, Debug, Serialize)]
pub struct HiddenGlimpses {
    pub largest_walk: f64,
    pub best_fixed_walk: f64,
    pub random_walk: f64,
    pub least_hidden_walk: f64,
}

/// Every walk of every task of `on` scored ([`walk_outcomes`]), in task order.
fn walk_outcomes_over(learner: &Learner, on: &EvalTasks) -> Result<Vec<WalkOutcomes>> {
    on.map(|task, rng| Ok(walk_outcomes(learner, on.dataset, task, &on.walk, rng)?))
}

/// The index of the walk that always takes the largest move, among the walks of `glimpses`.
fn largest_walk_index(moves: &MoveSet, glimpses: usize) -> usize {
    let largest = moves.index(moves.largest()).expect("largest move is in the set");
    (0..glimpses.saturating_sub(1)).fold(0, |w, _| w * moves.len() + largest)
}

/// The moves `(d_elevation, d_azimuth)` of walk `walk` among the walks of `glimpses`.
fn walk_moves(moves: &MoveSet, glimpses: usize, walk: usize) -> Vec<(i8, i8)> {
    let m = moves.len();
    (0..glimpses.saturating_sub(1))
        .rev()
        .map(|j| {
            let mv = moves.get((walk / m.pow(j as u32)) % m).expect("index from the move set");
            (mv.d_elevation, mv.d_azimuth)
        })
        .collect()
}

/// Per task, the fraction of its queries that `count` says are right.
fn per_task_accuracy(outcomes: &[WalkOutcomes], count: impl Fn(usize, &WalkOutcomes) -> usize) -> (f64, f64) {
    mean_ci95(
        &outcomes.iter().enumerate().map(|(i, o)| count(i, o) as f64 / o.queries.max(1) as f64).collect::<Vec<_>>(),
    )
}

/// Per walk, the queries right over the tasks (by index) that `choosing` admits, by the tally
/// `correct` of each task's outcomes.
fn tally_walks(
    outcomes: &[WalkOutcomes],
    correct: &dyn Fn(&WalkOutcomes) -> &[usize],
    choosing: &dyn Fn(usize) -> bool,
) -> Vec<usize> {
    let mut total = vec![0; outcomes.first().map_or(0, |o| correct(o).len())];
    for (_, o) in outcomes.iter().enumerate().filter(|(i, _)| choosing(*i)) {
        for (t, c) in total.iter_mut().zip(correct(o)) {
            *t += c;
        }
    }
    total
}

/// The walk with the most queries right in `counts` (the last of equals), `fallback` if none.
fn most_right_walk(counts: &[usize], fallback: usize) -> usize {
    (0..counts.len()).max_by_key(|&w| counts[w]).unwrap_or(fallback)
}

/// The fixed walk, support objects and queries alike, right most often over the tasks of `on`:
/// the choice to score on other tasks with [`evaluate_walks`].
pub fn choose_matched_walk(learner: &Learner, on: &EvalTasks) -> Result<MatchedWalkChoice> {
    let outcomes = walk_outcomes_over(learner, on)?;
    let moves = &learner.net.moves;
    let right = tally_walks(&outcomes, &|o| &o.correct_per_matched_walk, &|_| true);
    let walk = most_right_walk(&right, largest_walk_index(moves, on.walk.glimpses()));
    Ok(MatchedWalkChoice {
        walk,
        moves: walk_moves(moves, on.walk.glimpses(), walk),
        choice_tasks: outcomes.len(),
        accuracy_where_chosen: per_task_accuracy(&outcomes, |_, o| o.correct_per_matched_walk[walk]),
    })
}

/// [`WalkCeiling`] over the tasks of `on`; `chosen`, a walk chosen on other tasks, is scored too.
pub fn evaluate_walks(learner: &Learner, on: &EvalTasks, chosen: Option<&MatchedWalkChoice>) -> Result<WalkCeiling> {
    let outcomes = walk_outcomes_over(learner, on)?;
    let moves = learner.net.moves;
    let walks = outcomes.first().map_or(0, |o| o.correct_per_walk.len());
    let per_task = |count: &dyn Fn(usize, &WalkOutcomes) -> usize| per_task_accuracy(&outcomes, count);
    let largest_walk = largest_walk_index(&moves, on.walk.glimpses());
    let tally = |correct: &dyn Fn(&WalkOutcomes) -> &[usize], choosing: &dyn Fn(usize) -> bool| {
        tally_walks(&outcomes, correct, choosing)
    };
    let most_right = |counts: &[usize]| most_right_walk(counts, largest_walk);
    let every_task = |_: usize| true;
    let half = |h: usize| move |i: usize| i % 2 == h;
    fn per_walk(o: &WalkOutcomes) -> &[usize] {
        &o.correct_per_walk
    }
    let best = most_right(&tally(&per_walk, &every_task));
    let half_tallies = [tally(&per_walk, &half(0)), tally(&per_walk, &half(1))];
    let best_by_half = half_tallies.each_ref().map(|t| most_right(t));
    fn per_support_walk(o: &WalkOutcomes) -> &[usize] {
        &o.correct_per_support_walk
    }
    let best_support = most_right(&tally(&per_support_walk, &every_task));
    let best_support_by_half = [0, 1].map(|h| most_right(&tally(&per_support_walk, &half(h))));
    fn per_matched_walk(o: &WalkOutcomes) -> &[usize] {
        &o.correct_per_matched_walk
    }
    let best_matched = most_right(&tally(&per_matched_walk, &every_task));
    let best_matched_by_half = [0, 1].map(|h| most_right(&tally(&per_matched_walk, &half(h))));
    let elevations = outcomes.first().map_or(0, |o| o.correct_per_start_elevation_walk.len());
    let per_elevation = |choosing: &dyn Fn(usize) -> bool| -> Vec<usize> {
        (0..elevations).map(|e| most_right(&tally(&|o| &o.correct_per_start_elevation_walk[e], choosing))).collect()
    };
    let by_elevation = per_elevation(&every_task);
    let by_elevation_by_half = [per_elevation(&half(0)), per_elevation(&half(1))];
    // Task i scored with the per-elevation walks `chosen_for_half[i % 2]`.
    let scored_by = |chosen_for_half: [&Vec<usize>; 2]| {
        let accuracies: Vec<f64> = outcomes
            .iter()
            .enumerate()
            .map(|(i, o)| {
                let walk_of = chosen_for_half[i % 2];
                let right: usize = o.correct_per_start_elevation_walk.iter().zip(walk_of).map(|(c, &w)| c[w]).sum();
                right as f64 / o.queries.max(1) as f64
            })
            .collect();
        mean_ci95(&accuracies)
    };
    let digits = |w: usize| walk_moves(&moves, on.walk.glimpses(), w);
    let per_task_choice = |i: usize, o: &WalkOutcomes| -> usize {
        let prior = &half_tallies[1 - i % 2];
        (0..2)
            .map(|h| {
                let chooser = &o.correct_per_query_half_walk[1 - h];
                let chosen = (0..walks).max_by_key(|&w| (chooser[w], prior[w])).unwrap_or(largest_walk);
                o.correct_per_query_half_walk[h][chosen]
            })
            .sum()
    };
    let matched_cross_fitted = |i: usize, o: &WalkOutcomes| o.correct_per_matched_walk[best_matched_by_half[1 - i % 2]];
    let policy_minus = |walk_correct: &dyn Fn(usize, &WalkOutcomes) -> usize| {
        mean_ci95(
            &outcomes
                .iter()
                .enumerate()
                .map(|(i, o)| (o.policy_correct as f64 - walk_correct(i, o) as f64) / o.queries.max(1) as f64)
                .collect::<Vec<_>>(),
        )
    };
    let chosen_matched_walk = chosen.map(|choice| {
        let walk_correct = |_: usize, o: &WalkOutcomes| o.correct_per_matched_walk[choice.walk];
        ChosenMatchedWalk {
            choice: choice.clone(),
            accuracy: per_task(&walk_correct),
            policy_minus_walk: policy_minus(&walk_correct),
        }
    });
    Ok(WalkCeiling {
        tasks: outcomes.len(),
        policy: per_task(&|_, o| o.policy_correct),
        largest_walk: per_task(&|_, o| o.correct_per_walk.get(largest_walk).copied().unwrap_or(0)),
        best_fixed_walk: per_task(&|_, o| o.correct_per_walk.get(best).copied().unwrap_or(0)),
        best_fixed_walk_moves: digits(best),
        oracle_best_walk: per_task(&|_, o| o.best_walk_correct),
        oracle_any_walk: per_task(&|_, o| o.any_walk_correct),
        most_confident_walk: per_task(&|_, o| o.confident_walk_correct),
        majority_vote: per_task(&|_, o| o.majority_vote_correct),
        best_fixed_walk_cross_fitted: per_task(&|i, o| o.correct_per_walk[best_by_half[1 - i % 2]]),
        best_walk_per_start_elevation: scored_by([&by_elevation, &by_elevation]),
        best_walk_per_start_elevation_moves: by_elevation.iter().map(|&w| digits(w)).collect(),
        best_walk_per_start_elevation_cross_fitted: scored_by([&by_elevation_by_half[1], &by_elevation_by_half[0]]),
        best_walk_per_task_cross_fitted: per_task(&per_task_choice),
        best_fixed_support_walk: per_task(&|_, o| o.correct_per_support_walk[best_support]),
        best_fixed_support_walk_moves: digits(best_support),
        best_fixed_support_walk_cross_fitted: per_task(&|i, o| {
            o.correct_per_support_walk[best_support_by_half[1 - i % 2]]
        }),
        support_pooled_over_every_walk: per_task(&|_, o| o.pooled_support_correct),
        best_fixed_matched_walk: per_task(&|_, o| o.correct_per_matched_walk[best_matched]),
        best_fixed_matched_walk_moves: digits(best_matched),
        best_fixed_matched_walk_cross_fitted: per_task(&matched_cross_fitted),
        policy_minus_best_fixed_matched_walk: policy_minus(&matched_cross_fitted),
        chosen_matched_walk,
        random_walk: mean_ci95(
            &outcomes
                .iter()
                .map(|o| o.correct_per_walk.iter().sum::<usize>() as f64 / (walks.max(1) * o.queries.max(1)) as f64)
                .collect::<Vec<_>>(),
        ),
        least_hidden_walk: on.dataset.has_visibility().then(|| {
            mean_ci95(
                &outcomes
                    .iter()
                    .map(|o| o.least_hidden_walks_correct.unwrap_or(0.0) / o.queries.max(1) as f64)
                    .collect::<Vec<_>>(),
            )
        }),
        hidden_glimpses: on.dataset.has_visibility().then(|| {
            let queries = outcomes.iter().map(|o| o.queries).sum::<usize>().max(1) as f64;
            let of_walk = |w: usize| {
                outcomes.iter().map(|o| o.hidden_glimpses_by_walk.as_ref().map_or(0, |h| h[w])).sum::<usize>() as f64
                    / queries
            };
            let every: f64 = (0..walks).map(of_walk).sum::<f64>() / walks.max(1) as f64;
            HiddenGlimpses {
                largest_walk: of_walk(largest_walk),
                best_fixed_walk: of_walk(best),
                random_walk: every,
                least_hidden_walk: outcomes.iter().map(|o| o.least_hidden_glimpses.unwrap_or(0)).sum::<usize>() as f64
                    / queries,
            }
        }),
    })
}

/// The walk-ceiling report of `c` (the `eval` subcommand's `--walk-ceiling`), `policy`
/// the evaluated policy and `walk_chosen_on` the split part a fixed walk was chosen on, if any.
pub fn walk_ceiling_report(c: &WalkCeiling, policy: MovePolicy, walk_chosen_on: Option<SplitPart>) -> String {
    use std::fmt::Write;
    let mut text = String::new();
    let pct = |(mean, ci95): (f64, f64)| format!("{:.2} +- {:.2} %", 100.0 * mean, 100.0 * ci95);
    let _ = writeln!(text, "walks, support by {policy:?}: largest-move walk {}", pct(c.largest_walk));
    let _ = writeln!(text, "  best fixed walk in hindsight {:?}: {}", c.best_fixed_walk_moves, pct(c.best_fixed_walk));
    let _ = writeln!(text, "  oracle, per query the walk rating the true class highest: {}", pct(c.oracle_best_walk));
    let _ = writeln!(text, "  oracle, per query right if any walk is: {}", pct(c.oracle_any_walk));
    let _ = writeln!(
        text,
        "  per query the most confident walk (no label, every view seen): {}",
        pct(c.most_confident_walk)
    );
    let _ = writeln!(
        text,
        "  per query the class most walks predict (no label, every view seen): {}",
        pct(c.majority_vote)
    );
    let _ = writeln!(
        text,
        "  best fixed walk chosen on the other half of the tasks: {}",
        pct(c.best_fixed_walk_cross_fitted)
    );
    let _ = writeln!(
        text,
        "  best walk per start elevation in hindsight {:?}: {}",
        c.best_walk_per_start_elevation_moves,
        pct(c.best_walk_per_start_elevation)
    );
    let _ = writeln!(
        text,
        "  best walk per start elevation chosen on the other half: {}",
        pct(c.best_walk_per_start_elevation_cross_fitted)
    );
    let _ = writeln!(
        text,
        "  per task the walk best on the other half of its queries: {}",
        pct(c.best_walk_per_task_cross_fitted)
    );
    let _ = writeln!(
        text,
        "support walks, queries by {policy:?}: best fixed in hindsight {:?}: {}; chosen on the other half: {}",
        c.best_fixed_support_walk_moves,
        pct(c.best_fixed_support_walk),
        pct(c.best_fixed_support_walk_cross_fitted)
    );
    let _ = writeln!(
        text,
        "  each support object enrolled with its mean state over every walk: {}",
        pct(c.support_pooled_over_every_walk)
    );
    let _ = writeln!(
        text,
        "support and queries on one fixed walk: best in hindsight {:?}: {}; chosen on the other half: {}",
        c.best_fixed_matched_walk_moves,
        pct(c.best_fixed_matched_walk),
        pct(c.best_fixed_matched_walk_cross_fitted)
    );
    let (mean, ci95) = c.policy_minus_best_fixed_matched_walk;
    let _ =
        writeln!(text,
        "  {policy:?} (support and queries): {}; paired difference to the cross-fitted walk: {:+.2} +- {:.2} points",
        pct(c.policy),
        100.0 * mean,
        100.0 * ci95
    );
    if let (Some(part), Some(w)) = (walk_chosen_on, &c.chosen_matched_walk) {
        let (mean, ci95) = w.policy_minus_walk;
        let _ = writeln!(text,
            "  the fixed walk chosen on {} tasks of {} {:?} ({} there): {}; paired difference to it: {:+.2} +- {:.2} points",
            w.choice.choice_tasks,
            part.key(),
            w.choice.moves,
            pct(w.choice.accuracy_where_chosen),
            pct(w.accuracy),
            100.0 * mean,
            100.0 * ci95
        );
    }
    let _ = writeln!(text, "  per query a random walk: {}", pct(c.random_walk));
    if let (Some(least), Some(h)) = (c.least_hidden_walk, &c.hidden_glimpses) {
        let _ = writeln!(text, "  per query a random walk among those with the fewest hidden glimpses: {}", pct(least));
        let _ = writeln!(
            text,
            "  hidden glimpses per query walk: largest {:.3}, best fixed {:.3}, random {:.3}, fewest {:.3}",
            h.largest_walk, h.best_fixed_walk, h.random_walk, h.least_hidden_walk
        );
    }
    text
}
