//! Perception engines: what runs one glimpse of the exported network.
//!
//! [`PerceptionEngine`] is the seam between the runtime and an inference backend;
//! [`TractEngine`] (feature `tract`) runs `perception.onnx` with tract-onnx, loaded and optimized
//! once, its execution state kept between glimpses.

/// A failed glimpse or model load.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct EngineError(pub String);

/// One glimpse of the network.
pub trait PerceptionEngine {
    /// State size H.
    fn hidden(&self) -> usize;
    /// Move count M.
    fn move_count(&self) -> usize;
    /// `view`: `S * S` input values; `previous`: the index of the previous move; `state`: `[H]`,
    /// replaced by the new state; `logits`: `[M]`, filled with the policy's move logits.
    fn step(&mut self, view: &[f32], previous: usize, state: &mut [f32], logits: &mut [f32])
        -> Result<(), EngineError>;
}

#[cfg(feature = "tract")]
pub use tract_engine::TractEngine;

#[cfg(feature = "tract")]
mod tract_engine {
    use std::sync::Arc;

    use tract_onnx::prelude::*;

    use super::{EngineError, PerceptionEngine};
    use crate::model::{ModelBundle, INPUT_PREVIOUS_MOVE, INPUT_STATE, INPUT_VIEW, OUTPUT_POLICY, OUTPUT_STATE};

    type Plan = TypedSimplePlan<TypedModel>;

    /// `perception.onnx` on tract.
    pub struct TractEngine {
        state: TypedSimpleState<TypedModel, Arc<Plan>>,
        image_size: usize,
        hidden: usize,
        moves: usize,
        one_hot: Vec<f32>,
    }

    fn fail(context: &str) -> impl FnOnce(TractError) -> EngineError + '_ {
        move |e| EngineError(format!("{context}: {e:#}"))
    }

    impl TractEngine {
        /// Loads, types and optimizes the bundle's graph for batch 1.
        pub fn new(bundle: &ModelBundle) -> Result<TractEngine, EngineError> {
            let s = bundle.manifest.image.size;
            let (h, m) = (bundle.manifest.hidden, bundle.moves.len());
            let model = tract_onnx::onnx()
                .model_for_read(&mut bundle.perception.as_slice())
                .map_err(fail("perception.onnx is not a readable ONNX model"))?;
            let inputs: Vec<String> = model
                .input_outlets()
                .map_err(fail("inputs"))?
                .iter()
                .map(|o| model.node(o.node).name.clone())
                .collect();
            if inputs != [INPUT_VIEW, INPUT_PREVIOUS_MOVE, INPUT_STATE] {
                return Err(EngineError(format!(
                    "perception.onnx has inputs {inputs:?}, expected [{INPUT_VIEW}, {INPUT_PREVIOUS_MOVE}, {INPUT_STATE}]"
                )));
            }
            let outputs: Vec<String> = model
                .output_outlets()
                .map_err(fail("outputs"))?
                .iter()
                .map(|o| model.outlet_label(*o).unwrap_or(&model.node(o.node).name).to_string())
                .collect();
            if outputs != [OUTPUT_STATE, OUTPUT_POLICY] {
                return Err(EngineError(format!(
                    "perception.onnx has outputs {outputs:?}, expected [{OUTPUT_STATE}, {OUTPUT_POLICY}]"
                )));
            }
            let model = model
                .with_input_fact(0, f32::fact([1, 1, s, s]).into())
                .and_then(|model| model.with_input_fact(1, f32::fact([1, m]).into()))
                .and_then(|model| model.with_input_fact(2, f32::fact([1, h]).into()))
                .and_then(|model| model.into_optimized())
                .map_err(fail("perception.onnx does not fit the manifest's shapes"))?;
            let plan = Arc::new(model.into_runnable().map_err(fail("plan"))?);
            let state = TypedSimpleState::new(plan).map_err(fail("state"))?;
            Ok(TractEngine { state, image_size: s, hidden: h, moves: m, one_hot: vec![0.0; m] })
        }
    }

    impl PerceptionEngine for TractEngine {
        fn hidden(&self) -> usize {
            self.hidden
        }

        fn move_count(&self) -> usize {
            self.moves
        }

        fn step(
            &mut self,
            view: &[f32],
            previous: usize,
            state: &mut [f32],
            logits: &mut [f32],
        ) -> Result<(), EngineError> {
            let s = self.image_size;
            self.one_hot.fill(0.0);
            self.one_hot[previous] = 1.0;
            let inputs = tvec![
                Tensor::from_shape(&[1, 1, s, s], view).map_err(fail("view"))?.into(),
                Tensor::from_shape(&[1, self.moves], &self.one_hot).map_err(fail("move"))?.into(),
                Tensor::from_shape(&[1, self.hidden], state).map_err(fail("state"))?.into(),
            ];
            let outputs = self.state.run(inputs).map_err(fail("glimpse"))?;
            let next = outputs[0].as_slice::<f32>().map_err(fail("next_state"))?;
            let policy = outputs[1].as_slice::<f32>().map_err(fail("policy_logits"))?;
            state.copy_from_slice(next);
            logits.copy_from_slice(policy);
            Ok(())
        }
    }
}
