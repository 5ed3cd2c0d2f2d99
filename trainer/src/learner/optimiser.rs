//! The optimizer: Adam with decoupled weight decay (AdamW) whose moments can be saved with a
//! checkpoint and restored.

use std::collections::HashMap;

use candle_core::{Result, Tensor, Var};

use super::Learner;

/// Adam with decoupled weight decay (Loshchilov and Hutter's AdamW) whose moments can be saved
/// and restored, so a resumed run continues exactly; candle-nn's `AdamW` keeps its state private.
///
/// A step sets `w <- w - lr * (m_hat / (sqrt(v_hat) + eps) + decay * w)`, the decay term only
/// for the weight matrices and kernels of convolution and linear layers (`*.weight` of rank 2 or
/// more); biases, BatchNorm scales and the adaptation step sizes do not decay.
pub struct Adam {
    /// Name, variable, first and second moments, and whether the variable decays.
    vars: Vec<(String, Var, Tensor, Tensor, bool)>,
    step: usize,
    learning_rate: f64,
    weight_decay: f64,
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPSILON: f64 = 1e-8;

impl Adam {
    /// Optimises every trainable variable of `learner` (BatchNorm running statistics excluded),
    /// decaying its layer weights by `weight_decay` (0: plain Adam).
    pub fn new(learner: &Learner, learning_rate: f64, weight_decay: f64) -> Result<Adam> {
        let vars = learner
            .named_vars()
            .into_iter()
            .filter(|(name, _)| !name.ends_with("running_mean") && !name.ends_with("running_var"))
            .map(|(name, var)| {
                let zeros = var.as_tensor().zeros_like()?;
                let decays = name.ends_with(".weight") && var.rank() >= 2;
                Ok((name, var, zeros.clone(), zeros, decays))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Adam { vars, step: 0, learning_rate, weight_decay })
    }

    /// One step on the mean of the gradients in `grads` (one store per task of a meta-batch; a
    /// variable missing from a store has a zero gradient there).
    pub fn step(&mut self, grads: &[candle_core::backprop::GradStore]) -> Result<()> {
        self.step += 1;
        let scale_m = 1.0 / (1.0 - BETA1.powi(self.step as i32));
        let scale_v = 1.0 / (1.0 - BETA2.powi(self.step as i32));
        for (_, var, m, v, decays) in &mut self.vars {
            let mut parts = grads.iter().filter_map(|store| store.get(var.as_tensor()));
            let Some(first) = parts.next() else { continue };
            // Detached: under `keep_gradient_graphs` a gradient holds its whole graph, which the
            // moments would otherwise chain from step to step.
            let g = (parts.try_fold(first.detach(), |sum, g| sum + g.detach())? / grads.len() as f64)?;
            *m = ((&*m * BETA1)? + (&g * (1.0 - BETA1))?)?;
            *v = ((&*v * BETA2)? + (g.sqr()? * (1.0 - BETA2))?)?;
            let mut update = ((&*m * scale_m)? / ((&*v * scale_v)?.sqrt()? + EPSILON)?)?;
            if *decays && self.weight_decay > 0.0 {
                update = (update + (var.as_tensor() * self.weight_decay)?)?;
            }
            var.set(&(var.as_tensor() - (update * self.learning_rate)?)?)?;
        }
        Ok(())
    }

    /// Moments as tensors named `adam.m.<var>` / `adam.v.<var>`, and the step count.
    pub fn state(&self) -> (HashMap<String, Tensor>, usize) {
        let mut map = HashMap::new();
        for (name, _, m, v, _) in &self.vars {
            map.insert(format!("adam.m.{name}"), m.clone());
            map.insert(format!("adam.v.{name}"), v.clone());
        }
        (map, self.step)
    }

    /// Restores the moments saved by [`Adam::state`].
    pub fn restore(&mut self, tensors: &HashMap<String, Tensor>, step: usize) -> Result<()> {
        for (name, var, m, v, _) in &mut self.vars {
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
