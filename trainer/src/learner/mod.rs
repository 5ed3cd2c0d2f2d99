//! Meta-learning MetaView: the network, its per-task adaptation (the deployable variant's head
//! steps, the paper's all-parameter step, or the many-shot baseline's fine-tuned layer), the
//! per-task loss, evaluation, checkpoints and the optimizer.
//!
//! Per-task loss on the query set after adapting on the support set:
//! `CE + lambda1 * REINFORCE + lambda2 * (-entropy)`. REINFORCE rewards 1 for a correct final
//! prediction; its baseline is the leave-one-out mean reward of the task's other queries, which
//! removes the task's difficulty from the signal without a learned critic.
//!
//! - [`loss`]: the loss weights, the reward, the per-object recognition loss and the task figures.
//! - [`teacher`]: the look-ahead teacher (its move scores and the term that fits the policy to them).
//! - [`optimiser`]: Adam with savable moments.
//! - [`checkpoint`]: saving and loading the learner's variables, the optimizer and header metadata.
//!
//! Everything public in them is re-exported here.

use std::collections::HashMap;

use candle_core::{DType, Device, Result, Tensor, Var, D};
use candle_nn::{Init, VarBuilder, VarMap};
use metaview_core::{GridSpec, MoveSet, Pose};
use metaview_runtime::data::dataset::ViewGridDataset;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::head::adapt;
use crate::network::{MetaViewNet, ModelConfig};
use metaview_core::selection::{MovePolicy, WalkSettings};
use metaview_runtime::data::episode::{Episode, TaskItem};

pub mod checkpoint;
pub mod loss;
pub mod optimiser;
pub mod teacher;

pub use checkpoint::*;
pub use loss::*;
pub use optimiser::*;
pub use teacher::*;

/// The fraction of `task`'s queries whose logits (`[Q, N]`, in query order) rank the true label
/// first.
pub fn query_accuracy(logits: &Tensor, task: &Episode) -> Result<f64> {
    let predicted: Vec<u32> = logits.argmax(D::Minus1)?.to_vec1()?;
    let correct = predicted.iter().zip(&task.query).filter(|(&p, i)| p as usize == i.label).count();
    Ok(correct as f64 / task.query.len() as f64)
}

/// `net`'s rollout of task items, each from its start pose (one batch per glimpse).
fn look_at(
    net: &MetaViewNet,
    dataset: &ViewGridDataset,
    items: &[&TaskItem],
    walk: &WalkSettings,
    train: bool,
    rng: &mut ChaCha8Rng,
) -> Result<crate::network::Rollout> {
    let objects: Vec<usize> = items.iter().map(|i| i.object).collect();
    let starts: Vec<Pose> = items.iter().map(|i| i.start).collect();
    net.rollout(dataset, &objects, &starts, walk, train, rng)
}

/// `items` again, each from a start pose drawn uniformly among the grid's other views.
pub fn second_starts(items: &[TaskItem], grid: &GridSpec, rng: &mut ChaCha8Rng) -> Vec<TaskItem> {
    let views = grid.view_count();
    items
        .iter()
        .map(|item| {
            let first = grid.view_index(item.start);
            let k = rng.random_range(0..views - 1);
            let index = if k >= first { k + 1 } else { k };
            TaskItem { start: grid.pose_at(index).expect("index below view_count"), ..*item }
        })
        .collect()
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
    /// All-parameter variant: treat the inner gradient as a constant (first-order MAML), or
    /// (`false`) differentiate through it (MAML proper: the outer gradient carries the inner
    /// step's Hessian-vector term). Second order runs the support pass on plain-op kernels
    /// ([`crate::network::Ops::Plain`]) and keeps candle's gradient graphs
    /// ([`keep_gradient_graphs`]); it takes about 3x the first-order step's time and 18x its
    /// memory (docs/BENCHMARKS.md).
    pub first_order: bool,
    /// All-parameter variant: meta-learn one inner rate per weight tensor (`maml_rates.<name>`,
    /// each starting at `inner_rate`; the layer-wise rates of MAML++), instead of one fixed rate.
    pub learn_inner_rates: bool,
    /// The deployable head's input: `state` (the recurrent state itself; the paper) or
    /// `normalised` (the state scaled to a meta-learned length, `adapt.embedding_scale`: a
    /// normalised prototype head, i.e. scaled cosine similarity to the class directions).
    pub embedding: EmbeddingKind,
    /// Normalised head: the initial length of every embedding (its square is the logits'
    /// initial temperature on the cosine similarity, up to a factor 2).
    pub initial_embedding_scale: f64,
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
            learn_inner_rates: false,
            embedding: EmbeddingKind::State,
            initial_embedding_scale: 3.0,
            fine_tune_iterations: 50,
            fine_tune_rate: 0.1,
        }
    }
}

impl AdaptationConfig {
    /// Whether training differentiates through an inner step (the all-parameter variant, not
    /// first-order).
    pub fn second_order(&self) -> bool {
        self.variant == Variant::AllParameters && !self.first_order
    }
}

/// What the deployable head sees of a state ([`crate::head::HeadInput`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EmbeddingKind {
    State,
    Normalised,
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
    /// The inner rate of every weight without a learned one.
    pub rate: f64,
    /// Whether training treats the inner gradient as a constant (first-order MAML) or
    /// differentiates through it ([`AdaptationConfig::first_order`]). Evaluation needs no outer
    /// gradient and always steps first-order: the adapted weights are the same.
    pub first_order: bool,
    /// The meta-learned rates (`adaptation.learn_inner_rates`): per adapted tensor (by id), its
    /// scalar rate `maml_rates.<name>`, `[]`. Empty: every tensor steps at `rate`.
    pub rates: HashMap<candle_core::TensorId, Tensor>,
    /// The support loss of the inner step (the same per-object loss as the outer one).
    pub weights: LossWeights,
}

/// Makes candle keep the graph of every gradient it computes from now on, in threads that have
/// not yet run a backward pass, so that a gradient can be differentiated again (second-order
/// MAML). candle reads the switch, the environment variable `CANDLE_GRAD_DO_NOT_DETACH`, once
/// per thread, at its first backward pass. Gradients keep their values; a gradient then holds
/// its graph, and the forward graph under it, alive for as long as it lives. Call it before
/// starting other threads (it sets an environment variable).
pub fn keep_gradient_graphs() {
    std::env::set_var("CANDLE_GRAD_DO_NOT_DETACH", "1");
}

thread_local! {
    static GRADIENT_GRAPHS_KEPT: std::cell::OnceCell<bool> = const { std::cell::OnceCell::new() };
}

/// Whether candle keeps gradient graphs on this thread ([`keep_gradient_graphs`]): the second
/// derivative of `(x^2)^2` at 1 is 12. (Without the switch candle detaches the gradient of
/// every inner node, while the local derivatives still depend on the forward values: the
/// gradient is then differentiable, but along part of the chain only, and gives 4.) Probed once
/// per thread, so call it only after the switch could have been set.
pub fn gradient_graphs_kept() -> Result<bool> {
    let probe = || -> Result<bool> {
        let x = Var::new(1f64, &Device::Cpu)?;
        let grads = x.as_tensor().sqr()?.sqr()?.backward()?;
        let Some(g) = grads.get(x.as_tensor()) else { return Ok(false) };
        let second = g.backward()?.get(x.as_tensor()).map(|h| h.to_scalar::<f64>()).transpose()?;
        Ok(second == Some(12.0))
    };
    GRADIENT_GRAPHS_KEPT.with(|kept| match kept.get() {
        Some(&k) => Ok(k),
        None => {
            let k = probe()?;
            Ok(*kept.get_or_init(|| k))
        }
    })
}

/// How a task's head is made from its support embeddings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum HeadRule {
    /// Prototypes, then the meta-learned closed-form steps ([`crate::head::adapt`]).
    MetaLearned,
    /// A fresh layer fine-tuned on the support ([`crate::head::fine_tuned_head`]).
    FineTuned { iterations: usize, rate: f64 },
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
    /// What the deployable head sees of a state (`adaptation.embedding`; a normalised head's
    /// scale is the variable `adapt.embedding_scale`, `[1]`).
    pub head_input: crate::head::HeadInput,
    /// How evaluation makes a task's head.
    pub head_rule: HeadRule,
    /// The many-shot classifier over all training labels (`classifier.{weight,bias}`), when
    /// trained so: [`Learner::task_loss`] then classifies every object of the task with it.
    pub classifier: Option<crate::head::LinearHead>,
    /// The paper's all-parameter variant, when set: every task adapts all weights.
    pub all_parameters: Option<AllParameterStep>,
    /// The many-shot teacher of self-distillation (`optim.teacher`, with its classifier), when
    /// set and `loss.distill > 0`: its logits along the student's paths are the term's target.
    pub teacher: Option<std::sync::Arc<Learner>>,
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
        let head_input = match adaptation.embedding {
            EmbeddingKind::State => crate::head::HeadInput::State,
            EmbeddingKind::Normalised => crate::head::HeadInput::Normalised(vb.get_with_hints(
                1,
                "adapt.embedding_scale",
                Init::Const(adaptation.initial_embedding_scale),
            )?),
        };
        let learner = Learner {
            varmap,
            net,
            step_sizes,
            head_input,
            head_rule: HeadRule::MetaLearned,
            support_policy: None,
            classifier: None,
            all_parameters: None,
            teacher: None,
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
        self.classifier = Some(crate::head::LinearHead::on_states(weight, bias));
        Ok(())
    }

    /// Switches to the paper's all-parameter variant for `way`-way tasks: adds the N-way head
    /// (zero weights) named `maml_head.weight` `[way, H]` and `maml_head.bias` `[way]`.
    /// With `learn_rates`, also adds a scalar rate `maml_rates.<name>` (initially `rate`) for every
    /// weight and bias the step adapts (the network's and the head's).
    pub fn use_all_parameter_step(
        &mut self,
        way: usize,
        adaptation: &AdaptationConfig,
        weights: LossWeights,
    ) -> Result<()> {
        let (rate, learn_rates, first_order) =
            (adaptation.inner_rate, adaptation.learn_inner_rates, adaptation.first_order);
        let vb = VarBuilder::from_varmap(&self.varmap, self.net.dtype, &Device::Cpu);
        let head_vb = vb.pp("maml_head");
        let weight = head_vb.get_with_hints((way, self.net.config.hidden), "weight", Init::Const(0.0))?;
        let bias = head_vb.get_with_hints(way, "bias", Init::Const(0.0))?;
        let head = crate::head::LinearHead::on_states(weight, bias);
        let mut rates = HashMap::new();
        if learn_rates {
            let adapted = self.named_vars().into_iter().filter(|(name, _)| {
                !name.contains("running_") && !name.starts_with("adapt.") && !name.starts_with("classifier.")
            });
            for (name, var) in adapted.collect::<Vec<_>>() {
                let rate = vb.get_with_hints((), &format!("maml_rates.{name}"), Init::Const(rate))?;
                rates.insert(var.as_tensor().id(), rate);
            }
        }
        self.all_parameters = Some(AllParameterStep { head, rate, first_order, rates, weights });
        Ok(())
    }

    /// The paper's inner step on a task's support: `net` (the learner's network, or a copy of it
    /// with private running statistics) and the N-way head after one gradient step of the
    /// support's per-object loss on every weight. Moves come from `policy`; `batch_statistics`
    /// runs BatchNorm on the support batch's statistics (and records them in `net`'s running
    /// ones), as the variant trains and is evaluated ([`Learner::forward_task`]); otherwise the
    /// running statistics are used. With `second_order`, the support pass runs on plain-op
    /// kernels and the step's gradient stays a differentiable function of the weights (needs
    /// [`keep_gradient_graphs`] before this thread's first backward; an error otherwise);
    /// without, it is a constant (first-order MAML).
    #[allow(clippy::too_many_arguments)]
    pub fn all_parameter_step(
        &self,
        net: &MetaViewNet,
        step: &AllParameterStep,
        dataset: &ViewGridDataset,
        task: &Episode,
        walk: &WalkSettings,
        batch_statistics: bool,
        second_order: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<(MetaViewNet, crate::head::LinearHead)> {
        if second_order && !gradient_graphs_kept()? {
            candle_core::bail!(
                "second-order MAML (adaptation.first_order = false) needs candle's gradient graphs: \
                 call keep_gradient_graphs() before this thread's first backward pass"
            );
        }
        let support: Vec<&TaskItem> = task.support.iter().collect();
        let ops = if second_order { crate::network::Ops::Plain } else { net.ops };
        let rollout = look_at(&net.with_ops(ops), dataset, &support, walk, batch_statistics, rng)?;
        let labels: Vec<u32> = task.support.iter().map(|i| i.label as u32).collect();
        let logits = step.head.logits(&rollout.embedding)?;
        let (loss, _) = recognition_loss(&logits, &rollout, &labels, &step.head, step.weights)?;
        let grads = loss.backward()?;
        let gradient = |g: &Tensor| if second_order { g.clone() } else { g.detach() };
        let mut adapt = |w: &Tensor| -> Result<Tensor> {
            match (grads.get(w), step.rates.get(&w.id())) {
                (Some(g), Some(rate)) => w - gradient(g).broadcast_mul(rate)?,
                (Some(g), None) => w - (gradient(g) * step.rate)?,
                (None, _) => Ok(w.clone()),
            }
        };
        let head = crate::head::LinearHead::on_states(adapt(&step.head.weight)?, adapt(&step.head.bias)?);
        Ok((net.map_weights(&mut adapt)?, head))
    }

    /// The head of a task from its support embeddings `[n, H]`, by [`Learner::head_rule`].
    pub fn task_head(&self, support: &Tensor, labels: &[usize], way: usize) -> Result<crate::head::LinearHead> {
        match self.head_rule {
            HeadRule::MetaLearned => adapt(support, labels, way, &self.step_sizes, &self.head_input),
            HeadRule::FineTuned { iterations, rate } => {
                crate::head::fine_tuned_head(support, labels, way, iterations, rate)
            }
        }
    }

    /// Looks at a task's support and query objects (one batch per glimpse) and returns the
    /// rollout of all of them, support first.
    pub fn look_at_task(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        walk: &WalkSettings,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<crate::network::Rollout> {
        let items: Vec<&TaskItem> = task.support.iter().chain(&task.query).collect();
        look_at(&self.net, dataset, &items, walk, train, rng)
    }

    /// Looks at a task's support and query objects (one batch per glimpse), makes the head from
    /// the support and returns the query logits `[Q, N]`, the rollout of the queries and the head.
    /// With the many-shot classifier, the task has no support and its queries are classified by
    /// the classifier.
    pub fn forward_task(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        walk: &WalkSettings,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, crate::network::Rollout, crate::head::LinearHead)> {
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
            let second_order = train && !step.first_order;
            let (adapted, head) = self.all_parameter_step(net, step, dataset, task, walk, true, second_order, rng)?;
            let query: Vec<&TaskItem> = task.query.iter().collect();
            let rollout = look_at(&adapted, dataset, &query, walk, true, rng)?;
            return Ok((head.logits(&rollout.embedding)?, rollout, head));
        }
        if let Some(support_policy) = self.support_policy.filter(|&p| p != walk.policy && !train) {
            let support: Vec<&TaskItem> = task.support.iter().collect();
            let query: Vec<&TaskItem> = task.query.iter().collect();
            let support =
                look_at(&self.net, dataset, &support, &WalkSettings { policy: support_policy, ..*walk }, train, rng)?;
            let rollout = look_at(&self.net, dataset, &query, walk, train, rng)?;
            let labels: Vec<usize> = task.support.iter().map(|i| i.label).collect();
            let head = self.task_head(&support.embedding, &labels, task.way)?;
            return Ok((head.logits(&rollout.embedding)?, rollout, head));
        }
        let rollout = self.look_at_task(dataset, task, walk, train, rng)?;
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
        let query_rollout = rollout.narrow(ns, nq)?;
        Ok((logits, query_rollout, head))
    }

    /// The meta-training loss of one task (training mode: batch statistics, sampled moves), with
    /// the unknown-object term on `unknown` (objects of no label of `task`, see
    /// [`LossWeights::unknown`]; empty: none). The unknown objects are walked with the queries,
    /// one batch, but take no part in the other terms or the stats' accuracy.
    pub fn task_loss(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        unknown: &[TaskItem],
        walk: &WalkSettings,
        weights: LossWeights,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, TaskStats)> {
        let nq = task.query.len();
        let (logits, rollout, head, unknown_term) = if unknown.is_empty() {
            let (logits, rollout, head) = self.forward_task(dataset, task, walk, true, rng)?;
            (logits, rollout, head, None)
        } else {
            let seen = Episode { query: task.query.iter().chain(unknown).copied().collect(), ..task.clone() };
            let (logits, rollout, head) = self.forward_task(dataset, &seen, walk, true, rng)?;
            let term = unknown_loss(&logits.narrow(0, nq, unknown.len())?)?;
            (logits.narrow(0, 0, nq)?, rollout.narrow(0, nq)?, head, Some(term))
        };
        let labels: Vec<u32> = task.query.iter().map(|i| i.label as u32).collect();
        let (lookahead, variance) = if weights.lookahead > 0.0 {
            self.lookahead_term(dataset, task, &rollout, &head, walk.no_revisit, weights)?
        } else {
            (Tensor::zeros((), logits.dtype(), logits.device())?, 0.0)
        };
        let (loss, mut stats) = recognition_loss(&logits, &rollout, &labels, &head, weights)?;
        let mut loss = (loss + (&lookahead * weights.lookahead)?)?;
        if let Some(term) = unknown_term {
            loss = (loss + (&term * weights.unknown)?)?;
            stats.unknown = term.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        }
        if let (Some(teacher), true) = (&self.teacher, weights.distill > 0.0) {
            let classifier = teacher.classifier.as_ref().ok_or_else(|| {
                candle_core::Error::Msg("the teacher of self-distillation has no many-shot classifier".into())
            })?;
            let objects: Vec<usize> = task.query.iter().map(|i| i.object).collect();
            let states = teacher.net.follow(dataset, &objects, &rollout.paths, &rollout.moves, false)?;
            let term = distillation_loss(&logits, &classifier.logits(&states)?.detach(), weights.distill_temperature)?;
            loss = (loss + (&term * weights.distill)?)?;
        }
        if weights.contrastive > 0.0 {
            let (term, _) = self.second_walk_term(
                dataset,
                &task.query,
                &rollout.embedding,
                walk,
                weights.contrastive_temperature,
                rng,
            )?;
            loss = (loss + (&term * weights.contrastive)?)?;
        }
        stats.lookahead = lookahead.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        stats.lookahead_variance = variance;
        stats.loss = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        Ok((loss, stats))
    }

    /// The pretraining loss of `optim.objective = "contrastive"`: every object of `task` (support
    /// and queries alike, their labels unused) walked twice in training mode, from its start pose
    /// and from [`second_starts`], and the [`multi_view_contrastive`] term of the two final states.
    /// The stats' loss is the term, their accuracy the fraction of walks whose nearest other walk
    /// is of their own object.
    pub fn contrastive_loss(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        walk: &WalkSettings,
        temperature: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, TaskStats)> {
        let items: Vec<TaskItem> = task.support.iter().chain(&task.query).copied().collect();
        let first = look_at(&self.net, dataset, &items.iter().collect::<Vec<_>>(), walk, true, rng)?;
        let (loss, accuracy) = self.second_walk_term(dataset, &items, &first.embedding, walk, temperature, rng)?;
        let stats =
            TaskStats { loss: loss.to_dtype(DType::F64)?.to_scalar::<f64>()?, accuracy, ..TaskStats::default() };
        Ok((loss, stats))
    }

    /// The [`multi_view_contrastive`] term of `items`, whose first walks ended in `first`
    /// (`[M, H]`), against a second walk of each from another start pose.
    fn second_walk_term(
        &self,
        dataset: &ViewGridDataset,
        items: &[TaskItem],
        first: &Tensor,
        walk: &WalkSettings,
        temperature: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, f64)> {
        let again = second_starts(items, &self.net.grid, rng);
        let second = look_at(&self.net, dataset, &again.iter().collect::<Vec<_>>(), walk, true, rng)?;
        multi_view_contrastive(first, &second.embedding, temperature)
    }

    /// The training loss of `optim.objective = "policy-head"`: the look-ahead term alone, on a
    /// deployment-mode rollout (running statistics, nothing updated) with moves by `policy`, the
    /// states detached, so that only the policy head learns. Its stats carry the query accuracy
    /// of the rollout and the policy's entropy; the other terms are 0.
    pub fn policy_head_loss(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        walk: &WalkSettings,
        weights: LossWeights,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, TaskStats)> {
        let (logits, rollout, head) = self.forward_task(dataset, task, walk, false, rng)?;
        let weights = LossWeights { lookahead_shapes_state: false, ..weights };
        let (loss, variance) = self.lookahead_term(dataset, task, &rollout, &head, walk.no_revisit, weights)?;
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

    /// Query accuracy of one task in deployment mode (running statistics; the all-parameter
    /// variant on batch statistics, as it trains: [`Learner::forward_task`]), moves by `policy`,
    /// with the queries' rollout.
    pub fn evaluate_task(
        &self,
        dataset: &ViewGridDataset,
        task: &Episode,
        walk: &WalkSettings,
        rng: &mut ChaCha8Rng,
    ) -> Result<(f64, crate::network::Rollout)> {
        let (logits, rollout, _) = self.forward_task(dataset, task, walk, false, rng)?;
        Ok((query_accuracy(&logits, task)?, rollout))
    }

    /// Every variable by name (model, step sizes, BatchNorm running statistics).
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let data = self.varmap.data().lock().expect("var map lock");
        let mut vars: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    /// The name of the first variable (in name order) with a NaN or infinite value, if any: a
    /// value `x` is finite exactly when `x - x` is 0, and the sum of those is 0 exactly when
    /// every one is.
    #[allow(clippy::eq_op, reason = "x - x is the finiteness test itself")]
    pub fn first_non_finite_var(&self) -> Result<Option<String>> {
        for (name, var) in self.named_vars() {
            let t = var.as_tensor();
            let zero = (t - t)?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            if zero != 0.0 {
                return Ok(Some(name));
            }
        }
        Ok(None)
    }
}
/// A learner of 2 filters, 1 block and a 4-wide core on the paper's grid (seed 0), for unit
/// tests of what holds its variables.
#[cfg(test)]
pub(crate) fn tiny_learner() -> Learner {
    let model = crate::network::ModelConfig {
        filters: 2,
        blocks: 1,
        hidden: 4,
        move_embedding: 2,
        fusion: 4,
        glimpses: 2,
        ..Default::default()
    };
    let grid = metaview_core::GridSpec::PAPER;
    let moves = metaview_core::MoveSet::for_grid(&grid);
    Learner::new(model, Default::default(), grid, moves, 4, 0).unwrap()
}
