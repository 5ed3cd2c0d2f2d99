//! The look-ahead teacher: its move scores (the true class's log-probability after each move,
//! one glimpse ahead or at the end of the walk, or the next view's visibility), the teacher's
//! choice and target, and the look-ahead term that fits the policy to them.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use metaview_core::selection::argmax_allowed;
use metaview_core::{Pose, ViewSet};
use metaview_runtime::data::dataset::ViewGridDataset;

use super::{Learner, LookaheadFit, LookaheadHorizon, LossWeights};
use metaview_runtime::data::episode::Episode;

/// The look-ahead teacher's choice from [`Learner::lookahead_scores`]: per policy step, per
/// scored query, the allowed move with the highest score.
pub fn best_moves(scores: &[Vec<Vec<Option<f32>>>]) -> Vec<Vec<u32>> {
    scores.iter().map(|step| step.iter().map(|row| best_move(row)).collect()).collect()
}

/// The index of the highest score among the allowed moves (`Some`), by the runtime's one tie
/// rule ([`metaview_core::selection::argmax_allowed`]); 0 when none is allowed.
fn best_move(scores: &[Option<f32>]) -> u32 {
    let values: Vec<f32> = scores.iter().map(|s| s.unwrap_or(f32::NEG_INFINITY)).collect();
    argmax_allowed(&values, |k| scores[k].is_some()).map_or(0, |k| k as u32)
}

/// The imitation target over the moves from the teacher's scores: one-hot on the best allowed
/// move at `temperature` 0, otherwise `softmax(score / temperature)` over the allowed moves.
fn teacher_target(scores: &[Option<f32>], temperature: f64) -> Vec<f32> {
    let mut target = vec![0f32; scores.len()];
    if temperature <= 0.0 {
        target[best_move(scores) as usize] = 1.0;
        return target;
    }
    let top = scores.iter().flatten().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    for (t, s) in target.iter_mut().zip(scores) {
        if let Some(s) = s {
            *t = ((s - top) as f64 / temperature).exp() as f32;
        }
    }
    let total: f32 = target.iter().sum();
    target.iter_mut().for_each(|t| *t /= total);
    target
}

/// The look-ahead term of one policy step, averaged over the scored objects: `log_policy` `[S, M]`
/// (masked moves near -1e9) against the teacher's `scores` (`S` rows of `M`, `None` = not
/// allowed), fitted as `weights.lookahead_fit` says.
fn lookahead_fit_loss(log_policy: &Tensor, scores: &[Vec<Option<f32>>], weights: LossWeights) -> Result<Tensor> {
    let constant = |values: Vec<f32>| {
        Tensor::from_vec(values, log_policy.dims(), log_policy.device())?.to_dtype(log_policy.dtype())
    };
    match weights.lookahead_fit {
        LookaheadFit::Imitate => {
            let target =
                constant(scores.iter().flat_map(|row| teacher_target(row, weights.lookahead_temperature)).collect())?;
            (target * log_policy)?.sum(D::Minus1)?.mean_all()?.neg()
        }
        LookaheadFit::Regress => {
            let allowed = constant(scores.iter().flatten().map(|s| f32::from(u8::from(s.is_some()))).collect())?;
            let score = constant(scores.iter().flatten().map(|s| s.unwrap_or(0.0)).collect())?;
            let count = allowed.sum_keepdim(D::Minus1)?;
            let centred = |x: &Tensor| -> Result<Tensor> {
                let masked = (x * &allowed)?;
                masked.broadcast_sub(&(masked.sum_keepdim(D::Minus1)? / &count)?)? * &allowed
            };
            let error = ((centred(log_policy)? * weights.lookahead_temperature)? - centred(&score)?)?;
            (error.sqr()?.sum_keepdim(D::Minus1)? / &count)?.mean_all()
        }
    }
}

impl Learner {
    /// The look-ahead term of a task's queries (`rollout`, their walks; `head`, the task's) for
    /// `weights.lookahead_objects` of them, averaged over the policy steps, and the mean square
    /// of the teacher's centred scores (see
    /// [`TaskStats::lookahead_variance`](super::TaskStats::lookahead_variance)). Zero without a
    /// policy step.
    pub(super) fn lookahead_term(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        rollout: &crate::network::Rollout,
        head: &crate::head::LinearHead,
        no_revisit: bool,
        weights: LossWeights,
    ) -> Result<(Tensor, f64)> {
        let device = rollout.embedding.device();
        let dtype = rollout.embedding.dtype();
        let mut total = Tensor::zeros((), dtype, device)?;
        if rollout.step_log_policies.is_empty() {
            return Ok((total, 0.0));
        }
        let nq = task.query.len();
        let count = weights.lookahead_objects.clamp(1, nq);
        let scored: Vec<usize> = (0..count).map(|i| i * nq / count).collect();
        let teacher =
            self.lookahead_scores(dataset, task, &scored, rollout, head, no_revisit, weights.lookahead_horizon)?;
        let rows = Tensor::new(scored.iter().map(|&i| i as u32).collect::<Vec<_>>().as_slice(), device)?;
        let flat = LossWeights { lookahead_fit: LookaheadFit::Regress, lookahead_temperature: 1.0, ..weights };
        let mut variance = 0.0;
        for (t, step_scores) in teacher.iter().enumerate() {
            let attached = rollout.step_log_policies[t].index_select(&rows, 0)?;
            let log_policy = if weights.lookahead_shapes_state {
                attached
            } else {
                // The same masked policy, with the state detached: masked moves sit at -1e9.
                let mask = (attached.detach().lt(-1e8)?.to_dtype(dtype)? * -1e9)?;
                let scores = self.net.policy.forward(&rollout.states[t].index_select(&rows, 0)?.detach())?;
                candle_nn::ops::log_softmax(&(scores + mask)?, D::Minus1)?
            };
            total = (total + lookahead_fit_loss(&log_policy, step_scores, weights)?)?;
            let uniform = log_policy.zeros_like()?;
            variance += lookahead_fit_loss(&uniform, step_scores, flat)?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        }
        let steps = teacher.len() as f64;
        Ok(((total / steps)?, variance / steps))
    }

    /// The look-ahead teacher's scores: per policy step of `rollout` (the walks of the task's
    /// queries), per query of `scored`, per move, the log-probability of the true class under
    /// `head` after that move's glimpse (`horizon` = next glimpse) or at the last glimpse of the
    /// walk continued by the greedy policy (end of walk), `None` for a move that would revisit.
    /// Every view of every scored object is encoded once (deployment BatchNorm); states and head
    /// are detached, so the teacher passes no gradient.
    #[allow(clippy::too_many_arguments)]
    pub fn lookahead_scores(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        scored: &[usize],
        rollout: &crate::network::Rollout,
        head: &crate::head::LinearHead,
        no_revisit: bool,
        horizon: LookaheadHorizon,
    ) -> Result<Vec<Vec<Vec<Option<f32>>>>> {
        if horizon == LookaheadHorizon::NextVisibility {
            return self.visibility_scores(dataset, task, scored, rollout, no_revisit);
        }
        let objects: Vec<usize> = scored.iter().map(|&i| task.query[i].object).collect();
        let labels: Vec<u32> = scored.iter().map(|&i| task.query[i].label as u32).collect();
        let net = &self.net;
        let device = Device::Cpu;
        let grid = net.grid;
        let (q, m, v) = (objects.len(), net.moves.len(), grid.view_count());
        let hidden = net.config.hidden;
        let policy_steps = rollout.step_log_policies.len();
        let grid_poses: Vec<Pose> = grid.poses().collect();
        let every_object: Vec<usize> = objects.iter().flat_map(|&o| std::iter::repeat_n(o, v)).collect();
        let every_pose: Vec<Pose> = (0..q).flat_map(|_| grid_poses.iter().copied()).collect();
        let features = net.encode(&net.gather_views(dataset, &every_object, &every_pose, &device)?, false)?.detach();
        let glimpse = |rows: &[u32]| features.index_select(&Tensor::new(rows, &device)?, 0);
        let head = head.detach();
        let all_moves: Vec<usize> = (0..m).collect();
        let previous = net.one_hot(&all_moves, &device)?.repeat((q, 1))?;
        let true_class: Vec<u32> = labels.iter().flat_map(|&l| std::iter::repeat_n(l, m)).collect();
        let true_class = Tensor::new(true_class.as_slice(), &device)?.unsqueeze(1)?;
        let scored_rows = Tensor::new(scored.iter().map(|&i| i as u32).collect::<Vec<_>>().as_slice(), &device)?;
        let mut teacher = Vec::with_capacity(policy_steps);
        for t in 0..policy_steps {
            let state = rollout.states[t].detach().index_select(&scored_rows, 0)?;
            let state = state.unsqueeze(1)?.broadcast_as((q, m, hidden))?.reshape((q * m, hidden))?;
            let mut rows = Vec::with_capacity(q * m);
            let mut allowed = Vec::with_capacity(q);
            // Per (query, move) row: the pose after the move and the views seen by then.
            let mut poses = Vec::with_capacity(q * m);
            let mut seen_after = Vec::with_capacity(q * m);
            for (i, &query) in scored.iter().enumerate() {
                let path = &rollout.paths[query];
                let pose = path[t];
                let mut seen = ViewSet::new();
                for &p in &path[..=t] {
                    seen.insert(grid.view_index(p));
                }
                allowed.push(if no_revisit { net.unvisited_moves(pose, &seen) } else { vec![true; m] });
                for mv in net.moves.iter() {
                    let next = grid.apply(pose, mv);
                    rows.push((i * v + grid.view_index(next)) as u32);
                    let mut seen = seen;
                    seen.insert(grid.view_index(next));
                    poses.push(next);
                    seen_after.push(seen);
                }
            }
            let (mut next, mut logits) = net.step_encoded(&glimpse(&rows)?, &previous, &state)?;
            if horizon == LookaheadHorizon::EndOfWalk {
                for _ in t + 1..policy_steps {
                    let scores: Vec<Vec<f32>> = logits.to_dtype(DType::F32)?.to_vec2()?;
                    let mut chosen = Vec::with_capacity(q * m);
                    for (row, scores) in scores.iter().enumerate() {
                        let open =
                            if no_revisit { net.unvisited_moves(poses[row], &seen_after[row]) } else { vec![true; m] };
                        let k = argmax_allowed(scores, |k| open[k]).expect("unvisited_moves allows at least one move");
                        poses[row] = grid.apply(poses[row], net.moves.get(k).expect("index from the move set"));
                        seen_after[row].insert(grid.view_index(poses[row]));
                        rows[row] = ((row / m) * v + grid.view_index(poses[row])) as u32;
                        chosen.push(k);
                    }
                    (next, logits) = net.step_encoded(&glimpse(&rows)?, &net.one_hot(&chosen, &device)?, &next)?;
                }
            }
            let log_p = candle_nn::ops::log_softmax(&head.logits(&next)?, D::Minus1)?;
            let score: Vec<f32> = log_p.gather(&true_class, 1)?.squeeze(1)?.to_dtype(DType::F32)?.to_vec1()?;
            teacher.push((0..q).map(|i| (0..m).map(|k| allowed[i][k].then_some(score[i * m + k])).collect()).collect());
        }
        Ok(teacher)
    }

    /// [`LookaheadHorizon::NextVisibility`]'s scores, shaped as [`Self::lookahead_scores`]'.
    fn visibility_scores(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        scored: &[usize],
        rollout: &crate::network::Rollout,
        no_revisit: bool,
    ) -> Result<Vec<Vec<Vec<Option<f32>>>>> {
        if !dataset.has_visibility() {
            candle_core::bail!(
                "{}: loss.lookahead_horizon = \"next-visibility\" needs a dataset that records visibility (render with --occluder-seed)",
                dataset.path().display()
            );
        }
        let (net, grid) = (&self.net, self.net.grid);
        let steps = rollout.step_log_policies.len();
        let step_scores = |t: usize| -> Vec<Vec<Option<f32>>> {
            scored
                .iter()
                .map(|&query| {
                    let path = &rollout.paths[query];
                    let mut seen = ViewSet::new();
                    for &p in &path[..=t] {
                        seen.insert(grid.view_index(p));
                    }
                    let allowed =
                        if no_revisit { net.unvisited_moves(path[t], &seen) } else { vec![true; net.moves.len()] };
                    net.moves
                        .iter()
                        .zip(allowed)
                        .map(|(mv, open)| {
                            open.then(|| dataset.visibility(task.query[query].object, grid.apply(path[t], mv)))
                                .flatten()
                        })
                        .collect()
                })
                .collect()
        };
        Ok((0..steps).map(step_scores).collect())
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Var;

    use super::*;

    #[test]
    fn teacher_targets_skip_revisits_and_sharpen_with_temperature() {
        let scores = [Some(-1.0), None, Some(-0.5), Some(-3.0)];
        assert_eq!(best_move(&scores), 2);
        assert_eq!(teacher_target(&scores, 0.0), vec![0.0, 0.0, 1.0, 0.0]);
        let soft = teacher_target(&scores, 1.0);
        assert_eq!(soft[1], 0.0, "a revisit gets no mass");
        assert!((soft.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(soft[2] > soft[0] && soft[0] > soft[3]);
        assert!((soft[2] / soft[0] - 0.5f32.exp()).abs() < 1e-5, "ratio exp(score difference / T)");
        let sharp = teacher_target(&scores, 0.05);
        assert!(sharp[2] > 0.99);
    }

    #[test]
    fn regression_fits_the_scores_up_to_a_constant_over_allowed_moves() {
        let scores = vec![vec![Some(-1.0), None, Some(-0.5), Some(-3.0)]];
        let weights =
            LossWeights { lookahead_fit: LookaheadFit::Regress, lookahead_temperature: 1.0, ..Default::default() };
        let loss = |row: [f32; 4]| -> f32 {
            let log_policy = Tensor::new(&[row], &Device::Cpu).unwrap();
            lookahead_fit_loss(&log_policy, &scores, weights).unwrap().to_scalar::<f32>().unwrap()
        };
        assert!(loss([1.0, -1e9, 1.5, -1.0]).abs() < 1e-6, "the scores shifted by 2, the revisit ignored");
        // Centred errors (-0.5, +0.5, 0) over the three allowed moves: mean square 1/6.
        assert!((loss([-1.5, -1e9, 0.0, -3.0]) - 1.0 / 6.0).abs() < 1e-5);
        // A policy rating every move alike (what `TaskStats::lookahead_variance` is measured
        // with) errs by the centred scores (0.5, 1, -1.5): their mean square, 7/6.
        assert!((loss([0.0; 4]) - 7.0 / 6.0).abs() < 1e-5);
        // The gradient is 2 * centred error / 3 on the allowed moves (the centring's own
        // derivative sums to zero against a centred error), nothing on the revisit.
        let log_policy = Var::new(&[[-1.5f32, -1e9, 0.0, -3.0]], &Device::Cpu).unwrap();
        let grads = lookahead_fit_loss(log_policy.as_tensor(), &scores, weights).unwrap().backward().unwrap();
        let gradient = grads.get(log_policy.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (g, want) in gradient.iter().zip([-1.0 / 3.0, 0.0, 1.0 / 3.0, 0.0]) {
            assert!((g - want).abs() < 1e-5, "{gradient:?}");
        }
        // At temperature 0.5 the log-probabilities fit twice the scores: a sharper policy.
        let sharper = LossWeights { lookahead_temperature: 0.5, ..weights };
        let log_policy = Tensor::new(&[[-2.0f32, -1e9, -1.0, -6.0]], &Device::Cpu).unwrap();
        assert!(lookahead_fit_loss(&log_policy, &scores, sharper).unwrap().to_scalar::<f32>().unwrap().abs() < 1e-6);
    }
}
