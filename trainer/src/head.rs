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

use candle_core::{Device, Result, Tensor, D};

/// A linear classifier `[N, H]` weight and `[N]` bias.
#[derive(Debug, Clone)]
pub struct LinearHead {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl LinearHead {
    /// Logits `[B, N]` of embeddings `[B, H]`.
    pub fn logits(&self, embeddings: &Tensor) -> Result<Tensor> {
        embeddings.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)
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

/// The prototype initialisation from support embeddings `[n, H]`.
pub fn prototype_head(support: &Tensor, labels: &[usize], way: usize) -> Result<LinearHead> {
    let means = class_average(labels, way, support.device())?.to_dtype(support.dtype())?.matmul(support)?;
    let bias = means.sqr()?.sum(D::Minus1)?.neg()?;
    Ok(LinearHead { weight: (means * 2.0)?, bias })
}

/// Closed-form gradient `(dW, db)` of the mean cross-entropy of `head` on `(support, labels)`.
pub fn cross_entropy_gradient(head: &LinearHead, support: &Tensor, targets: &Tensor) -> Result<(Tensor, Tensor)> {
    let n = support.dim(0)? as f64;
    let p = candle_nn::ops::log_softmax(&head.logits(support)?, D::Minus1)?.exp()?;
    let g = ((p - targets)? / n)?;
    Ok((g.t()?.matmul(support)?, g.sum(0)?))
}

/// The adapted head: prototypes, then one gradient step per entry of `step_sizes` (`[k]`).
pub fn adapt(support: &Tensor, labels: &[usize], way: usize, step_sizes: &Tensor) -> Result<LinearHead> {
    let mut head = prototype_head(support, labels, way)?;
    let targets = one_hot(labels, way, support.device())?.to_dtype(support.dtype())?;
    for k in 0..step_sizes.dim(0)? {
        let alpha = step_sizes.get(k)?;
        let (dw, db) = cross_entropy_gradient(&head, support, &targets)?;
        head = LinearHead {
            weight: (&head.weight - dw.broadcast_mul(&alpha)?)?,
            bias: (&head.bias - db.broadcast_mul(&alpha)?)?,
        };
    }
    Ok(head)
}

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
    let support = support.detach();
    let (h, dtype, device) = (support.dim(1)?, support.dtype(), support.device());
    let mut head =
        LinearHead { weight: Tensor::zeros((way, h), dtype, device)?, bias: Tensor::zeros(way, dtype, device)? };
    let targets = one_hot(labels, way, device)?.to_dtype(dtype)?;
    for _ in 0..iterations {
        let (dw, db) = cross_entropy_gradient(&head, &support, &targets)?;
        head = LinearHead { weight: (&head.weight - (dw * rate)?)?, bias: (&head.bias - (db * rate)?)? };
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
    fn prototype_logits_rank_by_distance() {
        let (e, labels) = data();
        let head = prototype_head(&e, &labels, 3).unwrap();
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
        let init = prototype_head(&e, &labels, 3).unwrap();
        let w = Var::from_tensor(&(init.weight * 0.1).unwrap()).unwrap();
        let b = Var::from_tensor(&init.bias.affine(0.1, 0.3).unwrap()).unwrap();
        let head = LinearHead { weight: w.as_tensor().clone(), bias: b.as_tensor().clone() };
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
            let head = adapt(&e, &labels, 3, &s).unwrap();
            candle_nn::loss::cross_entropy(&head.logits(&e).unwrap(), &targets).unwrap().to_scalar::<f32>().unwrap()
        };
        let (l0, l1, l3) = (loss(&[]), loss(&[0.2]), loss(&[0.2, 0.2, 0.2]));
        assert!(l1 < l0 && l3 < l1, "{l0} {l1} {l3}");
        assert!(class_average(&[0, 0], 2, &Device::Cpu).is_err(), "a class without support is an error");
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
