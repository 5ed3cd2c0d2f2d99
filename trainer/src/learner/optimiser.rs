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

/// Polyak averaging of the weights (`optim.average_tasks`): an exponential moving average of
/// every variable of a learner (BatchNorm running statistics included), updated after each outer
/// step, that validation reads while training goes on from the live weights.
///
/// The average starts at the weights it is made from and is their running mean until that is
/// slower than the exponential decay `d = exp(-tasks_per_step / horizon_tasks)`: after `n`
/// updates a step keeps `min(d, n / (n + 1))` of the average, so the early average is not pulled
/// towards the initial weights.
pub struct WeightAverage {
    /// Name, the learner's variable, and its average.
    vars: Vec<(String, Var, Tensor)>,
    decay: f64,
    updates: usize,
}

/// The tensor of a checkpoint that holds [`WeightAverage`]'s update count.
const AVERAGE_UPDATES: &str = "average.updates";

impl WeightAverage {
    /// The average of `learner`'s variables over about `horizon_tasks` tasks, `tasks_per_step` to
    /// an outer step, starting at their present values.
    pub fn new(learner: &Learner, horizon_tasks: u64, tasks_per_step: u64) -> Result<WeightAverage> {
        let vars = learner
            .named_vars()
            .into_iter()
            .map(|(name, var)| {
                let average = var.as_tensor().copy()?;
                Ok((name, var, average))
            })
            .collect::<Result<Vec<_>>>()?;
        let decay = (-(tasks_per_step.max(1) as f64) / horizon_tasks.max(1) as f64).exp();
        Ok(WeightAverage { vars, decay, updates: 0 })
    }

    /// Takes the live weights into the average (after an outer step).
    pub fn update(&mut self) -> Result<()> {
        self.updates += 1;
        let keep = self.decay.min(self.updates as f64 / (self.updates + 1) as f64);
        for (_, var, average) in &mut self.vars {
            let live = var.as_tensor().detach();
            *average = ((&*average * keep)? + (live * (1.0 - keep))?)?;
        }
        Ok(())
    }

    /// Exchanges the live weights and the average: the learner then holds the average, and a
    /// second call puts the live weights back exactly.
    pub fn swap(&mut self) -> Result<()> {
        for (_, var, average) in &mut self.vars {
            let live = var.as_tensor().copy()?;
            var.set(average)?;
            *average = live;
        }
        Ok(())
    }

    /// The average as tensors named `average.<var>`, and its update count.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut map: HashMap<String, Tensor> =
            self.vars.iter().map(|(name, _, average)| (format!("average.{name}"), average.clone())).collect();
        let updates = u32::try_from(self.updates).map_err(|_| candle_core::Error::Msg("too many updates".into()))?;
        map.insert(AVERAGE_UPDATES.into(), Tensor::new(&[updates], &candle_core::Device::Cpu)?);
        Ok(map)
    }

    /// Restores what [`WeightAverage::state`] saved.
    pub fn restore(&mut self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let missing = |key: &str| candle_core::Error::Msg(format!("checkpoint lacks `{key}` (the weight average)"));
        let updates = tensors.get(AVERAGE_UPDATES).ok_or_else(|| missing(AVERAGE_UPDATES))?;
        if updates.dtype() != candle_core::DType::U32 || updates.dims() != [1] {
            candle_core::bail!(
                "tensor `{AVERAGE_UPDATES}` should be U32 [1], is {:?} {:?}",
                updates.dtype(),
                updates.dims()
            );
        }
        for (name, var, average) in &mut self.vars {
            let key = format!("average.{name}");
            let saved = tensors.get(&key).ok_or_else(|| missing(&key))?;
            if saved.dims() != var.dims() {
                candle_core::bail!(
                    "checkpoint average of `{name}` has shape {:?}, want {:?}",
                    saved.dims(),
                    var.dims()
                );
            }
            *average = saved.clone();
        }
        self.updates = updates.to_vec1::<u32>()?[0] as usize;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::tiny_learner;

    fn values(learner: &Learner) -> Vec<Vec<f32>> {
        learner
            .named_vars()
            .iter()
            .map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    }

    /// Sets every variable to `value` everywhere.
    fn set_all(learner: &Learner, value: f32) {
        for (_, v) in learner.named_vars() {
            v.set(&(v.as_tensor().ones_like().unwrap() * value as f64).unwrap()).unwrap();
        }
    }

    #[test]
    fn the_average_is_a_running_mean_then_an_exponential_one_and_swaps_back_exactly() {
        let learner = tiny_learner();
        set_all(&learner, 0.0);
        // d = exp(-1 / 2) = 0.607: the running mean keeps 1/2 after the first update, 2/3 after
        // the second (slower than d, so d from then on).
        let mut average = WeightAverage::new(&learner, 2, 1).unwrap();
        let d = (-0.5f64).exp();
        let mut want = 0.0f64;
        for (n, live) in [3.0f32, 6.0, 9.0, 12.0].into_iter().enumerate() {
            set_all(&learner, live);
            average.update().unwrap();
            let keep = d.min((n + 1) as f64 / (n + 2) as f64);
            want = want * keep + live as f64 * (1.0 - keep);
        }
        // The running mean of 0, 3, 6, 9, 12 is 6: the exponential decay took over from it.
        assert!(want > 7.5, "{want}");
        let live = values(&learner);
        average.swap().unwrap();
        for v in values(&learner).iter().flatten() {
            assert!((*v as f64 - want).abs() < 1e-5, "average {v}, want {want}");
        }
        average.swap().unwrap();
        assert_eq!(values(&learner), live, "the second swap puts the live weights back bit for bit");

        // What a checkpoint keeps of it comes back as it was.
        let state = average.state().unwrap();
        let mut again = WeightAverage::new(&learner, 2, 1).unwrap();
        again.restore(&state).unwrap();
        assert_eq!(again.updates, 4);
        again.swap().unwrap();
        assert!(values(&learner).iter().flatten().all(|v| (*v as f64 - want).abs() < 1e-5));
        let mut short = state.clone();
        short.remove("average.updates");
        let e = WeightAverage::new(&learner, 2, 1).unwrap().restore(&short).err().unwrap().to_string();
        assert!(e.contains("average.updates"), "{e}");
    }
}
