//! Every walk of a task's objects scored: per query, each of the `M^(glimpses - 1)` move
//! sequences from its start view classified with the task's head ([`walk_outcomes`], the
//! per-task tallies in [`WalkOutcomes`]), and every support walk against the queries walked by
//! the policy.

use candle_core::{DType, Device, Result, Tensor, D};
use metaview_core::{GridSpec, MoveSet, Pose};
use metaview_runtime::data::dataset::ViewGridDataset;
use rand_chacha::ChaCha8Rng;

use crate::learner::{query_accuracy, Learner};
use crate::network::argmax;
use metaview_core::selection::WalkSettings;
use metaview_runtime::data::episode::{Episode, TaskItem};

/// Per walk of `glimpses` glimpses from `item`'s start view (every sequence of `moves`, revisits
/// included, in the order of [`walk_outcomes`]), its hidden glimpses; `None` when
/// `dataset` does not record visibility.
fn hidden_glimpses_of_every_walk(
    dataset: &ViewGridDataset,
    grid: &GridSpec,
    moves: &MoveSet,
    item: &TaskItem,
    glimpses: usize,
) -> Option<Vec<usize>> {
    let hidden = |pose: Pose| dataset.hidden(item.object, pose).map(usize::from);
    let mut walks = vec![(item.start, hidden(item.start)?)];
    for _ in 1..glimpses {
        walks = walks
            .iter()
            .flat_map(|&(pose, count)| {
                moves
                    .iter()
                    .map(move |mv| grid.apply(pose, mv))
                    .map(move |next| (next, count + hidden(next).unwrap_or(0)))
            })
            .collect();
    }
    Some(walks.into_iter().map(|(_, count)| count).collect())
}

/// How the queries of one task fare over every walk (see [`walk_outcomes`]).
#[derive(Clone, Debug, PartialEq)]
pub struct WalkOutcomes {
    /// The queries the evaluated policy classifies right, support and queries walked by it (as
    /// [`Learner::evaluate_task`] scores them).
    pub policy_correct: usize,
    /// Per walk, the queries it classifies right.
    pub correct_per_walk: Vec<usize>,
    /// `[elevation][walk]`: [`Self::correct_per_walk`] split by the query's start elevation
    /// (grid index), so a rule that knows the camera's elevation can be scored.
    pub correct_per_start_elevation_walk: Vec<Vec<usize>>,
    /// `[half][walk]`: [`Self::correct_per_walk`] split into the even (0) and odd (1) queries,
    /// so a walk chosen on one half of a task's queries can be scored on the other.
    pub correct_per_query_half_walk: [Vec<usize>; 2],
    /// Per walk, the queries (walked by the policy) classified right when every support object
    /// takes that walk instead: what the walks of enrolment could change.
    pub correct_per_support_walk: Vec<usize>,
    /// Per walk, the queries classified right when the support objects and the queries all take
    /// that walk: the fixed-walk policy itself, enrolment included.
    pub correct_per_matched_walk: Vec<usize>,
    /// Queries classified right when each support object is enrolled with its mean final state
    /// over every walk (every view seen at enrolment).
    pub pooled_support_correct: usize,
    /// Queries classified right by the walk that gives their true class the highest
    /// probability (an oracle: it knows the label).
    pub best_walk_correct: usize,
    /// Queries that some walk classifies right.
    pub any_walk_correct: usize,
    /// Queries classified right by the walk whose prediction is the most confident (highest
    /// top probability): a label-free oracle that has seen every view.
    pub confident_walk_correct: usize,
    /// Queries whose true class is the one most walks predict (a vote over every walk, ties to
    /// the lower class): no label, every view seen, and not one walk but all of them.
    pub majority_vote_correct: usize,
    /// Where the dataset records visibility: per walk, its hidden glimpses summed over the
    /// queries.
    pub hidden_glimpses_by_walk: Option<Vec<usize>>,
    /// Where it does: the queries' fewest hidden glimpses of any walk, summed, and the queries
    /// a walk drawn uniformly among each query's walks with that fewest are expected to get
    /// right (an oracle that knows where the board stands, not the label).
    pub least_hidden_glimpses: Option<usize>,
    pub least_hidden_walks_correct: Option<f64>,
    pub queries: usize,
}

/// The final state `[n * W, hidden]` of each of `items` after every one of the
/// `W = M^(glimpses - 1)` move sequences from its start view (deployment mode, revisits
/// included): row `i * W + w` is item `i` after walk `w`, whose moves are `w`'s base-`M`
/// digits, first move most significant.
fn every_walk_state(
    learner: &Learner,
    dataset: &ViewGridDataset,
    items: &[TaskItem],
    glimpses: usize,
) -> Result<Tensor> {
    let net = &learner.net;
    let device = Device::Cpu;
    let grid = net.grid;
    let (q, m, v) = (items.len(), net.moves.len(), grid.view_count());
    let every_object: Vec<usize> = items.iter().flat_map(|i| std::iter::repeat_n(i.object, v)).collect();
    let grid_poses: Vec<Pose> = grid.poses().collect();
    let every_pose: Vec<Pose> = (0..q).flat_map(|_| grid_poses.iter().copied()).collect();
    let features = net.encode(&net.gather_views(dataset, &every_object, &every_pose, &device)?, false)?;
    // One row per (query, walk so far); row r expands into rows r*M .. r*M + M - 1.
    let mut owner: Vec<usize> = (0..q).collect();
    let mut poses: Vec<Pose> = items.iter().map(|i| i.start).collect();
    let mut previous = vec![net.moves.null_index(); q];
    let mut state = Tensor::zeros((q, net.config.hidden), net.dtype, &device)?;
    for t in 0..glimpses {
        let rows: Vec<u32> = owner.iter().zip(&poses).map(|(&i, &p)| (i * v + grid.view_index(p)) as u32).collect();
        let glimpse = features.index_select(&Tensor::new(rows.as_slice(), &device)?, 0)?;
        state = net.step_encoded(&glimpse, &net.one_hot(&previous, &device)?, &state)?.0;
        if t + 1 == glimpses {
            break;
        }
        let n = owner.len();
        state = state.unsqueeze(1)?.broadcast_as((n, m, net.config.hidden))?.reshape((n * m, net.config.hidden))?;
        owner = owner.iter().flat_map(|&i| std::iter::repeat_n(i, m)).collect();
        poses = poses.iter().flat_map(|&p| net.moves.iter().map(move |mv| grid.apply(p, mv))).collect::<Vec<_>>();
        previous = (0..n * m).map(|r| r % m).collect();
    }
    Ok(state)
}

/// Every walk's outcome for the queries of `task` (deployment mode): the task's head comes
/// from the support objects walked by `policy`; each query then takes every one of the
/// `M^(glimpses - 1)` move sequences (revisits included) from its start view. Walk `w` is the
/// sequence whose moves are `w`'s base-`M` digits, first move most significant. The other
/// way round too: every support walk against the queries walked by `policy`. Deployable
/// variant only.
pub fn walk_outcomes(
    learner: &Learner,
    dataset: &ViewGridDataset,
    task: &Episode,
    walk: &WalkSettings,
    rng: &mut ChaCha8Rng,
) -> Result<WalkOutcomes> {
    let glimpses = walk.glimpses();
    if learner.all_parameters.is_some() {
        candle_core::bail!(
            "scoring every walk needs the deployable variant (an all-parameter run adapts the network per task)"
        );
    }
    let (logits, query_rollout, head) = learner.forward_task(dataset, task, walk, false, rng)?;
    let q = task.query.len();
    let state = every_walk_state(learner, dataset, &task.query, glimpses)?;
    let walks = state.dim(0)? / q.max(1);
    let log_p =
        candle_nn::ops::log_softmax(&head.logits(&state)?, D::Minus1)?.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    let mut outcomes = WalkOutcomes {
        policy_correct: (query_accuracy(&logits, task)? * q as f64).round() as usize,
        correct_per_walk: vec![0; walks],
        correct_per_start_elevation_walk: vec![vec![0; walks]; learner.net.grid.elevation_count()],
        correct_per_query_half_walk: [vec![0; walks], vec![0; walks]],
        correct_per_support_walk: vec![0; walks],
        correct_per_matched_walk: vec![0; walks],
        pooled_support_correct: 0,
        best_walk_correct: 0,
        any_walk_correct: 0,
        confident_walk_correct: 0,
        majority_vote_correct: 0,
        hidden_glimpses_by_walk: dataset.has_visibility().then(|| vec![0; walks]),
        least_hidden_glimpses: dataset.has_visibility().then_some(0),
        least_hidden_walks_correct: dataset.has_visibility().then_some(0.0),
        queries: q,
    };
    for (i, item) in task.query.iter().enumerate() {
        let rows = &log_p[i * walks..(i + 1) * walks];
        let right: Vec<bool> = rows.iter().map(|row| argmax(row) == item.label).collect();
        let count_right = |counts: &mut Vec<usize>| counts.iter_mut().zip(&right).for_each(|(c, &r)| *c += r as usize);
        count_right(&mut outcomes.correct_per_walk);
        count_right(&mut outcomes.correct_per_start_elevation_walk[item.start.elevation as usize]);
        count_right(&mut outcomes.correct_per_query_half_walk[i % 2]);
        let best = (0..walks).max_by(|&a, &b| rows[a][item.label].total_cmp(&rows[b][item.label]));
        outcomes.best_walk_correct += best.is_some_and(|w| right[w]) as usize;
        outcomes.any_walk_correct += right.iter().any(|&r| r) as usize;
        let top = |row: &Vec<f32>| row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let confident = (0..walks).max_by(|&a, &b| top(&rows[a]).total_cmp(&top(&rows[b])));
        outcomes.confident_walk_correct += confident.is_some_and(|w| right[w]) as usize;
        let mut votes = vec![0usize; rows.first().map_or(0, Vec::len)];
        for row in rows {
            votes[argmax(row)] += 1;
        }
        let elected = votes.iter().enumerate().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(&a.0))).map(|(c, _)| c);
        outcomes.majority_vote_correct += (elected == Some(item.label)) as usize;
        if let Some(hidden) =
            hidden_glimpses_of_every_walk(dataset, &learner.net.grid, &learner.net.moves, item, glimpses)
        {
            let fewest = hidden.iter().copied().min().unwrap_or(0);
            let least: Vec<usize> = (0..walks).filter(|&w| hidden[w] == fewest).collect();
            let right_among = least.iter().filter(|&&w| right[w]).count() as f64 / least.len().max(1) as f64;
            outcomes.hidden_glimpses_by_walk.iter_mut().for_each(|total| {
                total.iter_mut().zip(&hidden).for_each(|(t, h)| *t += h);
            });
            outcomes.least_hidden_glimpses = outcomes.least_hidden_glimpses.map(|t| t + fewest);
            outcomes.least_hidden_walks_correct = outcomes.least_hidden_walks_correct.map(|t| t + right_among);
        }
    }
    // The support side: every support object takes walk w (the head from those states), or
    // is enrolled with the mean state over all its walks; the queries walk by `policy`, or
    // take walk w too.
    let ns = task.support.len();
    let support_state = every_walk_state(learner, dataset, &task.support, glimpses)?;
    let labels: Vec<usize> = task.support.iter().map(|i| i.label).collect();
    let right_of = |head: &crate::head::LinearHead, query_state: &Tensor| -> Result<usize> {
        let predicted = head.logits(query_state)?.argmax(D::Minus1)?.to_vec1::<u32>()?;
        Ok(predicted.iter().zip(&task.query).filter(|(&p, item)| p as usize == item.label).count())
    };
    let walk_rows = |state: &Tensor, objects: usize, w: usize| -> Result<Tensor> {
        let rows: Vec<u32> = (0..objects).map(|i| (i * walks + w) as u32).collect();
        state.index_select(&Tensor::new(rows.as_slice(), &Device::Cpu)?, 0)
    };
    for w in 0..walks {
        let head = learner.task_head(&walk_rows(&support_state, ns, w)?, &labels, task.way)?;
        outcomes.correct_per_support_walk[w] = right_of(&head, &query_rollout.embedding)?;
        outcomes.correct_per_matched_walk[w] = right_of(&head, &walk_rows(&state, q, w)?)?;
    }
    let pooled = support_state.reshape((ns, walks, learner.net.config.hidden))?.mean(1)?;
    outcomes.pooled_support_correct =
        right_of(&learner.task_head(&pooled, &labels, task.way)?, &query_rollout.embedding)?;
    Ok(outcomes)
}
