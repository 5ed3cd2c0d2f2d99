//! The tract-onnx perception engine (feature `tract`): `perception.onnx` loaded and optimized once,
//! its execution state kept between glimpses. The reference the native engine is checked against,
//! and the engine of model folders exported before the weights file existed.

use std::sync::Arc;

use tract_onnx::prelude::*;

use super::{EngineError, EngineLoadError, PerceptionEngine};
use crate::model_folder::{ModelBundle, INPUT_PREVIOUS_MOVE, INPUT_STATE, INPUT_VIEW, OUTPUT_POLICY, OUTPUT_STATE};

type Plan = TypedSimplePlan<TypedModel>;

/// `perception.onnx` on tract.
pub struct TractEngine {
    state: TypedSimpleState<TypedModel, Arc<Plan>>,
    image_size: usize,
    hidden: usize,
    moves: usize,
    one_hot: Vec<f32>,
    /// tract's message for the last failed glimpse ([`EngineError`] is `Copy` and cannot
    /// carry it).
    pub last_error: Option<String>,
}

fn fail(context: &str) -> impl FnOnce(TractError) -> EngineLoadError + '_ {
    move |e| EngineLoadError(format!("{context}: {e:#}"))
}

impl TractEngine {
    /// Loads, types and optimizes the bundle's graph for batch 1: first checked against the
    /// allow-list ([`super::graph_check`]), its inferred shapes checked before it is optimised,
    /// and a panic inside tract caught as an error (a second line behind the checks).
    pub fn new(bundle: &ModelBundle) -> Result<TractEngine, EngineLoadError> {
        super::graph_check::check_graph(&bundle.perception)
            .map_err(|e| EngineLoadError(format!("perception.onnx is refused: {e}")))?;
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| Self::load(bundle)))
            .unwrap_or_else(|_| Err(EngineLoadError("perception.onnx: tract failed on this graph (a panic)".into())))
    }

    fn load(bundle: &ModelBundle) -> Result<TractEngine, EngineLoadError> {
        let s = bundle.manifest.image.size;
        let (h, m) = (bundle.manifest.hidden, bundle.moves.len());
        let model = tract_onnx::onnx()
            .model_for_read(&mut bundle.perception.as_slice())
            .map_err(fail("perception.onnx is not a readable ONNX model"))?;
        let inputs: Vec<String> =
            model.input_outlets().map_err(fail("inputs"))?.iter().map(|o| model.node(o.node).name.clone()).collect();
        if inputs != [INPUT_VIEW, INPUT_PREVIOUS_MOVE, INPUT_STATE] {
            return Err(EngineLoadError(format!(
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
            return Err(EngineLoadError(format!(
                "perception.onnx has outputs {outputs:?}, expected [{OUTPUT_STATE}, {OUTPUT_POLICY}]"
            )));
        }
        let model = model
            .with_input_fact(0, f32::fact([1, 1, s, s]).into())
            .and_then(|model| model.with_input_fact(1, f32::fact([1, m]).into()))
            .and_then(|model| model.with_input_fact(2, f32::fact([1, h]).into()))
            .and_then(|model| model.into_typed())
            .map_err(fail("perception.onnx does not fit the manifest's shapes"))?;
        super::graph_check::check_facts(&model)
            .map_err(|e| EngineLoadError(format!("perception.onnx is refused: {e}")))?;
        let model = model.into_optimized().map_err(fail("perception.onnx cannot be optimised"))?;
        let plan = Arc::new(model.into_runnable().map_err(fail("plan"))?);
        let state = TypedSimpleState::new(plan).map_err(fail("state"))?;
        Ok(TractEngine { state, image_size: s, hidden: h, moves: m, one_hot: vec![0.0; m], last_error: None })
    }
}

impl PerceptionEngine for TractEngine {
    fn failure(&self) -> Option<&str> {
        self.last_error.as_deref()
    }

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
        metaview_core::perception::check_step_buffers(
            self.image_size * self.image_size,
            self.hidden,
            self.moves,
            view,
            previous,
            state,
            logits,
        )?;
        let s = self.image_size;
        self.one_hot.fill(0.0);
        self.one_hot[previous] = 1.0;
        let run = |this: &mut Self| -> TractResult<(Vec<f32>, Vec<f32>)> {
            let inputs = tvec![
                Tensor::from_shape(&[1, 1, s, s], view)?.into(),
                Tensor::from_shape(&[1, this.moves], &this.one_hot)?.into(),
                Tensor::from_shape(&[1, this.hidden], state)?.into(),
            ];
            let outputs = this.state.run(inputs)?;
            Ok((outputs[0].as_slice::<f32>()?.to_vec(), outputs[1].as_slice::<f32>()?.to_vec()))
        };
        let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(self)))
            .unwrap_or_else(|_| Err(TractError::msg("tract panicked")));
        match ran {
            Ok((next, policy)) if next.len() == state.len() && policy.len() == logits.len() => {
                state.copy_from_slice(&next);
                logits.copy_from_slice(&policy);
            }
            Ok(_) => {
                self.last_error = Some("the graph's outputs do not have the manifest's shapes".into());
                return Err(EngineError::Backend("tract"));
            }
            Err(e) => {
                self.last_error = Some(format!("{e:#}"));
                return Err(EngineError::Backend("tract"));
            }
        }
        Ok(())
    }
}
