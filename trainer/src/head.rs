//! The per-task classifier head of the deployable variant (Proto-MAML).
//!
//! From the support embeddings `E [n, H]` with labels in `0..N`: row `c` of the weight is
//! `2 * mean_c` and its bias `-|mean_c|^2` (so the logits are `-|x - mean_c|^2` up to a term common
//! to all classes, and any N works), followed by `k` gradient steps on the mean support
//! cross-entropy with step sizes `alpha_1..alpha_k`. Each step uses the closed form of the
//! gradient of the softmax cross-entropy of a linear layer:
//! `G = (softmax(E W^T + b) - Y) / n`, `dW = G^T E`, `db = sum_rows(G)`.
//! Being plain tensor ops, the steps pass the outer gradient through to the encoder (second
//! order in the embeddings, exactly), and the no_std runtime can repeat them with the same numbers.
//!
//! What the head sees of a state is its [`HeadInput`]: the state itself, or the state scaled to
//! a meta-learned length (the runtime's `gallery::Embedding`, same formula and floor).

use candle_core::{Device, Result, Tensor, D};
use metaview_core::gallery::{Embedding, NORM_FLOOR};

/// What a head sees of the states `x [B, H]` it classifies or is built from.
#[derive(Debug, Clone)]
pub enum HeadInput {
    /// `x` itself.
    State,
    /// `scale * x / max(|x|, NORM_FLOOR)` per row, with `scale` `[1]` (`adapt.embedding_scale`,
    /// meta-learned): a normalised prototype head, whose logits are the scaled cosine similarity
    /// to each class direction up to a term common to all classes.
    Normalised(Tensor),
}

impl HeadInput {
    /// The embeddings `[B, H]` of states `[B, H]`.
    pub fn apply(&self, states: &Tensor) -> Result<Tensor> {
        match self {
            HeadInput::State => Ok(states.clone()),
            HeadInput::Normalised(scale) => {
                let norm = states.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.maximum(NORM_FLOOR as f64)?;
                states.broadcast_div(&norm)?.broadcast_mul(scale)
            }
        }
    }

    /// The same rule with its scale cut off from the graph.
    pub fn detach(&self) -> HeadInput {
        match self {
            HeadInput::State => HeadInput::State,
            HeadInput::Normalised(scale) => HeadInput::Normalised(scale.detach()),
        }
    }

    /// The runtime's form of the rule.
    pub fn embedding(&self) -> Result<Embedding> {
        Ok(match self {
            HeadInput::State => Embedding::State,
            HeadInput::Normalised(scale) => Embedding::Normalised {
                scale: scale.to_dtype(candle_core::DType::F32)?.flatten_all()?.get(0)?.to_scalar()?,
            },
        })
    }
}

/// A linear classifier `[N, H]` weight and `[N]` bias over the embeddings its input rule makes
/// of the states.
#[derive(Debug, Clone)]
pub struct LinearHead {
    pub weight: Tensor,
    pub bias: Tensor,
    pub input: HeadInput,
}

impl LinearHead {
    /// A head over the states themselves.
    pub fn on_states(weight: Tensor, bias: Tensor) -> LinearHead {
        LinearHead { weight, bias, input: HeadInput::State }
    }

    /// Logits `[B, N]` of states `[B, H]`.
    pub fn logits(&self, states: &Tensor) -> Result<Tensor> {
        self.linear(&self.input.apply(states)?)
    }

    /// Logits `[B, N]` of embeddings `[B, H]` the input rule has already made.
    fn linear(&self, embeddings: &Tensor) -> Result<Tensor> {
        embeddings.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)
    }

    /// The head with every tensor cut off from the graph.
    pub fn detach(&self) -> LinearHead {
        LinearHead { weight: self.weight.detach(), bias: self.bias.detach(), input: self.input.detach() }
    }
}

/// `[N, n]` matrix whose row `c` averages the embeddings labelled `c` (each label must occur).
fn class_average(labels: &[usize], way: usize, device: &Device) -> Result<Tensor> {
    let n = labels.len();
    let mut counts = vec![0f32; way];
    for &l in labels {
        counts[l] += 1.0;
    }
    if let Some(c) = counts.iter().position(|&k| k == 0.0) {
        candle_core::bail!("class {c} has no support example");
    }
    let mut data = vec![0f32; way * n];
    for (i, &l) in labels.iter().enumerate() {
        data[l * n + i] = 1.0 / counts[l];
    }
    Tensor::from_vec(data, (way, n), device)
}

/// One-hot `[n, N]` of labels.
pub fn one_hot(labels: &[usize], way: usize, device: &Device) -> Result<Tensor> {
    let mut data = vec![0f32; labels.len() * way];
    for (i, &l) in labels.iter().enumerate() {
        data[i * way + l] = 1.0;
    }
    Tensor::from_vec(data, (labels.len(), way), device)
}

/// The prototype initialisation from support embeddings `[n, H]` (already made by `input`).
fn prototype_head(embeddings: &Tensor, labels: &[usize], way: usize, input: &HeadInput) -> Result<LinearHead> {
    let means = class_average(labels, way, embeddings.device())?.to_dtype(embeddings.dtype())?.matmul(embeddings)?;
    let bias = means.sqr()?.sum(D::Minus1)?.neg()?;
    Ok(LinearHead { weight: (means * 2.0)?, bias, input: input.clone() })
}

/// Closed-form gradient `(dW, db)` of the mean cross-entropy of `head` on support embeddings
/// `[n, H]` (already made by the head's input rule) with one-hot `targets` `[n, N]`.
pub fn cross_entropy_gradient(head: &LinearHead, embeddings: &Tensor, targets: &Tensor) -> Result<(Tensor, Tensor)> {
    let n = embeddings.dim(0)? as f64;
    let p = candle_nn::ops::log_softmax(&head.linear(embeddings)?, D::Minus1)?.exp()?;
    let g = ((p - targets)? / n)?;
    Ok((g.t()?.matmul(embeddings)?, g.sum(0)?))
}

/// The adapted head of support states `[n, H]` seen through `input`: prototypes, then one
/// gradient step per entry of `step_sizes` (`[k]`).
pub fn adapt(
    support: &Tensor,
    labels: &[usize],
    way: usize,
    step_sizes: &Tensor,
    input: &HeadInput,
) -> Result<LinearHead> {
    let embeddings = input.apply(support)?;
    let mut head = prototype_head(&embeddings, labels, way, input)?;
    let targets = one_hot(labels, way, support.device())?.to_dtype(support.dtype())?;
    for k in 0..step_sizes.dim(0)? {
        let alpha = step_sizes.get(k)?;
        let (dw, db) = cross_entropy_gradient(&head, &embeddings, &targets)?;
        head = LinearHead {
            weight: (&head.weight - dw.broadcast_mul(&alpha)?)?,
            bias: (&head.bias - db.broadcast_mul(&alpha)?)?,
            input: input.clone(),
        };
    }
    Ok(head)
}

/// Most gradient steps of a fine-tuned head (`adaptation.fine_tune_iterations`): 30 times the
/// largest of the tuning grid ([`crate::run::FINE_TUNING_GRID`]), and a few seconds per task.
pub const MAX_FINE_TUNE_ITERATIONS: usize = 10_000;

/// A fresh head fitted to the support alone, as a many-shot recognizer's replaced last layer:
/// zero weights and biases, then `iterations` steps of gradient descent at `rate` on the mean
/// support cross-entropy. The embeddings are detached: nothing flows back.
pub fn fine_tuned_head(
    support: &Tensor,
    labels: &[usize],
    way: usize,
    iterations: usize,
    rate: f64,
) -> Result<LinearHead> {
    if iterations > MAX_FINE_TUNE_ITERATIONS {
        candle_core::bail!(
            "adaptation.fine_tune_iterations: {iterations} is above the limit of {MAX_FINE_TUNE_ITERATIONS}"
        );
    }
    let support = support.detach();
    let (h, dtype, device) = (support.dim(1)?, support.dtype(), support.device());
    let mut head = LinearHead::on_states(Tensor::zeros((way, h), dtype, device)?, Tensor::zeros(way, dtype, device)?);
    let targets = one_hot(labels, way, device)?.to_dtype(dtype)?;
    for _ in 0..iterations {
        let (dw, db) = cross_entropy_gradient(&head, &support, &targets)?;
        head = LinearHead::on_states((&head.weight - (dw * rate)?)?, (&head.bias - (db * rate)?)?);
    }
    Ok(head)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn data() -> (Tensor, Vec<usize>) {
        let d = Device::Cpu;
        let e = Tensor::randn(0f32, 1.0, (7, 5), &d).unwrap();
        (e, vec![0, 1, 2, 0, 1, 2, 2])
    }

    #[test]
    fn fine_tuning_has_an_iteration_limit() {
        let (e, labels) = data();
        assert!(fine_tuned_head(&e, &labels, 3, MAX_FINE_TUNE_ITERATIONS + 1, 0.1)
            .unwrap_err()
            .to_string()
            .contains("adaptation.fine_tune_iterations"));
        assert!(fine_tuned_head(&e, &labels, 3, 2, 0.1).is_ok());
    }

    #[test]
    fn prototype_logits_rank_by_distance() {
        let (e, labels) = data();
        let head = prototype_head(&e, &labels, 3, &HeadInput::State).unwrap();
        let logits: Vec<Vec<f32>> = head.logits(&e).unwrap().to_vec2().unwrap();
        let means: Vec<Vec<f32>> =
            class_average(&labels, 3, &Device::Cpu).unwrap().matmul(&e).unwrap().to_vec2().unwrap();
        let rows: Vec<Vec<f32>> = e.to_vec2().unwrap();
        for (x, l) in rows.iter().zip(&logits) {
            let dist: Vec<f32> = means.iter().map(|m| m.iter().zip(x).map(|(a, b)| (a - b).powi(2)).sum()).collect();
            let norm: f32 = x.iter().map(|v| v * v).sum();
            for c in 0..3 {
                assert!((l[c] - (norm - dist[c])).abs() < 1e-4, "logit = |x|^2 - |x - mean|^2");
            }
        }
    }

    #[test]
    fn closed_form_gradient_matches_autograd() {
        let (e, labels) = data();
        let init = prototype_head(&e, &labels, 3, &HeadInput::State).unwrap();
        let w = Var::from_tensor(&(init.weight * 0.1).unwrap()).unwrap();
        let b = Var::from_tensor(&init.bias.affine(0.1, 0.3).unwrap()).unwrap();
        let head = LinearHead::on_states(w.as_tensor().clone(), b.as_tensor().clone());
        let targets =
            Tensor::new(labels.iter().map(|&l| l as u32).collect::<Vec<_>>().as_slice(), &Device::Cpu).unwrap();
        let loss = candle_nn::loss::cross_entropy(&head.logits(&e).unwrap(), &targets).unwrap();
        let grads = loss.backward().unwrap();
        let onehot = one_hot(&labels, 3, &Device::Cpu).unwrap();
        let (dw, db) = cross_entropy_gradient(&head, &e, &onehot).unwrap();
        let diff =
            |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff(&dw, grads.get(w.as_tensor()).unwrap()) < 1e-5);
        assert!(diff(&db, grads.get(b.as_tensor()).unwrap()) < 1e-5);
    }

    #[test]
    fn steps_lower_the_support_loss() {
        let (e, labels) = data();
        let targets =
            Tensor::new(labels.iter().map(|&l| l as u32).collect::<Vec<_>>().as_slice(), &Device::Cpu).unwrap();
        let loss = |steps: &[f32]| {
            let s = Tensor::new(steps, &Device::Cpu).unwrap();
            let head = adapt(&e, &labels, 3, &s, &HeadInput::State).unwrap();
            candle_nn::loss::cross_entropy(&head.logits(&e).unwrap(), &targets).unwrap().to_scalar::<f32>().unwrap()
        };
        let (l0, l1, l3) = (loss(&[]), loss(&[0.2]), loss(&[0.2, 0.2, 0.2]));
        assert!(l1 < l0 && l3 < l1, "{l0} {l1} {l3}");
        assert!(class_average(&[0, 0], 2, &Device::Cpu).is_err(), "a class without support is an error");
    }

    #[test]
    fn a_normalised_head_is_the_prototype_head_on_scaled_directions() {
        let (e, labels) = data();
        let scale = Tensor::new(&[2.5f32], &Device::Cpu).unwrap();
        let input = HeadInput::Normalised(scale);
        let made = input.apply(&e).unwrap();
        let norms: Vec<f32> = made.sqr().unwrap().sum(1).unwrap().sqrt().unwrap().to_vec1().unwrap();
        assert!(norms.iter().all(|n| (n - 2.5).abs() < 1e-5), "{norms:?}");
        // Adapting through the rule equals adapting the scaled directions on the state itself,
        // and logits of the states equal those of their directions.
        let steps = Tensor::new(&[0.2f32, 0.1], &Device::Cpu).unwrap();
        let through = adapt(&e, &labels, 3, &steps, &input).unwrap();
        let direct = adapt(&made, &labels, 3, &steps, &HeadInput::State).unwrap();
        let diff =
            |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff(&through.weight, &direct.weight) < 1e-5 && diff(&through.bias, &direct.bias) < 1e-5);
        let long = (&e * 7.0).unwrap();
        assert!(diff(&through.logits(&long).unwrap(), &direct.logits(&made).unwrap()) < 1e-4, "only directions count");
        assert_eq!(input.embedding().unwrap(), Embedding::Normalised { scale: 2.5 });
    }

    #[test]
    fn fine_tuning_fits_the_support() {
        // 6 points in 8-D are always linearly separable.
        let e = Tensor::randn(0f32, 1.0, (6, 8), &Device::Cpu).unwrap();
        let labels = [0, 1, 2, 0, 1, 2];
        let head = fine_tuned_head(&e, &labels, 3, 0, 1.0).unwrap();
        assert_eq!(head.weight.to_vec2::<f32>().unwrap(), vec![vec![0.0; 8]; 3], "starts from zero");
        let head = fine_tuned_head(&e, &labels, 3, 500, 1.0).unwrap();
        let predicted: Vec<u32> = head.logits(&e).unwrap().argmax(D::Minus1).unwrap().to_vec1().unwrap();
        assert_eq!(predicted, vec![0, 1, 2, 0, 1, 2]);
    }
}
