//! The host's perception engines, behind the device core's [`PerceptionEngine`] trait:
//!
//! - [`HostNativeEngine`]: the core's native engine over the model folder's weights file and an
//!   arena it owns (the default wherever a model has a weights file), or over its int8 weights
//!   file (`native-int8`);
//! - [`TractEngine`] (feature `tract`): `perception.onnx` on tract-onnx, loaded and optimized
//!   once, its execution state kept between glimpses: the reference, and the engine of model
//!   folders exported before the weights file existed.

pub use crate::device::engine::{EngineError, PerceptionEngine};
use crate::device::native::{Kernels, NativeEngine, NativeModel, Precision};
use crate::model::ModelBundle;

/// A model that no engine of the requested kind can run.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct EngineLoadError(pub String);

/// Which engine runs the glimpses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[cfg_attr(feature = "tract", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum EngineKind {
    /// The native engine of the device core (needs the model's `perception.weights`).
    Native,
    /// The native engine with int8 dense layers (needs the model's `perception.int8.weights`).
    NativeInt8,
    /// tract-onnx on `perception.onnx`.
    Tract,
}

/// The native engine over owned words and an owned arena.
pub type HostNativeEngine = NativeEngine<Vec<f32>, Vec<f32>>;

/// The native engine for `bundle`, with `kernels` (default: the fastest this CPU has).
pub fn native_engine(bundle: &ModelBundle, kernels: Option<Kernels>) -> Result<HostNativeEngine, EngineLoadError> {
    native_engine_of(bundle, Precision::F32, kernels)
}

/// The native engine for `bundle`'s weights file of `precision`, with `kernels`.
pub fn native_engine_of(
    bundle: &ModelBundle,
    precision: Precision,
    kernels: Option<Kernels>,
) -> Result<HostNativeEngine, EngineLoadError> {
    let dir = bundle.dir.display();
    let words = match precision {
        Precision::F32 => bundle.weights.clone().ok_or_else(|| {
            EngineLoadError(format!(
                "{dir}: the model has no native weights file (exported before format version 2): \
                 use --engine tract, or add one with `metaview-export --add-weights {dir}`"
            ))
        })?,
        Precision::Int8Dense => bundle.int8_weights.clone().ok_or_else(|| {
            EngineLoadError(format!(
                "{dir}: the model has no int8 weights file: add one with \
                 `metaview-export --add-int8 {dir} --dataset FILE --split FILE`"
            ))
        })?,
    };
    let model = NativeModel::new(words).map_err(|e| EngineLoadError(format!("{}: {e}", bundle.dir.display())))?;
    let arena = vec![0f32; model.architecture().arena_len()];
    NativeEngine::with_kernels(model, arena, kernels.unwrap_or_else(Kernels::detect))
        .map_err(|e| EngineLoadError(format!("{}: {e}", bundle.dir.display())))
}

/// The engine `kind` asks for; `None` means native where the model has weights, else tract
/// (the kind chosen is returned too).
#[cfg(feature = "tract")]
pub fn load_engine(
    bundle: &ModelBundle,
    kind: Option<EngineKind>,
) -> Result<(Box<dyn PerceptionEngine>, EngineKind), EngineLoadError> {
    let kind = kind.unwrap_or(if bundle.weights.is_some() { EngineKind::Native } else { EngineKind::Tract });
    Ok(match kind {
        EngineKind::Native => (Box::new(native_engine(bundle, None)?), kind),
        EngineKind::NativeInt8 => (Box::new(native_engine_of(bundle, Precision::Int8Dense, None)?), kind),
        EngineKind::Tract => (Box::new(TractEngine::new(bundle)?), kind),
    })
}

#[cfg(feature = "tract")]
pub use tract_engine::TractEngine;

#[cfg(feature = "tract")]
mod tract_engine {
    use std::sync::Arc;

    use tract_onnx::prelude::*;

    use super::{EngineError, EngineLoadError, PerceptionEngine};
    use crate::model::{ModelBundle, INPUT_PREVIOUS_MOVE, INPUT_STATE, INPUT_VIEW, OUTPUT_POLICY, OUTPUT_STATE};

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
        /// Loads, types and optimizes the bundle's graph for batch 1.
        pub fn new(bundle: &ModelBundle) -> Result<TractEngine, EngineLoadError> {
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
                .and_then(|model| model.into_optimized())
                .map_err(fail("perception.onnx does not fit the manifest's shapes"))?;
            let plan = Arc::new(model.into_runnable().map_err(fail("plan"))?);
            let state = TypedSimpleState::new(plan).map_err(fail("state"))?;
            Ok(TractEngine { state, image_size: s, hidden: h, moves: m, one_hot: vec![0.0; m], last_error: None })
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
            crate::device::engine::check_step_buffers(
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
            match run(self) {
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
}
