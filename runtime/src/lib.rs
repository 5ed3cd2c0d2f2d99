//! MetaView's host runtime, over the device core (`metaview-core`). Its modules form layers, bottom
//! up; a module imports only from its own layer or a lower one, never from a higher one (checked by
//! `tests/layers.rs`):
//!
//! 1. **Files**: [`limits`] (the size limits every input is checked against before anything is
//!    allocated, and the bounded file read), [`atomic`] (atomic file writes, used by every file this
//!    project writes), [`heap`] (the counting allocator), [`process`] (signals, started programs,
//!    temporary files, stdout as the data channel and the one `error:` line, for every binary).
//! 2. **Data**: [`data`]: the packed view-grid dataset format that the simulator writes and the
//!    trainer and runtime read, class and instance splits, and N-way K-shot tasks sampled as a pure
//!    function of a seed (the trainer and the runtime's `eval` draw the same ones).
//! 3. **Engines and formats**: [`view`] (a photograph of any size and colour as a model view),
//!    [`model_folder`] (an exported model folder: manifest, ONNX graph, adaptation),
//!    [`gallery_file`] (the gallery file), [`engine`] (the host's engines: the native one over an
//!    owned weights file and arena, and with feature `tract` tract-onnx, the reference), [`source`] (cameras, rigs and datasets as view sources).
//! 4. **Recognition**: [`open_set`] (telling enrolled objects from unknown ones: AUROC, the
//!    false-accept rate, the calibrated threshold), [`recognizer`] (looking at objects, whole
//!    enroll/recognize episodes and evaluations), [`trace`] (a walk drawn as a PNG).
//! 5. **The CLI**: the `metaview-runtime` binary (`src/main.rs`, `src/cli/`).
//!
//! Without the default `std` feature the crate is empty: a firmware depends on `metaview-core`.
#![cfg_attr(not(any(test, feature = "std")), no_std)]

#[cfg(feature = "std")]
pub mod atomic;
#[cfg(feature = "std")]
pub mod data;
#[cfg(feature = "std")]
pub mod engine;
#[cfg(feature = "std")]
pub mod gallery_file;
#[cfg(feature = "std")]
pub mod heap;
#[cfg(feature = "std")]
pub mod limits;
#[cfg(feature = "std")]
pub mod model_folder;
#[cfg(feature = "std")]
pub mod open_set;
#[cfg(feature = "std")]
pub mod process;
#[cfg(feature = "std")]
pub mod recognizer;
#[cfg(feature = "std")]
pub mod source;
#[cfg(feature = "std")]
pub mod trace;
#[cfg(feature = "std")]
pub mod view;
