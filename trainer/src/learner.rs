//! Meta-learning MetaView: the network, its per-task adaptation (the deployable variant's head
//! steps, the paper's all-parameter step, or the many-shot baseline's fine-tuned layer), the
//! per-task loss, evaluation, checkpoints and the optimizer.
//!
//! Per-task loss on the query set after adapting on the support set:
//! `CE + lambda1 * REINFORCE + lambda2 * (-entropy)`. REINFORCE rewards 1 for a correct final
//! prediction; its baseline is the leave-one-out mean reward of the task's other queries, which
//! removes the task's difficulty from the signal without a learned critic.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Module, Result, Tensor, Var, D};
use candle_nn::{Init, VarBuilder, VarMap};
use metaview_runtime::atomic::write_atomically;
use metaview_runtime::dataset::ViewGridDataset;
use metaview_runtime::selection::argmax_allowed;
use metaview_runtime::{GridSpec, MoveSet, Pose, ViewSet};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::episode::{Episode, TaskItem};
use crate::head::adapt;
use crate::model::{MetaViewNet, ModelConfig, MovePolicy};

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
        }
    }
}

/// The paper's per-object loss of a set of objects, averaged:
/// `CE + lambda1 * REINFORCE + lambda2 * (-entropy)` from their logits `[B, N]` under `head`,
/// their rollout and true labels (the look-ahead term is not included).
pub fn recognition_loss(
    logits: &Tensor,
    rollout: &crate::model::Rollout,
    labels: &[u32],
    head: &crate::head::LinearHead,
    weights: LossWeights,
) -> Result<(Tensor, TaskStats)> {
    let targets = Tensor::new(labels, logits.device())?;
    let ce = candle_nn::loss::cross_entropy(logits, &targets)?;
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
        accuracy: total as f64 / n as f64,
    };
    Ok((loss, stats))
}

/// The fraction of `task`'s queries whose logits (`[Q, N]`, in query order) rank the true label
/// first.
pub fn query_accuracy(logits: &Tensor, task: &Episode) -> Result<f64> {
    let predicted: Vec<u32> = logits.argmax(D::Minus1)?.to_vec1()?;
    let correct = predicted.iter().zip(&task.query).filter(|(&p, i)| p as usize == i.label).count();
    Ok(correct as f64 / task.query.len() as f64)
}

/// The look-ahead teacher's choice from [`Learner::lookahead_scores`]: per policy step, per
/// scored query, the allowed move with the highest score.
pub fn best_moves(scores: &[Vec<Vec<Option<f32>>>]) -> Vec<Vec<u32>> {
    scores.iter().map(|step| step.iter().map(|row| best_move(row)).collect()).collect()
}

/// The index of the highest score among the allowed moves (`Some`), by the runtime's one tie
/// rule ([`metaview_runtime::selection::argmax_allowed`]); 0 when none is allowed.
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

/// `net`'s rollout of task items, each from its start pose (one batch per glimpse).
#[allow(clippy::too_many_arguments)]
fn look_at(
    net: &MetaViewNet,
    dataset: &ViewGridDataset,
    items: &[&TaskItem],
    glimpses: usize,
    policy: MovePolicy,
    no_revisit: bool,
    train: bool,
    rng: &mut ChaCha8Rng,
) -> Result<crate::model::Rollout> {
    let objects: Vec<usize> = items.iter().map(|i| i.object).collect();
    let starts: Vec<Pose> = items.iter().map(|i| i.start).collect();
    net.rollout(dataset, &objects, &starts, glimpses, policy, no_revisit, train, rng)
}

/// `values[i] - mean of the others`, the leave-one-out baseline (zeros for a single value).
fn leave_one_out(values: &[f32]) -> Vec<f32> {
    let n = values.len();
    let total: f32 = values.iter().sum();
    values.iter().map(|&v| if n > 1 { v - (total - v) / (n - 1) as f32 } else { 0.0 }).collect()
}

/// How the head adapts to a task.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptationConfig {
    /// Closed-form gradient steps after the prototype initialisation.
    pub steps: usize,
    /// Initial value of every meta-learned step size.
    pub initial_step_size: f64,
    /// `heads` (deployable: prototypes and the meta-learned closed-form steps) or
    /// `all-parameters` (the paper: one SGD step of every weight on the support loss, with a
    /// meta-learned N-way head `maml_head.*` that the step adapts too).
    pub variant: Variant,
    /// All-parameter variant: the inner learning rate alpha (paper: 1e-3).
    pub inner_rate: f64,
    /// All-parameter variant: treat the inner gradient as a constant (first-order MAML). The
    /// second-order form needs the double backward of the custom kernels, which they lack, so
    /// `false` is refused.
    pub first_order: bool,
    /// Many-shot baseline: gradient-descent iterations of the fresh last layer on the support
    /// (validation during training; `metaview-train eval` tunes it on meta-validation tasks).
    pub fine_tune_iterations: usize,
    /// Many-shot baseline: the fine-tuning learning rate.
    pub fine_tune_rate: f64,
}

impl Default for AdaptationConfig {
    fn default() -> Self {
        AdaptationConfig {
            steps: 1,
            initial_step_size: 0.1,
            variant: Variant::Heads,
            inner_rate: 1e-3,
            first_order: true,
            fine_tune_iterations: 50,
            fine_tune_rate: 0.1,
        }
    }
}

/// Which parameters a task adapts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// The deployable variant: only the head, from prototypes, by meta-learned closed-form steps.
    Heads,
    /// The paper's MAML: every weight, one gradient step of the per-object loss on the support.
    AllParameters,
}

/// The paper's inner step: the meta-learned N-way head and the step's rate and loss weights.
#[derive(Clone, Debug)]
pub struct AllParameterStep {
    /// `maml_head.{weight,bias}`, `[N, H]` and `[N]`.
    pub head: crate::head::LinearHead,
    pub rate: f64,
    /// The support loss of the inner step (the same per-object loss as the outer one).
    pub weights: LossWeights,
}

/// How a task's head is made from its support embeddings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum HeadRule {
    /// Prototypes, then the meta-learned closed-form steps ([`crate::head::adapt`]).
    MetaLearned,
    /// A fresh layer fine-tuned on the support ([`crate::head::fine_tuned_head`]).
    FineTuned { iterations: usize, rate: f64 },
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
            accuracy: self.accuracy / n,
        }
    }
}

/// How many of the glimpses of `object` along `path` are hidden
/// ([`ViewGridDataset::hidden`]), or `None` when `dataset` does not record visibility.
pub fn hidden_glimpses(dataset: &ViewGridDataset, object: usize, path: &[Pose]) -> Option<usize> {
    path.iter().map(|&pose| dataset.hidden(object, pose).map(usize::from)).sum()
}

/// The network, the adaptation step sizes, and all their variables. A clone shares them.
#[derive(Clone)]
pub struct Learner {
    pub varmap: VarMap,
    pub net: MetaViewNet,
    /// `[k]` meta-learned step sizes (`adapt.step_sizes`).
    pub step_sizes: Tensor,
    /// How evaluation makes a task's head.
    pub head_rule: HeadRule,
    /// The many-shot classifier over all training labels (`classifier.{weight,bias}`), when
    /// trained so: [`Learner::task_loss`] then classifies every object of the task with it.
    pub classifier: Option<crate::head::LinearHead>,
    /// The paper's all-parameter variant, when set: every task adapts all weights.
    pub all_parameters: Option<AllParameterStep>,
    /// Deployment mode only: the support objects' move policy when it differs from the queries'
    /// (a diagnostic: do walks that differ between support and query hurt?); `None` = the
    /// queries' policy.
    pub support_policy: Option<MovePolicy>,
}

impl Learner {
    /// A freshly initialised F32 learner; `seed` fixes the initial weights.
    pub fn new(
        config: ModelConfig,
        adaptation: AdaptationConfig,
        grid: GridSpec,
        moves: MoveSet,
        image_size: usize,
        seed: u64,
    ) -> Result<Learner> {
        Learner::with_dtype(config, adaptation, grid, moves, image_size, seed, DType::F32)
    }

    /// As [`Learner::new`] with weights of `dtype` (F64 for gradient checks).
    pub fn with_dtype(
        config: ModelConfig,
        adaptation: AdaptationConfig,
        grid: GridSpec,
        moves: MoveSet,
        image_size: usize,
        seed: u64,
        dtype: DType,
    ) -> Result<Learner> {
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, dtype, &device);
        let net = MetaViewNet::new(config, grid, moves, image_size, vb.clone())?;
        let step_sizes =
            vb.get_with_hints(adaptation.steps, "adapt.step_sizes", Init::Const(adaptation.initial_step_size))?;
        let learner = Learner {
            varmap,
            net,
            step_sizes,
            head_rule: HeadRule::MetaLearned,
            support_policy: None,
            classifier: None,
            all_parameters: None,
        };
        learner.initialize(seed)?;
        Ok(learner)
    }

    /// Re-draws every convolution and linear layer from a ChaCha8 stream seeded by `seed`
    /// (candle's CPU generator cannot be seeded): weights and biases uniform in
    /// `±1/sqrt(fan_in)`, PyTorch's default. BatchNorm and step sizes keep their constants.
    fn initialize(&self, seed: u64) -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let vars = self.named_vars();
        let fan_in: HashMap<String, usize> = vars
            .iter()
            .filter(|(name, var)| name.ends_with(".weight") && var.rank() >= 2)
            .map(|(name, var)| (name.trim_end_matches(".weight").to_string(), var.elem_count() / var.dims()[0]))
            .collect();
        for (name, var) in vars {
            let Some((layer, _)) = name.rsplit_once('.') else { continue };
            let Some(&fan) = fan_in.get(layer) else { continue };
            let bound = 1.0 / (fan as f32).sqrt();
            let values: Vec<f32> = (0..var.elem_count()).map(|_| rng.random_range(-bound..bound)).collect();
            var.set(&Tensor::from_vec(values, var.dims(), var.device())?.to_dtype(var.dtype())?)?;
        }
        Ok(())
    }

    /// Adds the many-shot classifier over `labels` training labels (zero weights), its
    /// variables named `classifier.weight` `[labels, H]` and `classifier.bias` `[labels]`.
    pub fn add_classifier(&mut self, labels: usize) -> Result<()> {
        let vb = VarBuilder::from_varmap(&self.varmap, self.net.dtype, &Device::Cpu).pp("classifier");
        let weight = vb.get_with_hints((labels, self.net.config.hidden), "weight", Init::Const(0.0))?;
        let bias = vb.get_with_hints(labels, "bias", Init::Const(0.0))?;
        self.classifier = Some(crate::head::LinearHead { weight, bias });
        Ok(())
    }

    /// Switches to the paper's all-parameter variant for `way`-way tasks: adds the N-way head
    /// (zero weights) named `maml_head.weight` `[way, H]` and `maml_head.bias` `[way]`.
    pub fn use_all_parameter_step(&mut self, way: usize, rate: f64, weights: LossWeights) -> Result<()> {
        let vb = VarBuilder::from_varmap(&self.varmap, self.net.dtype, &Device::Cpu).pp("maml_head");
        let weight = vb.get_with_hints((way, self.net.config.hidden), "weight", Init::Const(0.0))?;
        let bias = vb.get_with_hints(way, "bias", Init::Const(0.0))?;
        let head = crate::head::LinearHead { weight, bias };
        self.all_parameters = Some(AllParameterStep { head, rate, weights });
        Ok(())
    }

    /// The paper's inner step on a task's support: `net` (the learner's network, or a copy of it
    /// with private running statistics) and the N-way head after one first-order gradient step of
    /// the support's per-object loss on every weight. Moves come from `policy`; `batch_statistics`
    /// runs BatchNorm on the support batch's statistics (and records them in `net`'s running
    /// ones), as the variant trains and is evaluated ([`Learner::forward_task`]); otherwise the
    /// running statistics are used.
    #[allow(clippy::too_many_arguments)]
    pub fn all_parameter_step(
        &self,
        net: &MetaViewNet,
        step: &AllParameterStep,
        dataset: &ViewGridDataset,
        task: &Episode,
        glimpses: usize,
        policy: MovePolicy,
        no_revisit: bool,
        batch_statistics: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<(MetaViewNet, crate::head::LinearHead)> {
        let support: Vec<&TaskItem> = task.support.iter().collect();
        let rollout = look_at(net, dataset, &support, glimpses, policy, no_revisit, batch_statistics, rng)?;
        let labels: Vec<u32> = task.support.iter().map(|i| i.label as u32).collect();
        let logits = step.head.logits(&rollout.embedding)?;
        let (loss, _) = recognition_loss(&logits, &rollout, &labels, &step.head, step.weights)?;
        let grads = loss.backward()?;
        let mut adapt = |w: &Tensor| -> Result<Tensor> {
            match grads.get(w) {
                Some(g) => w - (g.detach() * step.rate)?,
                None => Ok(w.clone()),
            }
        };
        let head = crate::head::LinearHead { weight: adapt(&step.head.weight)?, bias: adapt(&step.head.bias)? };
        Ok((net.map_weights(&mut adapt)?, head))
    }

    /// The head of a task from its support embeddings `[n, H]`, by [`Learner::head_rule`].
    pub fn task_head(&self, support: &Tensor, labels: &[usize], way: usize) -> Result<crate::head::LinearHead> {
        match self.head_rule {
            HeadRule::MetaLearned => adapt(support, labels, way, &self.step_sizes),
            HeadRule::FineTuned { iterations, rate } => {
                crate::head::fine_tuned_head(support, labels, way, iterations, rate)
            }
        }
    }

    /// Looks at a task's support and query objects (one batch per glimpse) and returns the
    /// rollout of all of them, support first.
    #[allow(clippy::too_many_arguments)]
    pub fn look_at_task(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        glimpses: usize,
        policy: MovePolicy,
        no_revisit: bool,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<crate::model::Rollout> {
        let items: Vec<&TaskItem> = task.support.iter().chain(&task.query).collect();
        look_at(&self.net, dataset, &items, glimpses, policy, no_revisit, train, rng)
    }

    /// Looks at a task's support and query objects (one batch per glimpse), makes the head from
    /// the support and returns the query logits `[Q, N]`, the rollout of the queries and the head.
    /// With the many-shot classifier, the task has no support and its queries are classified by
    /// the classifier.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_task(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        glimpses: usize,
        policy: MovePolicy,
        no_revisit: bool,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, crate::model::Rollout, crate::head::LinearHead)> {
        if let Some(step) = &self.all_parameters {
            // The variant runs BatchNorm on batch statistics in training and in evaluation alike
            // (the transductive BatchNorm of MAML's reference implementation): the inner step on
            // the support batch, the queries as one batch. Evaluation works on a copy whose
            // running statistics it leaves untouched. With running statistics instead, the
            // support gradient's channel-shift components, which batch statistics cancel and
            // meta-training therefore never shapes, are applied too; at the paper's rates they
            // drove channels below the ReLU and gave every query one class (validation exactly
            // at chance).
            let private;
            let net = if train {
                &self.net
            } else {
                private = self.net.with_private_statistics()?;
                &private
            };
            let (adapted, head) =
                self.all_parameter_step(net, step, dataset, task, glimpses, policy, no_revisit, true, rng)?;
            let query: Vec<&TaskItem> = task.query.iter().collect();
            let rollout = look_at(&adapted, dataset, &query, glimpses, policy, no_revisit, true, rng)?;
            return Ok((head.logits(&rollout.embedding)?, rollout, head));
        }
        if let Some(support_policy) = self.support_policy.filter(|&p| p != policy && !train) {
            let support: Vec<&TaskItem> = task.support.iter().collect();
            let query: Vec<&TaskItem> = task.query.iter().collect();
            let support = look_at(&self.net, dataset, &support, glimpses, support_policy, no_revisit, train, rng)?;
            let rollout = look_at(&self.net, dataset, &query, glimpses, policy, no_revisit, train, rng)?;
            let labels: Vec<usize> = task.support.iter().map(|i| i.label).collect();
            let head = self.task_head(&support.embedding, &labels, task.way)?;
            return Ok((head.logits(&rollout.embedding)?, rollout, head));
        }
        let rollout = self.look_at_task(dataset, task, glimpses, policy, no_revisit, train, rng)?;
        let ns = task.support.len();
        let nq = task.query.len();
        let head = match (&self.classifier, train) {
            (Some(classifier), true) => classifier.clone(),
            _ => {
                let labels: Vec<usize> = task.support.iter().map(|i| i.label).collect();
                self.task_head(&rollout.embedding.narrow(0, 0, ns)?, &labels, task.way)?
            }
        };
        let logits = head.logits(&rollout.embedding.narrow(0, ns, nq)?)?;
        let query_rollout = crate::model::Rollout {
            embedding: rollout.embedding.narrow(0, ns, nq)?,
            log_prob: rollout.log_prob.narrow(0, ns, nq)?,
            step_log_probs: rollout.step_log_probs.iter().map(|t| t.narrow(0, ns, nq)).collect::<Result<_>>()?,
            step_log_policies: rollout.step_log_policies.iter().map(|t| t.narrow(0, ns, nq)).collect::<Result<_>>()?,
            states: rollout.states.iter().map(|t| t.narrow(0, ns, nq)).collect::<Result<_>>()?,
            entropy: rollout.entropy.narrow(0, ns, nq)?,
            paths: rollout.paths[ns..].to_vec(),
            moves: rollout.moves[ns..].to_vec(),
        };
        Ok((logits, query_rollout, head))
    }

    /// The meta-training loss of one task (training mode: batch statistics, sampled moves).
    pub fn task_loss(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        policy: MovePolicy,
        no_revisit: bool,
        weights: LossWeights,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, TaskStats)> {
        let glimpses = self.net.config.glimpses;
        let (logits, rollout, head) = self.forward_task(dataset, task, glimpses, policy, no_revisit, true, rng)?;
        let labels: Vec<u32> = task.query.iter().map(|i| i.label as u32).collect();
        let (lookahead, variance) = if weights.lookahead > 0.0 {
            self.lookahead_term(dataset, task, &rollout, &head, no_revisit, weights)?
        } else {
            (Tensor::zeros((), logits.dtype(), logits.device())?, 0.0)
        };
        let (loss, mut stats) = recognition_loss(&logits, &rollout, &labels, &head, weights)?;
        let loss = (loss + (&lookahead * weights.lookahead)?)?;
        stats.lookahead = lookahead.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        stats.lookahead_variance = variance;
        stats.loss = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        Ok((loss, stats))
    }

    /// The training loss of `optim.objective = "policy-head"`: the look-ahead term alone, on a
    /// deployment-mode rollout (running statistics, nothing updated) with moves by `policy`, the
    /// states detached, so that only the policy head learns. Its stats carry the query accuracy
    /// of the rollout and the policy's entropy; the other terms are 0.
    pub fn policy_head_loss(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        policy: MovePolicy,
        no_revisit: bool,
        weights: LossWeights,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, TaskStats)> {
        let glimpses = self.net.config.glimpses;
        let (logits, rollout, head) = self.forward_task(dataset, task, glimpses, policy, no_revisit, false, rng)?;
        let weights = LossWeights { lookahead_shapes_state: false, ..weights };
        let (loss, variance) = self.lookahead_term(dataset, task, &rollout, &head, no_revisit, weights)?;
        let lookahead = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        let stats = TaskStats {
            loss: lookahead,
            lookahead,
            lookahead_variance: variance,
            entropy: rollout.entropy.mean_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?,
            accuracy: query_accuracy(&logits, task)?,
            ..TaskStats::default()
        };
        Ok((loss, stats))
    }

    /// The look-ahead term of a task's queries (`rollout`, their walks; `head`, the task's) for
    /// `weights.lookahead_objects` of them, averaged over the policy steps, and the mean square
    /// of the teacher's centred scores (see [`TaskStats::lookahead_variance`]). Zero without a
    /// policy step.
    fn lookahead_term(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        rollout: &crate::model::Rollout,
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
        rollout: &crate::model::Rollout,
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
        let head = crate::head::LinearHead { weight: head.weight.detach(), bias: head.bias.detach() };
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
        rollout: &crate::model::Rollout,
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

    /// Query accuracy of one task in deployment mode (running statistics), moves by `policy`,
    /// with the queries' rollout.
    pub fn evaluate_task(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        glimpses: usize,
        policy: MovePolicy,
        no_revisit: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<(f64, crate::model::Rollout)> {
        let (logits, rollout, _) = self.forward_task(dataset, task, glimpses, policy, no_revisit, false, rng)?;
        Ok((query_accuracy(&logits, task)?, rollout))
    }

    /// Every variable by name (model, step sizes, BatchNorm running statistics).
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let data = self.varmap.data().lock().expect("var map lock");
        let mut vars: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }
}

/// Adam (no weight decay) whose moments can be saved and restored, so a resumed run continues
/// exactly; candle-nn's `AdamW` keeps its state private.
pub struct Adam {
    vars: Vec<(String, Var, Tensor, Tensor)>,
    step: usize,
    learning_rate: f64,
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPSILON: f64 = 1e-8;

impl Adam {
    /// Optimises every trainable variable of `learner` (BatchNorm running statistics excluded).
    pub fn new(learner: &Learner, learning_rate: f64) -> Result<Adam> {
        let vars = learner
            .named_vars()
            .into_iter()
            .filter(|(name, _)| !name.ends_with("running_mean") && !name.ends_with("running_var"))
            .map(|(name, var)| {
                let zeros = var.as_tensor().zeros_like()?;
                Ok((name, var, zeros.clone(), zeros))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Adam { vars, step: 0, learning_rate })
    }

    /// One step on the mean of the gradients in `grads` (one store per task of a meta-batch; a
    /// variable missing from a store has a zero gradient there).
    pub fn step(&mut self, grads: &[candle_core::backprop::GradStore]) -> Result<()> {
        self.step += 1;
        let scale_m = 1.0 / (1.0 - BETA1.powi(self.step as i32));
        let scale_v = 1.0 / (1.0 - BETA2.powi(self.step as i32));
        for (_, var, m, v) in &mut self.vars {
            let mut parts = grads.iter().filter_map(|store| store.get(var.as_tensor()));
            let Some(first) = parts.next() else { continue };
            let g = (parts.try_fold(first.clone(), |sum, g| sum + g)? / grads.len() as f64)?;
            *m = ((&*m * BETA1)? + (&g * (1.0 - BETA1))?)?;
            *v = ((&*v * BETA2)? + (g.sqr()? * (1.0 - BETA2))?)?;
            let update = ((&*m * scale_m)? / ((&*v * scale_v)?.sqrt()? + EPSILON)?)?;
            var.set(&(var.as_tensor() - (update * self.learning_rate)?)?)?;
        }
        Ok(())
    }

    /// Moments as tensors named `adam.m.<var>` / `adam.v.<var>`, and the step count.
    pub fn state(&self) -> (HashMap<String, Tensor>, usize) {
        let mut map = HashMap::new();
        for (name, _, m, v) in &self.vars {
            map.insert(format!("adam.m.{name}"), m.clone());
            map.insert(format!("adam.v.{name}"), v.clone());
        }
        (map, self.step)
    }

    /// Restores the moments saved by [`Adam::state`].
    pub fn restore(&mut self, tensors: &HashMap<String, Tensor>, step: usize) -> Result<()> {
        for (name, var, m, v) in &mut self.vars {
            let get = |key: String| {
                tensors.get(&key).cloned().ok_or_else(|| candle_core::Error::Msg(format!("checkpoint lacks `{key}`")))
            };
            *m = get(format!("adam.m.{name}"))?;
            *v = get(format!("adam.v.{name}"))?;
            if m.dims() != var.dims() || v.dims() != var.dims() {
                candle_core::bail!("checkpoint moment of `{name}` has shape {:?}, want {:?}", m.dims(), var.dims());
            }
        }
        self.step = step;
        Ok(())
    }
}

/// Writes the learner's variables (and optimizer state, when given) to a safetensors file,
/// atomically.
pub fn save_checkpoint(learner: &Learner, adam: Option<&Adam>, path: &Path) -> Result<()> {
    save_checkpoint_with(learner, adam, None, path)
}

/// [`save_checkpoint`] with `metadata` in the file's header: what must change in the same atomic
/// write as the weights (a run's progress, say) goes there.
pub fn save_checkpoint_with(
    learner: &Learner,
    adam: Option<&Adam>,
    metadata: Option<HashMap<String, String>>,
    path: &Path,
) -> Result<()> {
    let mut tensors: HashMap<String, Tensor> =
        learner.named_vars().into_iter().map(|(k, v)| (k, v.as_tensor().clone())).collect();
    if let Some(adam) = adam {
        let (state, step) = adam.state();
        tensors.extend(state);
        tensors.insert("adam.step".into(), Tensor::new(&[step as u32], &Device::Cpu)?);
    }
    let bytes = safetensors::serialize(tensors.iter(), metadata)
        .map_err(|e| candle_core::Error::Msg(format!("{}: cannot encode the checkpoint: {e}", path.display())))?;
    write_atomically(path, &bytes).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))?;
    Ok(())
}

/// The header metadata of the checkpoint at `path`, or `None` when there is no such file.
pub fn checkpoint_metadata(path: &Path) -> Result<Option<HashMap<String, String>>> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => candle_core::bail!("{}: cannot read: {e}", path.display()),
    };
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| candle_core::Error::Msg(format!("{}: not a readable checkpoint: {e}", path.display())))?;
    Ok(Some(header.metadata().clone().unwrap_or_default()))
}

/// Loads a checkpoint into `learner` (and `adam`, when given). Every variable must be present
/// with its shape.
pub fn load_checkpoint(learner: &Learner, adam: Option<&mut Adam>, path: &Path) -> Result<()> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| candle_core::Error::Msg(format!("{}: not a readable checkpoint: {e}", path.display())))?;
    for (name, var) in learner.named_vars() {
        let t = tensors
            .get(&name)
            .ok_or_else(|| candle_core::Error::Msg(format!("{}: lacks tensor `{name}`", path.display())))?;
        if t.dims() != var.dims() {
            candle_core::bail!("{}: tensor `{name}` has shape {:?}, want {:?}", path.display(), t.dims(), var.dims());
        }
        var.set(t)?;
    }
    if let Some(adam) = adam {
        let step = tensors
            .get("adam.step")
            .ok_or_else(|| candle_core::Error::Msg(format!("{}: lacks the optimizer state", path.display())))?
            .to_vec1::<u32>()?[0] as usize;
        adam.restore(&tensors, step)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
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
