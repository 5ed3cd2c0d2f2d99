//! The MetaView network (the paper's pipeline) on candle.
//!
//! Per glimpse `t`: an encoder of `model.blocks` blocks (the paper's Conv4: 4 x
//! Conv3x3-BatchNorm-ReLU-MaxPool2) turns the view `[B, 1, S, S]` into features
//! `[B, F * (S/2^blocks)^2]`; the previous move's one-hot `[B, M]` goes
//! through a linear embedding `[B, E]`; both are concatenated and fused by a linear layer + ReLU
//! into `[B, U]`; a GRU cell updates the state `[B, H]`. Before the last glimpse a linear policy
//! head gives move logits `[B, M]`. The final state is the object's embedding, classified by a
//! head made per task (see [`crate::head`]).
//!
//! Tensor names (`vb.pp(..)`), shared by checkpoints and exported models:
//! `encoder.{i}.conv.{weight,bias}`, `encoder.{i}.bn.{weight,bias,running_mean,running_var}` for
//! every block `i` (and `encoder.{i}.conv2.*`, `encoder.{i}.bn2.*` for the second convolution of a
//! [`EncoderForm::Residual`] block),
//! `move_embedding.{weight,bias}`, `fusion.{weight,bias}`, `gru.input.{weight,bias}`,
//! `gru.hidden.{weight,bias}`, `policy.{weight,bias}`.

use candle_core::{DType, Device, Module, Result, Tensor, Var, D};
use candle_nn::{Conv2d, Init, Linear, VarBuilder};
use metaview_core::selection::{argmax_allowed, choose_move, unseen_rule, MoveDraw, MovePolicy, WalkSettings};
use metaview_core::{GridSpec, Move, MoveSet, Pose, ViewSet};
use metaview_runtime::data::dataset::ViewGridDataset;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use crate::training_ops::{conv3x3, conv_block_train, max_pool2x2, plain};

/// Which kernels the encoder runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Ops {
    /// The fused custom ops of [`crate::training_ops`] (fast; their gradients are constants of the
    /// graph).
    #[default]
    Fused,
    /// The same layers in plain candle ops ([`crate::training_ops::plain`]), whose gradients candle
    /// can differentiate again (second-order MAML's inner step).
    Plain,
}

fn is_conv4(blocks: &usize) -> bool {
    *blocks == 4
}

fn is_plain_form(form: &EncoderForm) -> bool {
    *form == EncoderForm::Conv
}

/// How each encoder block is made.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EncoderForm {
    /// One Conv3x3-BatchNorm-ReLU-MaxPool2 (the paper's Conv4).
    #[default]
    Conv,
    /// Two convolutions with a skip (the capacity screen's row F):
    /// `a = BN(conv(x))`, `y = MaxPool2(ReLU(a + BN2(conv2(ReLU(a)))))`. The skip carries the first
    /// convolution's normalised output around the second, so every block's skip is an identity
    /// of F channels (the first block's 1 -> F channels would otherwise need a 1x1 projection).
    Residual,
}

/// Sizes of the network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Filters of every encoder convolution (the paper: 32; 64 optional).
    pub filters: usize,
    /// Encoder blocks B, each Conv3x3-BatchNorm-ReLU-MaxPool2 (the paper's Conv4: 4; 1 to 8, the
    /// native engine's limit). The view side must be a multiple of 2^B. Left out of a written
    /// config at 4, so that the configs of Conv4 runs stay as they were.
    #[serde(skip_serializing_if = "is_conv4")]
    pub blocks: usize,
    /// The form of every block ([`EncoderForm`]); left out of a written config when plain, so
    /// that the configs of earlier runs stay as they were.
    #[serde(skip_serializing_if = "is_plain_form")]
    pub form: EncoderForm,
    /// GRU state size H.
    pub hidden: usize,
    /// Move embedding size E.
    pub move_embedding: usize,
    /// Fused input size U of the GRU.
    pub fusion: usize,
    /// Glimpses T per object (at least 1).
    pub glimpses: usize,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            filters: 32,
            blocks: 4,
            form: EncoderForm::Conv,
            hidden: 256,
            move_embedding: 64,
            fusion: 256,
            glimpses: 3,
        }
    }
}

/// Batch normalisation per channel of channel-major `[C, B, H, W]` activations, with running
/// statistics (momentum 0.1, unbiased variance, as PyTorch and candle-nn keep them) for
/// deployment.
#[derive(Debug, Clone)]
pub struct BatchNorm2d {
    pub weight: Tensor,
    pub bias: Tensor,
    pub running_mean: Var,
    pub running_var: Var,
    pub eps: f64,
    pub momentum: f64,
    /// Running-statistics updates made through this copy since [`BatchNorm2d::with_private_statistics`].
    updates: Arc<AtomicUsize>,
}

impl BatchNorm2d {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<BatchNorm2d> {
        Ok(BatchNorm2d {
            weight: vb.get_with_hints(channels, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(channels, "bias", Init::Const(0.0))?,
            running_mean: Var::from_tensor(&vb.get_with_hints(channels, "running_mean", Init::Const(0.0))?)?,
            running_var: Var::from_tensor(&vb.get_with_hints(channels, "running_var", Init::Const(1.0))?)?,
            eps: 1e-5,
            momentum: 0.1,
            updates: Arc::default(),
        })
    }

    /// A copy with the same weights whose running statistics are its own (starting from these),
    /// for one task of a meta-batch; see [`BatchNorm2d::absorb_statistics`].
    pub fn with_private_statistics(&self) -> Result<BatchNorm2d> {
        Ok(BatchNorm2d {
            running_mean: Var::from_tensor(&self.running_mean.as_detached_tensor().copy()?)?,
            running_var: Var::from_tensor(&self.running_var.as_detached_tensor().copy()?)?,
            updates: Arc::default(),
            ..self.clone()
        })
    }

    /// Replays, in order, the running-statistics updates that `copies` (made from these
    /// statistics) recorded, as if all had been made here one after another: with `s0` these
    /// statistics and `k` a copy's update count, each copy's `s` folds in as
    /// `s + (1 - momentum)^k (current - s0)`.
    pub fn absorb_statistics<'a>(&self, copies: impl IntoIterator<Item = &'a BatchNorm2d>) -> Result<()> {
        let start = (self.running_mean.as_detached_tensor(), self.running_var.as_detached_tensor());
        let (mut mean, mut var) = start.clone();
        for copy in copies {
            let decay = (1.0 - self.momentum).powi(copy.updates.load(Ordering::Relaxed) as i32);
            mean = (copy.running_mean.as_detached_tensor() + ((mean - &start.0)? * decay)?)?;
            var = (copy.running_var.as_detached_tensor() + ((var - &start.1)? * decay)?)?;
        }
        self.running_mean.set(&mean)?;
        self.running_var.set(&var)
    }

    /// Folds one training batch's `[C]` mean and biased variance over `n` values per channel
    /// into the running statistics.
    pub fn record_batch_statistics(&self, mean: &Tensor, var: &Tensor, n: usize) -> Result<()> {
        let n = n as f64;
        let unbiased = (var * (n / (n - 1.0).max(1.0)))?;
        let m = self.momentum;
        self.running_mean.set(&((self.running_mean.as_detached_tensor() * (1.0 - m))? + (mean * m)?)?)?;
        self.running_var.set(&((self.running_var.as_detached_tensor() * (1.0 - m))? + (unbiased * m)?)?)?;
        self.updates.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    /// Deployment mode on channel-major `z [C, B, H, W]`: the running statistics' affine map.
    pub fn forward_running(&self, z: &Tensor) -> Result<Tensor> {
        let shape = (self.weight.elem_count(), 1, 1, 1);
        let scale = (self.running_var.as_detached_tensor() + self.eps)?.sqrt()?.recip()?.mul(&self.weight)?;
        let shift = (&self.bias - (self.running_mean.as_detached_tensor() * &scale)?)?;
        z.broadcast_mul(&scale.reshape(shape)?)?.broadcast_add(&shift.reshape(shape)?)
    }
}

/// One encoder block: Conv3x3-BatchNorm-ReLU-MaxPool2, or with `second` the two convolutions of
/// [`EncoderForm::Residual`].
#[derive(Debug, Clone)]
pub struct ConvBlock {
    pub conv: Conv2d,
    pub bn: BatchNorm2d,
    /// The second convolution and batch norm of a residual block.
    pub second: Option<SecondConv>,
}

/// A residual block's second Conv3x3-BatchNorm (`conv2`, `bn2`).
#[derive(Debug, Clone)]
pub struct SecondConv {
    pub conv: Conv2d,
    pub bn: BatchNorm2d,
}

fn conv_bias(conv: &Conv2d) -> Result<&Tensor> {
    conv.bias().ok_or_else(|| candle_core::Error::Msg("encoder convolution without bias".into()))
}

impl ConvBlock {
    pub fn new(in_channels: usize, out_channels: usize, form: EncoderForm, vb: VarBuilder) -> Result<ConvBlock> {
        let cfg = candle_nn::Conv2dConfig { padding: 1, ..Default::default() };
        let conv = candle_nn::conv2d(in_channels, out_channels, 3, cfg, vb.pp("conv"))?;
        let bn = BatchNorm2d::new(out_channels, vb.pp("bn"))?;
        let second = match form {
            EncoderForm::Conv => None,
            EncoderForm::Residual => Some(SecondConv {
                conv: candle_nn::conv2d(out_channels, out_channels, 3, cfg, vb.pp("conv2"))?,
                bn: BatchNorm2d::new(out_channels, vb.pp("bn2"))?,
            }),
        };
        Ok(ConvBlock { conv, bn, second })
    }

    /// Channel-major `[C_in, B, S, S]` to `[C_out, B, S/2, S/2]`; `train` uses batch statistics
    /// and updates the running ones, otherwise the running statistics are used (as the runtime
    /// does), by the kernels of `ops`.
    pub fn forward(&self, x: &Tensor, train: bool, ops: Ops) -> Result<Tensor> {
        if let Some(second) = &self.second {
            return self.forward_residual(second, x, train, ops);
        }
        let bias = conv_bias(&self.conv)?;
        let (w, bn) = (self.conv.weight(), &self.bn);
        match (train, ops) {
            (true, _) => {
                let (y, mean, var) = match ops {
                    Ops::Fused => conv_block_train(x, w, bias, &bn.weight, &bn.bias, bn.eps)?,
                    Ops::Plain => plain::conv_block_train(x, w, bias, &bn.weight, &bn.bias, bn.eps)?,
                };
                // Statistics over (B, H, W) of the pre-pooling activations: 4 per pooled value.
                bn.record_batch_statistics(&mean, &var, 4 * y.elem_count() / y.dim(0)?)?;
                Ok(y)
            }
            (false, Ops::Fused) => max_pool2x2(&bn.forward_running(&conv3x3(x, w, bias)?)?.relu()?),
            (false, Ops::Plain) => plain::max_pool2x2(&bn.forward_running(&plain::conv3x3(x, w, bias)?)?.relu()?),
        }
    }

    /// [`EncoderForm::Residual`]: the convolutions by the kernels of `ops` (the fused
    /// convolution's backward is two GEMMs and a fold), batch norm and the skip in candle ops.
    fn forward_residual(&self, second: &SecondConv, x: &Tensor, train: bool, ops: Ops) -> Result<Tensor> {
        let conv = |x: &Tensor, c: &Conv2d| match ops {
            Ops::Fused => conv3x3(x, c.weight(), conv_bias(c)?),
            Ops::Plain => plain::conv3x3(x, c.weight(), conv_bias(c)?),
        };
        let norm = |z: &Tensor, bn: &BatchNorm2d| {
            if !train {
                return bn.forward_running(z);
            }
            let (y, mean, var) = plain::batch_norm_train(z, &bn.weight, &bn.bias, bn.eps)?;
            bn.record_batch_statistics(&mean, &var, y.elem_count() / y.dim(0)?)?;
            Ok(y)
        };
        let a = norm(&conv(x, &self.conv)?, &self.bn)?;
        let skipped = (&a + norm(&conv(&a.relu()?, &second.conv)?, &second.bn)?)?.relu()?;
        match ops {
            Ops::Fused => max_pool2x2(&skipped),
            Ops::Plain => plain::max_pool2x2(&skipped),
        }
    }

    /// Both batch norms of the block, the second's if residual.
    fn batch_norms(&self) -> impl Iterator<Item = &BatchNorm2d> {
        core::iter::once(&self.bn).chain(self.second.as_ref().map(|s| &s.bn))
    }
}

/// A GRU cell in plain ops (PyTorch's gate order r, z, n).
#[derive(Debug, Clone)]
pub struct GruCell {
    pub input: Linear,
    pub hidden: Linear,
    size: usize,
}

impl GruCell {
    pub fn new(input: usize, size: usize, vb: VarBuilder) -> Result<GruCell> {
        Ok(GruCell {
            input: candle_nn::linear(input, 3 * size, vb.pp("input"))?,
            hidden: candle_nn::linear(size, 3 * size, vb.pp("hidden"))?,
            size,
        })
    }

    /// `x [B, U]`, `h [B, H]` to the new state `[B, H]`.
    pub fn step(&self, x: &Tensor, h: &Tensor) -> Result<Tensor> {
        let gi = self.input.forward(x)?;
        let gh = self.hidden.forward(h)?;
        let n = self.size;
        let r = candle_nn::ops::sigmoid(&(gi.narrow(1, 0, n)? + gh.narrow(1, 0, n)?)?)?;
        let z = candle_nn::ops::sigmoid(&(gi.narrow(1, n, n)? + gh.narrow(1, n, n)?)?)?;
        let candidate = (gi.narrow(1, 2 * n, n)? + (r * gh.narrow(1, 2 * n, n)?)?)?.tanh()?;
        // h' = (1 - z) * n + z * h = n + z * (h - n)
        &candidate + (z * (h - &candidate)?)?
    }
}

/// What one pass over a batch of objects produced.
#[derive(Debug)]
pub struct Rollout {
    /// Final states, `[B, H]`: the objects' embeddings.
    pub embedding: Tensor,
    /// Sum over steps of the log-probability of the chosen moves, `[B]` (zeros when no move
    /// came from the policy head).
    pub log_prob: Tensor,
    /// Mean over steps of the policy's entropy, `[B]`.
    pub entropy: Tensor,
    /// Per policy step, the log-probability of the chosen move, `[B]` each (empty when no move
    /// came from the policy head).
    pub step_log_probs: Vec<Tensor>,
    /// Per policy step, the log-probabilities of every move, `[B, M]` each (revisiting moves at
    /// about -1e9 when masked).
    pub step_log_policies: Vec<Tensor>,
    /// The state after each glimpse, `[B, H]` each (the last is `embedding`).
    pub states: Vec<Tensor>,
    /// The poses seen, per object, in order.
    pub paths: Vec<Vec<Pose>>,
    /// The move indices chosen, per object, in order (`glimpses - 1` of them).
    pub moves: Vec<Vec<usize>>,
}

impl Rollout {
    /// The rollout of objects `start .. start + len` of this one.
    pub fn narrow(&self, start: usize, len: usize) -> Result<Rollout> {
        let rows = |t: &Tensor| t.narrow(0, start, len);
        Ok(Rollout {
            embedding: rows(&self.embedding)?,
            log_prob: rows(&self.log_prob)?,
            entropy: rows(&self.entropy)?,
            step_log_probs: self.step_log_probs.iter().map(rows).collect::<Result<_>>()?,
            step_log_policies: self.step_log_policies.iter().map(rows).collect::<Result<_>>()?,
            states: self.states.iter().map(rows).collect::<Result<_>>()?,
            paths: self.paths[start..start + len].to_vec(),
            moves: self.moves[start..start + len].to_vec(),
        })
    }
}

/// The MetaView network.
#[derive(Debug, Clone)]
pub struct MetaViewNet {
    pub config: ModelConfig,
    pub grid: GridSpec,
    pub moves: MoveSet,
    pub image_size: usize,
    pub encoder: Vec<ConvBlock>,
    pub move_embedding: Linear,
    pub fusion: Linear,
    pub gru: GruCell,
    pub policy: Linear,
    /// Element type of the weights and activations (F32; F64 for gradient checks).
    pub dtype: DType,
    /// The encoder's kernels ([`Ops::Fused`] unless a copy is made by [`MetaViewNet::with_ops`]).
    pub ops: Ops,
}

impl MetaViewNet {
    /// Builds the network for `image_size` views (a multiple of 16) on `grid` with `moves`.
    pub fn new(config: ModelConfig, grid: GridSpec, moves: MoveSet, image_size: usize, vb: VarBuilder) -> Result<Self> {
        let b = config.blocks;
        if !(1..=8).contains(&b) {
            candle_core::bail!("{b} encoder blocks: 1 to 8");
        }
        let pooled = 1usize << b;
        if image_size % pooled != 0 || image_size == 0 {
            candle_core::bail!("image size {image_size} must be a positive multiple of {pooled} ({b} 2x2 poolings)");
        }
        if config.glimpses == 0 {
            candle_core::bail!("glimpses must be at least 1");
        }
        let f = config.filters;
        let encoder = (0..b)
            .map(|i| ConvBlock::new(if i == 0 { 1 } else { f }, f, config.form, vb.pp("encoder").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let features = f * (image_size / pooled) * (image_size / pooled);
        Ok(MetaViewNet {
            config,
            grid,
            moves,
            image_size,
            encoder,
            move_embedding: candle_nn::linear(moves.len(), config.move_embedding, vb.pp("move_embedding"))?,
            fusion: candle_nn::linear(features + config.move_embedding, config.fusion, vb.pp("fusion"))?,
            gru: GruCell::new(config.fusion, config.hidden, vb.pp("gru"))?,
            policy: candle_nn::linear(config.hidden, moves.len(), vb.pp("policy"))?,
            dtype: vb.dtype(),
            ops: Ops::Fused,
        })
    }

    /// A copy of the network whose every weight and bias `w` is replaced by `f(w)` (for an
    /// adapted copy, `w - alpha * grad(w)`); BatchNorm running statistics stay shared.
    pub fn map_weights(&self, f: &mut dyn FnMut(&Tensor) -> Result<Tensor>) -> Result<MetaViewNet> {
        fn linear(l: &Linear, f: &mut dyn FnMut(&Tensor) -> Result<Tensor>) -> Result<Linear> {
            Ok(Linear::new(f(l.weight())?, l.bias().map(&mut *f).transpose()?))
        }
        let encoder = self
            .encoder
            .iter()
            .map(|block| {
                let mut conv = |c: &Conv2d| -> Result<Conv2d> {
                    Ok(Conv2d::new(f(c.weight())?, c.bias().map(&mut *f).transpose()?, *c.config()))
                };
                let first = conv(&block.conv)?;
                let second_conv = block.second.as_ref().map(|s| conv(&s.conv)).transpose()?;
                let mut bn = |bn: &BatchNorm2d| -> Result<BatchNorm2d> {
                    Ok(BatchNorm2d { weight: f(&bn.weight)?, bias: f(&bn.bias)?, ..bn.clone() })
                };
                let second = match (second_conv, &block.second) {
                    (Some(conv), Some(s)) => Some(SecondConv { conv, bn: bn(&s.bn)? }),
                    _ => None,
                };
                Ok(ConvBlock { conv: first, bn: bn(&block.bn)?, second })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(MetaViewNet {
            encoder,
            move_embedding: linear(&self.move_embedding, f)?,
            fusion: linear(&self.fusion, f)?,
            gru: GruCell {
                input: linear(&self.gru.input, f)?,
                hidden: linear(&self.gru.hidden, f)?,
                size: self.gru.size,
            },
            policy: linear(&self.policy, f)?,
            ..self.clone()
        })
    }

    /// A copy sharing every weight (and the running statistics) whose encoder runs `ops`.
    pub fn with_ops(&self, ops: Ops) -> MetaViewNet {
        MetaViewNet { ops, ..self.clone() }
    }

    /// A copy sharing every weight whose BatchNorm running statistics are its own, for one task
    /// of a meta-batch run beside others; [`MetaViewNet::absorb_statistics`] folds them back.
    pub fn with_private_statistics(&self) -> Result<MetaViewNet> {
        let encoder = self
            .encoder
            .iter()
            .map(|block| {
                let second = match &block.second {
                    Some(s) => Some(SecondConv { conv: s.conv.clone(), bn: s.bn.with_private_statistics()? }),
                    None => None,
                };
                Ok(ConvBlock { conv: block.conv.clone(), bn: block.bn.with_private_statistics()?, second })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(MetaViewNet { encoder, ..self.clone() })
    }

    /// Folds the running statistics of `copies` (from [`MetaViewNet::with_private_statistics`]
    /// of this network, in task order) into this network's, with the result of running the
    /// tasks one after another here. Running statistics are read only in deployment mode, so
    /// training-mode outputs do not depend on the order; the look-ahead teacher (deployment
    /// mode, within a task) sees the statistics as of the meta-batch's start.
    pub fn absorb_statistics(&self, copies: &[MetaViewNet]) -> Result<()> {
        for (i, block) in self.encoder.iter().enumerate() {
            for (k, bn) in block.batch_norms().enumerate() {
                let theirs = copies
                    .iter()
                    .map(|copy| {
                        copy.encoder[i].batch_norms().nth(k).ok_or_else(|| {
                            candle_core::Error::Msg(format!("a copy's block {i} lacks batch norm {k}: not a copy"))
                        })
                    })
                    .collect::<Result<Vec<_>>>()?;
                bn.absorb_statistics(theirs)?;
            }
        }
        Ok(())
    }

    /// Encodes views `[B, 1, S, S]` (pixels / 255) into features `[B, F (S/16)^2]`.
    pub fn encode(&self, views: &Tensor, train: bool) -> Result<Tensor> {
        // The blocks run channel-major, [C, B, S, S] (see `crate::training_ops`).
        let mut x = views.transpose(0, 1)?;
        for block in &self.encoder {
            x = block.forward(&x, train, self.ops)?;
        }
        x.transpose(0, 1)?.flatten_from(1)
    }

    /// One glimpse: views `[B, 1, S, S]`, previous moves one-hot `[B, M]`, state `[B, H]` to the
    /// new state `[B, H]` and the policy logits `[B, M]`.
    pub fn step(&self, views: &Tensor, previous: &Tensor, state: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        self.step_encoded(&self.encode(views, train)?, previous, state)
    }

    /// [`MetaViewNet::step`] from encoded views `[B, F (S/16)^2]` (see [`MetaViewNet::encode`]).
    pub fn step_encoded(&self, features: &Tensor, previous: &Tensor, state: &Tensor) -> Result<(Tensor, Tensor)> {
        let moved = self.move_embedding.forward(previous)?;
        let fused = self.fusion.forward(&Tensor::cat(&[features, &moved], 1)?)?.relu()?;
        let state = self.gru.step(&fused, state)?;
        let logits = self.policy.forward(&state)?;
        Ok((state, logits))
    }

    /// The views of `objects` at `poses` as `[B, 1, S, S]` floats in [0, 1].
    pub fn gather_views(
        &self,
        dataset: &ViewGridDataset,
        objects: &[usize],
        poses: &[Pose],
        device: &Device,
    ) -> Result<Tensor> {
        let s = self.image_size;
        let mut data = Vec::with_capacity(objects.len() * s * s);
        for (&o, &p) in objects.iter().zip(poses) {
            data.extend(dataset.view(o, p).iter().map(|&v| v as f32 / 255.0));
        }
        Tensor::from_vec(data, (objects.len(), 1, s, s), device)?.to_dtype(self.dtype)
    }

    /// One-hot rows of move indices, `[B, M]`.
    pub fn one_hot(&self, indices: &[usize], device: &Device) -> Result<Tensor> {
        one_hot(indices, self.moves.len(), self.dtype, device)
    }

    /// Per move of the set, whether it may be taken from `pose` without revisiting a view of
    /// `seen`; every move when all reachable views have been seen (the runtime's no-revisit
    /// rule, [`metaview_core::selection::unseen_rule`]).
    pub fn unvisited_moves(&self, pose: Pose, seen: &ViewSet) -> Vec<bool> {
        let allowed = unseen_rule(&self.grid, &self.moves, pose, seen);
        (0..self.moves.len()).map(allowed).collect()
    }

    /// Looks at `objects` from `starts` for `walk.glimpses()` glimpses, each object's next move
    /// chosen by the core's one step rule ([`choose_move`]) under `walk`: with `no_revisit`, moves
    /// to an already-seen view are excluded while an unseen one is reachable (for the learned and
    /// random policies); the greedy policy adds `largest_move_prior` to the largest move's
    /// log-probability.
    pub fn rollout(
        &self,
        dataset: &ViewGridDataset,
        objects: &[usize],
        starts: &[Pose],
        walk: &WalkSettings,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Rollout> {
        let glimpses = walk.glimpses();
        let policy = walk.policy;
        let no_revisit = walk.no_revisit;
        let device = Device::Cpu;
        let b = objects.len();
        let m = self.moves.len();
        let mut state = Tensor::zeros((b, self.config.hidden), self.dtype, &device)?;
        let mut previous = vec![self.moves.null_index(); b];
        let mut poses = starts.to_vec();
        let mut paths: Vec<Vec<Pose>> = starts.iter().map(|&p| vec![p]).collect();
        let mut seen: Vec<ViewSet> = starts
            .iter()
            .map(|&p| {
                let mut s = ViewSet::new();
                s.insert(self.grid.view_index(p));
                s
            })
            .collect();
        let mut log_prob = Tensor::zeros(b, self.dtype, &device)?;
        let mut entropy = Tensor::zeros(b, self.dtype, &device)?;
        let mut policy_steps = 0usize;
        let mut moves: Vec<Vec<usize>> = vec![Vec::new(); b];
        let mut step_log_probs = Vec::new();
        let mut step_log_policies = Vec::new();
        let mut states = Vec::with_capacity(glimpses);
        for t in 0..glimpses {
            let views = self.gather_views(dataset, objects, &poses, &device)?;
            let (next, logits) = self.step(&views, &self.one_hot(&previous, &device)?, &state, train)?;
            state = next;
            states.push(state.clone());
            if t + 1 == glimpses {
                break;
            }
            let mut mask = vec![0f32; b * m];
            if no_revisit && matches!(policy, MovePolicy::Sample | MovePolicy::Greedy | MovePolicy::OneView) {
                for i in 0..b {
                    for (k, allowed) in self.unvisited_moves(poses[i], &seen[i]).into_iter().enumerate() {
                        if !allowed {
                            mask[i * m + k] = -1e9;
                        }
                    }
                }
            }
            let chosen: Vec<usize> = match policy {
                MovePolicy::Largest | MovePolicy::Random => (0..b)
                    .map(|i| {
                        choose_move(walk, &self.grid, &self.moves, poses[i], &seen[i], &[], &mut RngDraw(&mut *rng))
                    })
                    .collect(),
                MovePolicy::Sample | MovePolicy::Greedy | MovePolicy::OneView => {
                    let masked = logits
                        .broadcast_add(&Tensor::from_vec(mask.clone(), (b, m), &device)?.to_dtype(self.dtype)?)?;
                    let log_p = candle_nn::ops::log_softmax(&masked, D::Minus1)?;
                    let p = log_p.exp()?;
                    // Entropy over allowed moves: masked ones have p = 0 and contribute nothing.
                    let h = (p.clone() * log_p.clamp(-1e4, 0.0)?)?.sum(D::Minus1)?.neg()?;
                    // Greedy: the log-probabilities; sampling: the probabilities (masked moves at 0).
                    let rows: Vec<Vec<f32>> =
                        if policy == MovePolicy::Sample { &p } else { &log_p }.to_dtype(DType::F32)?.to_vec2()?;
                    let chosen: Vec<usize> = rows
                        .iter()
                        .enumerate()
                        .map(|(i, row)| {
                            choose_move(walk, &self.grid, &self.moves, poses[i], &seen[i], row, &mut RngDraw(&mut *rng))
                        })
                        .collect();
                    let chosen_log_p = pick(&log_p, &chosen)?;
                    log_prob = (log_prob + &chosen_log_p)?;
                    step_log_probs.push(chosen_log_p);
                    step_log_policies.push(log_p);
                    entropy = (entropy + h)?;
                    policy_steps += 1;
                    chosen
                }
            };
            for i in 0..b {
                let mv: Move = self.moves.get(chosen[i]).expect("index from the move set");
                poses[i] = self.grid.apply(poses[i], mv);
                seen[i].insert(self.grid.view_index(poses[i]));
                paths[i].push(poses[i]);
                moves[i].push(chosen[i]);
            }
            previous = chosen;
        }
        if policy_steps > 0 {
            entropy = (entropy / policy_steps as f64)?;
        }
        Ok(Rollout { embedding: state, log_prob, entropy, step_log_probs, step_log_policies, states, paths, moves })
    }
}

impl MetaViewNet {
    /// The final states `[B, H]` of `objects` walked along given `paths` (poses in order, one
    /// more than `moves`) by the given `moves` (move indices), as a [`Rollout`] made them: how a
    /// teacher network sees exactly what its student saw.
    pub fn follow(
        &self,
        dataset: &ViewGridDataset,
        objects: &[usize],
        paths: &[Vec<Pose>],
        moves: &[Vec<usize>],
        train: bool,
    ) -> Result<Tensor> {
        let device = Device::Cpu;
        let b = objects.len();
        let glimpses = paths.first().map_or(0, Vec::len);
        let same_length = paths.iter().all(|p| p.len() == glimpses) && moves.iter().all(|m| m.len() + 1 == glimpses);
        if paths.len() != b || moves.len() != b || glimpses == 0 || !same_length {
            candle_core::bail!(
                "follow: {b} objects, {} paths and {} move lists that do not match",
                paths.len(),
                moves.len()
            );
        }
        let mut state = Tensor::zeros((b, self.config.hidden), self.dtype, &device)?;
        for t in 0..glimpses {
            let poses: Vec<Pose> = paths.iter().map(|p| p[t]).collect();
            let previous: Vec<usize> =
                moves.iter().map(|m| if t == 0 { self.moves.null_index() } else { m[t - 1] }).collect();
            let views = self.gather_views(dataset, objects, &poses, &device)?;
            state = self.step(&views, &self.one_hot(&previous, &device)?, &state, train)?.0;
        }
        Ok(state)
    }
}

/// `values[i, indices[i]]` of every row of `values [B, M]`, as `[B]`: the sum of each row times
/// a one-hot row, whose backward candle can differentiate again (the backward of candle 0.11's
/// `gather` is a scatter-add whose own backward fails a shape check, which second-order MAML
/// would reach).
pub fn pick(values: &Tensor, indices: &[usize]) -> Result<Tensor> {
    let (b, m) = values.dims2()?;
    if indices.len() != b {
        candle_core::bail!("pick: {} indices for {b} rows", indices.len());
    }
    (values * one_hot(indices, m, values.dtype(), values.device())?)?.sum(1)
}

/// One-hot rows `[B, width]` of `indices` (each below `width`).
pub fn one_hot(indices: &[usize], width: usize, dtype: DType, device: &Device) -> Result<Tensor> {
    let mut data = vec![0f32; indices.len() * width];
    for (row, &i) in indices.iter().enumerate() {
        if i >= width {
            candle_core::bail!("one_hot: index {i} of row {row} is not below {width}");
        }
        data[row * width + i] = 1.0;
    }
    Tensor::from_vec(data, (indices.len(), width), device)?.to_dtype(dtype)
}

/// The index of the highest value, by the runtime's one tie rule (lowest index among equals,
/// NaN never wins; [`metaview_core::selection::argmax_allowed`]); 0 for an empty row.
pub(crate) fn argmax(row: &[f32]) -> usize {
    argmax_allowed(row, |_| true).unwrap_or(0)
}

/// The rollout's randomness as the core's [`MoveDraw`]: uniform indices and weighted draws from
/// the task's move stream.
struct RngDraw<'a>(&'a mut ChaCha8Rng);

impl MoveDraw for RngDraw<'_> {
    fn uniform(&mut self, n: usize) -> usize {
        self.0.random_range(0..n)
    }
    fn weighted(&mut self, weights: &[f32]) -> usize {
        sample_index(weights, self.0)
    }
}

fn sample_index(row: &[f32], rng: &mut ChaCha8Rng) -> usize {
    let total: f32 = row.iter().sum();
    let mut u = rng.random::<f32>() * total;
    for (i, &p) in row.iter().enumerate() {
        if u < p {
            return i;
        }
        u -= p;
    }
    argmax(row)
}
