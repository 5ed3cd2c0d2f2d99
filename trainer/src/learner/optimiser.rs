//! The optimizer: Adam whose moments can be saved with a checkpoint and restored.

use std::collections::HashMap;

use candle_core::{Result, Tensor, Var};

use super::Learner;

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
