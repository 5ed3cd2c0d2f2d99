//! The host's perception engines, behind the device core's [`PerceptionEngine`] trait:
//!
//! - [`HostNativeEngine`]: the core's native engine over the model folder's weights file and an
//!   arena it owns (the default wherever a model has a weights file), or over its int8 weights
//!   file (`native-int8`);
//! - [`TractEngine`] (feature `tract`, `engine/tract.rs`): `perception.onnx` on tract-onnx, loaded
//!   and optimized once, its execution state kept between glimpses: the reference, and the engine
//!   of model folders exported before the weights file existed.

use crate::model_folder::{ModelBundle, Words};
use metaview_core::native::{Kernels, NativeEngine, NativeModel, Precision};
pub use metaview_core::perception::{EngineError, PerceptionEngine};

/// A model that no engine of the requested kind can run.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct EngineLoadError(pub String);

/// Which engine runs the glimpses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum EngineKind {
    /// The native engine of the device core (needs the model's `perception.weights`).
    Native,
    /// The native engine with int8 dense layers (needs the model's `perception.int8.weights`).
    NativeInt8,
    /// tract-onnx on `perception.onnx`.
    #[cfg_attr(not(feature = "tract"), value(skip))]
    Tract,
}

/// The native engine over the bundle's words (shared, not copied) and an arena of its own.
pub type HostNativeEngine = NativeEngine<Words, Vec<f32>>;

/// The fastest kernels this host's CPU has: the core's own detection (AVX2 + FMA, NEON), and on
/// AArch64 the dot-product set where the OS reports FEAT_DotProd (the core cannot ask).
pub fn host_kernels() -> Kernels {
    #[cfg(target_arch = "aarch64")]
    {
        if std::arch::is_aarch64_feature_detected!("dotprod") {
            // SAFETY: the OS reports FEAT_DotProd on this CPU, which is what the token needs.
            return unsafe { Kernels::neon_dot_unchecked() };
        }
    }
    Kernels::detect()
}

/// The native engine for `bundle`, with `kernels` (default: [`host_kernels`]).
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
        Precision::Int8Dense | Precision::Int8Conv => bundle.int8_weights.clone().ok_or_else(|| {
            EngineLoadError(format!(
                "{dir}: the model has no int8 weights file: add one with \
                 `metaview-export --add-int8 {dir} --dataset FILE --split FILE`"
            ))
        })?,
    };
    let model = NativeModel::new(words).map_err(|e| EngineLoadError(format!("{}: {e}", bundle.dir.display())))?;
    let arena = vec![0f32; model.arena_len()];
    NativeEngine::with_kernels(model, arena, kernels.unwrap_or_else(host_kernels))
        .map_err(|e| EngineLoadError(format!("{}: {e}", bundle.dir.display())))
}

/// The engine `kind` asks for; `None` means native where the model has weights, else tract
/// (the kind chosen is returned too). Without feature `tract` (the device binary) a model that
/// needs tract is refused by name.
pub fn load_engine(
    bundle: &ModelBundle,
    kind: Option<EngineKind>,
) -> Result<(Box<dyn PerceptionEngine>, EngineKind), EngineLoadError> {
    load_engine_with(bundle, kind, None)
}

/// [`load_engine`] with the native engines on `kernels` (default: [`host_kernels`]).
pub fn load_engine_with(
    bundle: &ModelBundle,
    kind: Option<EngineKind>,
    kernels: Option<Kernels>,
) -> Result<(Box<dyn PerceptionEngine>, EngineKind), EngineLoadError> {
    let kind = kind.unwrap_or(if bundle.weights.is_some() { EngineKind::Native } else { EngineKind::Tract });
    Ok(match kind {
        EngineKind::Native => (Box::new(native_engine(bundle, kernels)?), kind),
        EngineKind::NativeInt8 => (Box::new(native_engine_of(bundle, Precision::Int8Dense, kernels)?), kind),
        #[cfg(feature = "tract")]
        EngineKind::Tract => (Box::new(TractEngine::new(bundle)?), kind),
        #[cfg(not(feature = "tract"))]
        EngineKind::Tract => {
            return Err(EngineLoadError(format!(
                "{}: the model has no native weights file, and this build has no tract engine \
                 (add one with `metaview-export --add-weights {}`)",
                bundle.dir.display(),
                bundle.dir.display()
            )))
        }
    })
}

#[cfg(feature = "tract")]
pub mod graph_check;
#[cfg(feature = "tract")]
mod tract;
#[cfg(feature = "tract")]
pub use tract::TractEngine;
