//! The per-object loss of a set of objects: its weights ([`LossWeights`], with the look-ahead
//! teacher's settings), the policy's reward, the recognition loss itself (cross-entropy,
//! REINFORCE with a leave-one-out baseline, entropy) and the figures of a task ([`TaskStats`]).

use candle_core::{DType, Result, Tensor, D};
use serde::{Deserialize, Serialize};

/// What the policy is rewarded for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Reward {
    /// The paper: 1 if the final prediction is right, for every move; leave-one-out baseline
    /// over the task's queries.
    Correct,
    /// Per move, what the rest of the walk added to the log-probability of the true class
    /// (`log p_T(y) - log p_t(y)`, the head applied to the state after each glimpse); leave-one-out
    /// baseline per step over the task's queries.
    LogProbGain,
}

/// How the policy learns from the look-ahead teacher's move scores.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LookaheadFit {
    /// Cross-entropy against the teacher's target distribution over the moves.
    Imitate,
    /// Squared error between the policy's and the teacher's centred scores.
    Regress,
}

/// What the look-ahead teacher scores a move by.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LookaheadHorizon {
    /// The true class's log-probability right after the move's glimpse (one step).
    NextGlimpse,
    /// The true class's log-probability at the last glimpse, the walk continued after the move
    /// by the current policy, greedy (the move's value under the policy being learned).
    EndOfWalk,
    /// How much of the object the move's next view shows, as the dataset records it (renders
    /// with boards): a simulator's privileged teacher that knows where every board stands and
    /// nothing of the label. Scores in [0, 1].
    NextVisibility,
}

/// Weights of the loss terms.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossWeights {
    /// lambda1, REINFORCE (paper: 10).
    pub reinforce: f64,
    /// lambda2, negative policy entropy (paper: 0.003).
    pub entropy: f64,
    /// The policy's reward (paper: `correct`).
    pub reward: Reward,
    /// lambda3, imitation of a one-step look-ahead teacher (not in the paper; 0 = off): per move
    /// of a query object, the cross-entropy of the policy against the allowed move whose next
    /// glimpse would give the true class the highest probability under the task's adapted head.
    /// Training only: the deployed policy is the same head, greedy.
    pub lookahead: f64,
    /// The teacher's target: 0 = the best move only (one-hot), otherwise a softmax of the move
    /// scores (log-probabilities of the true class, nats) at this temperature. Either way the
    /// target is a constant of the loss: no gradient flows through the teacher.
    pub lookahead_temperature: f64,
    /// How the policy learns from the teacher's scores: `imitate` (cross-entropy against the
    /// target above) or `regress` (the policy's log-probabilities, times the temperature, fit the
    /// scores, both centred over the allowed moves, squared error in nats^2; the temperature must
    /// be positive). Regression makes the policy logits a one-step value of each move, whose
    /// argmax is the move with the best expected score given the state whatever the true class,
    /// and the training policy Boltzmann exploration over those values at the temperature. The
    /// scores are constants of the loss (a semi-gradient, as in temporal-difference learning).
    pub lookahead_fit: LookaheadFit,
    /// How far the teacher looks: `next-glimpse` (the move's next glimpse) or `end-of-walk` (the
    /// final state after the move and the current greedy policy's remaining moves; on the last
    /// policy step the two agree); or `next-visibility`, a teacher that scores a move by how much
    /// of the object its next view shows (datasets that record visibility).
    pub lookahead_horizon: LookaheadHorizon,
    /// Whether the look-ahead imitation trains the whole network through the states (`true`) or
    /// only the policy head, on detached states (`false`).
    pub lookahead_shapes_state: bool,
    /// Query objects per task that the look-ahead teacher scores (evenly spaced over the query
    /// list; at most all of them): each costs one encoding of every view of the grid.
    pub lookahead_objects: usize,
    /// Weight of the unknown-object term (not in the paper; 0 = off), for open-set recognition:
    /// each training task also shows the network `unknown_classes` x `data.task.query` objects of
    /// further meta-training classes that are in none of its labels, walked by the same policy,
    /// and this term is their cross-entropy against the uniform distribution over the task's
    /// labels (outlier exposure, Hendrycks et al. 2019), so that the adapted head's confidence
    /// falls on objects of no enrolled class. Category tasks of the deployable variant only.
    pub unknown: f64,
    /// Further classes per training task whose objects the unknown-object term sees.
    pub unknown_classes: usize,
    /// Weight of the multi-view contrastive term beside the episodic loss (not in the paper;
    /// 0 = off): every query object is walked a second time from another start pose, and
    /// [`multi_view_contrastive`] pulls its two final states together and away from the task's
    /// other objects. With `optim.objective = "contrastive"` the term is the whole loss (the
    /// pretraining stage) whatever this weight.
    #[serde(skip_serializing_if = "is_zero")]
    pub contrastive: f64,
    /// The contrastive term's temperature (SupCon's 0.1).
    #[serde(skip_serializing_if = "is_default_contrastive_temperature")]
    pub contrastive_temperature: f64,
    /// Weight of the self-distillation term of a many-shot run (not in the paper; 0 = off; Tian
    /// et al. 2020): the teacher (`optim.teacher`, a trained many-shot run) walks every object
    /// along the student's own path, and [`distillation_loss`] fits the student's classifier to
    /// the teacher's softened class probabilities, beside the student's cross-entropy.
    #[serde(skip_serializing_if = "is_zero")]
    pub distill: f64,
    /// The distillation temperature (Tian et al.'s 4).
    #[serde(skip_serializing_if = "is_default_distill_temperature")]
    pub distill_temperature: f64,
}

/// The distillation temperature a configuration gets when it names none.
pub const DEFAULT_DISTILL_TEMPERATURE: f64 = 4.0;

fn is_default_distill_temperature(t: &f64) -> bool {
    *t == DEFAULT_DISTILL_TEMPERATURE
}

/// The contrastive temperature a configuration gets when it names none.
pub const DEFAULT_CONTRASTIVE_TEMPERATURE: f64 = 0.1;

// A configuration without the contrastive term keeps its bytes (and so its hashes).
fn is_zero(weight: &f64) -> bool {
    *weight == 0.0
}

fn is_default_contrastive_temperature(t: &f64) -> bool {
    *t == DEFAULT_CONTRASTIVE_TEMPERATURE
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            reinforce: 10.0,
            entropy: 0.003,
            reward: Reward::Correct,
            lookahead: 0.0,
            lookahead_temperature: 0.0,
            lookahead_fit: LookaheadFit::Imitate,
            lookahead_horizon: LookaheadHorizon::NextGlimpse,
            lookahead_shapes_state: true,
            lookahead_objects: 5,
            unknown: 0.0,
            unknown_classes: 1,
            contrastive: 0.0,
            contrastive_temperature: DEFAULT_CONTRASTIVE_TEMPERATURE,
            distill: 0.0,
            distill_temperature: DEFAULT_DISTILL_TEMPERATURE,
        }
    }
}

/// The paper's per-object loss of a set of objects, averaged:
/// `CE + lambda1 * REINFORCE + lambda2 * (-entropy)` from their logits `[B, N]` under `head`,
/// their rollout and true labels (the look-ahead term is not included).
pub fn recognition_loss(
    logits: &Tensor,
    rollout: &crate::network::Rollout,
    labels: &[u32],
    head: &crate::head::LinearHead,
    weights: LossWeights,
) -> Result<(Tensor, TaskStats)> {
    let ce = cross_entropy(logits, labels)?;
    let predicted: Vec<u32> = logits.argmax(D::Minus1)?.to_vec1()?;
    let rewards: Vec<f32> = predicted.iter().zip(labels).map(|(p, l)| f32::from(u8::from(p == l))).collect();
    let n = rewards.len();
    let total: f32 = rewards.iter().sum();
    let as_tensor = |v: &[f32]| Tensor::new(v, logits.device())?.to_dtype(logits.dtype());
    let reinforce = match weights.reward {
        Reward::Correct => (as_tensor(&leave_one_out(&rewards))? * &rollout.log_prob)?.mean_all()?.neg()?,
        Reward::LogProbGain => {
            let targets = Tensor::new(labels, logits.device())?.unsqueeze(1)?;
            let true_log_prob = |state: &Tensor| -> Result<Vec<f32>> {
                let lp = candle_nn::ops::log_softmax(&head.logits(&state.detach())?, D::Minus1)?;
                lp.gather(&targets, 1)?.squeeze(1)?.to_dtype(DType::F32)?.to_vec1::<f32>()
            };
            let last = true_log_prob(rollout.states.last().expect("at least one glimpse"))?;
            let mut surrogate = Tensor::zeros(n, logits.dtype(), logits.device())?;
            for (t, step_log_prob) in rollout.step_log_probs.iter().enumerate() {
                let before = true_log_prob(&rollout.states[t])?;
                let gain: Vec<f32> = last.iter().zip(&before).map(|(l, b)| l - b).collect();
                surrogate = (surrogate + (as_tensor(&leave_one_out(&gain))? * step_log_prob)?)?;
            }
            surrogate.mean_all()?.neg()?
        }
    };
    let entropy = rollout.entropy.mean_all()?;
    let loss = ((&ce + (&reinforce * weights.reinforce)?)? - (&entropy * weights.entropy)?)?;
    let scalar = |t: &Tensor| t.to_dtype(DType::F64)?.to_scalar::<f64>();
    let stats = TaskStats {
        loss: scalar(&loss)?,
        cross_entropy: scalar(&ce)?,
        reinforce: scalar(&reinforce)?,
        entropy: scalar(&entropy)?,
        lookahead: 0.0,
        lookahead_variance: 0.0,
        unknown: 0.0,
        accuracy: total as f64 / n as f64,
    };
    Ok((loss, stats))
}

/// The mean cross-entropy of logits `[B, N]` against `labels` (candle-nn's, by
/// [`crate::network::pick`] instead of `gather`, so that it can be differentiated twice).
pub fn cross_entropy(logits: &Tensor, labels: &[u32]) -> Result<Tensor> {
    let labels: Vec<usize> = labels.iter().map(|&l| l as usize).collect();
    let log_p = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    crate::network::pick(&log_p, &labels)?.sum_all()?.affine(-1.0 / labels.len() as f64, 0.0)
}

/// The unknown-object term of logits `[U, N]` of objects of no label: the mean over objects of
/// the cross-entropy against the uniform distribution over the `N` labels, less its minimum
/// `ln N`, so it is 0 exactly when every object is given probability `1 / N` for every label.
pub fn unknown_loss(logits: &Tensor) -> Result<Tensor> {
    let way = logits.dim(D::Minus1)? as f64;
    candle_nn::ops::log_softmax(logits, D::Minus1)?.mean(D::Minus1)?.mean_all()?.neg()? - way.ln()
}

/// The multi-view contrastive loss (SimCLR's NT-Xent) of two walks of the same `M` objects:
/// `first` and `second` are their final states `[M, H]`, row `i` of both the same object. Over
/// the `2M` L2-normalised states, each one's positive is the other walk of its object and its
/// negatives are the other `2M - 2` states, so every other object of the batch. Returns the mean
/// over the `2M` states of `-log softmax_j(cos(z_i, z_j) / temperature)` at the positive (`j != i`),
/// and the fraction of states whose most similar other state is their positive.
pub fn multi_view_contrastive(first: &Tensor, second: &Tensor, temperature: f64) -> Result<(Tensor, f64)> {
    let m = first.dim(0)?;
    if m < 2 || second.dims() != first.dims() {
        candle_core::bail!("the contrastive term needs two walks of the same 2 or more objects");
    }
    let z = Tensor::cat(&[first, second], 0)?;
    let norm = (z.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?;
    let z = z.broadcast_div(&norm)?;
    let similarity = (z.matmul(&z.t()?)? * (1.0 / temperature))?;
    // A state is never its own candidate: its diagonal entry is pushed far below the others.
    let eye: Vec<f32> = (0..4 * m * m).map(|k| if k / (2 * m) == k % (2 * m) { 1e9 } else { 0.0 }).collect();
    let eye = Tensor::from_vec(eye, (2 * m, 2 * m), z.device())?.to_dtype(z.dtype())?;
    let similarity = (similarity - eye)?;
    let positives: Vec<usize> = (0..2 * m).map(|i| (i + m) % (2 * m)).collect();
    let log_p = candle_nn::ops::log_softmax(&similarity, D::Minus1)?;
    let loss = crate::network::pick(&log_p, &positives)?.sum_all()?.affine(-1.0 / (2 * m) as f64, 0.0)?;
    let nearest: Vec<u32> = similarity.argmax(D::Minus1)?.to_vec1()?;
    let found = nearest.iter().zip(&positives).filter(|(&n, &p)| n as usize == p).count();
    Ok((loss, found as f64 / (2 * m) as f64))
}

/// The distillation term of a student's logits `[B, C]` against a teacher's (a constant: no
/// gradient reaches the teacher): `T^2` times the mean over rows of
/// `KL(softmax(teacher / T) || softmax(student / T))` (Hinton et al. 2015; the `T^2` keeps its
/// gradient's scale as the temperature changes).
pub fn distillation_loss(student: &Tensor, teacher: &Tensor, temperature: f64) -> Result<Tensor> {
    if student.dims() != teacher.dims() {
        candle_core::bail!("distillation: student logits {:?}, teacher {:?}", student.dims(), teacher.dims());
    }
    let rows = student.dim(0)? as f64;
    let t_log_p = candle_nn::ops::log_softmax(&(teacher.detach() / temperature)?, D::Minus1)?;
    let s_log_p = candle_nn::ops::log_softmax(&(student / temperature)?, D::Minus1)?;
    let kl = (t_log_p.exp()? * (&t_log_p - s_log_p)?)?.sum_all()?;
    kl.affine(temperature * temperature / rows, 0.0)
}

/// `values[i] - mean of the others`, the leave-one-out baseline (zeros for a single value).
fn leave_one_out(values: &[f32]) -> Vec<f32> {
    let n = values.len();
    let total: f32 = values.iter().sum();
    values.iter().map(|&v| if n > 1 { v - (total - v) / (n - 1) as f32 } else { 0.0 }).collect()
}

/// Figures of one task (or their sum or mean over tasks).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TaskStats {
    pub loss: f64,
    pub cross_entropy: f64,
    pub reinforce: f64,
    pub entropy: f64,
    /// The look-ahead term (0 when off).
    pub lookahead: f64,
    /// The mean square of the look-ahead teacher's move scores centred over the allowed moves
    /// (nats^2; 0 when off): the regression error of a policy that rates every move alike, so
    /// that with `lookahead_fit = regress`, `1 - lookahead / lookahead_variance` is the fraction
    /// of the scores' spread that the policy explains.
    pub lookahead_variance: f64,
    /// The unknown-object term ([`unknown_loss`]; 0 when off).
    pub unknown: f64,
    pub accuracy: f64,
}

impl TaskStats {
    /// Field-wise sum.
    pub fn add(&mut self, other: &TaskStats) {
        self.loss += other.loss;
        self.cross_entropy += other.cross_entropy;
        self.reinforce += other.reinforce;
        self.entropy += other.entropy;
        self.lookahead += other.lookahead;
        self.lookahead_variance += other.lookahead_variance;
        self.unknown += other.unknown;
        self.accuracy += other.accuracy;
    }

    /// Every field divided by `n`.
    pub fn divided(&self, n: f64) -> TaskStats {
        TaskStats {
            loss: self.loss / n,
            cross_entropy: self.cross_entropy / n,
            reinforce: self.reinforce / n,
            entropy: self.entropy / n,
            lookahead: self.lookahead / n,
            lookahead_variance: self.lookahead_variance / n,
            unknown: self.unknown / n,
            accuracy: self.accuracy / n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn the_contrastive_term_is_small_when_the_walks_agree_and_ln_of_the_candidates_when_all_alike() {
        let d = Device::Cpu;
        // Three objects with orthogonal states, both walks alike: each positive is the one
        // candidate at similarity 1 / t, the 4 others at 0.
        let a = Tensor::new(&[[1.0f64, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]], &d).unwrap();
        let (loss, found) = multi_view_contrastive(&a, &a, 0.1).unwrap();
        let expected = -(10f64 - (10f64.exp() + 4.0).ln());
        let got = loss.to_scalar::<f64>().unwrap();
        assert!((got - expected).abs() < 1e-9, "{got} vs {expected}");
        assert_eq!(found, 1.0);
        // Every state the same direction: all 5 candidates alike, ln 5, whatever the scale.
        let same = Tensor::new(&[[1.0f64, 1.0], [2.0, 2.0], [3.0, 3.0]], &d).unwrap();
        let got = multi_view_contrastive(&same, &same.affine(0.5, 0.0).unwrap(), 0.1).unwrap().0;
        assert!((got.to_scalar::<f64>().unwrap() - 5f64.ln()).abs() < 1e-9);
        // Swapped walks: each state's positive is now another object's state.
        let b = Tensor::new(&[[0.0f64, 2.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 3.0]], &d).unwrap();
        let (worse, found) = multi_view_contrastive(&a, &b, 0.1).unwrap();
        assert!(worse.to_scalar::<f64>().unwrap() > 5.0);
        assert!((found - 2.0 / 6.0).abs() < 1e-12, "only the third object's walks agree: {found}");
        assert!(multi_view_contrastive(&a.narrow(0, 0, 1).unwrap(), &a.narrow(0, 0, 1).unwrap(), 0.1).is_err());
    }

    #[test]
    fn the_distillation_term_is_zero_for_a_copy_of_the_teacher_and_the_scaled_kl_otherwise() {
        let d = Device::Cpu;
        let teacher = Tensor::new(&[[2.0f64, 0.0, -1.0], [0.5, 0.5, 3.0]], &d).unwrap();
        let same = distillation_loss(&teacher, &teacher, 4.0).unwrap().to_scalar::<f64>().unwrap();
        assert!(same.abs() < 1e-12, "{same}");
        // One row, two classes, T = 2: teacher (ln 3, 0) / 2 against a uniform student.
        let t = Tensor::new(&[[2.0 * 3f64.ln(), 0.0]], &d).unwrap();
        let s = Tensor::new(&[[1.0f64, 1.0]], &d).unwrap();
        let p = [0.75f64, 0.25];
        let kl: f64 = p.iter().map(|p| p * (p / 0.5).ln()).sum();
        let got = distillation_loss(&s, &t, 2.0).unwrap().to_scalar::<f64>().unwrap();
        assert!((got - 4.0 * kl).abs() < 1e-12, "{got} vs {}", 4.0 * kl);
        assert!(distillation_loss(&s, &teacher, 2.0).is_err());
    }

    #[test]
    fn unknown_loss_is_zero_at_uniform_and_the_cross_entropy_to_uniform_otherwise() {
        let d = Device::Cpu;
        let uniform = Tensor::new(&[[3.0f64, 3.0, 3.0], [-1.0, -1.0, -1.0]], &d).unwrap();
        assert!(unknown_loss(&uniform).unwrap().to_scalar::<f64>().unwrap().abs() < 1e-15);
        // Logits (ln 2, 0): probabilities 2/3 and 1/3.
        let skewed = Tensor::new(&[[2f64.ln(), 0.0]], &d).unwrap();
        let expected = -0.5 * ((2.0f64 / 3.0).ln() + (1.0f64 / 3.0).ln()) - 2f64.ln();
        let got = unknown_loss(&skewed).unwrap().to_scalar::<f64>().unwrap();
        assert!((got - expected).abs() < 1e-12, "{got} vs {expected}");
        assert!(got > 0.0);
    }
}
