//! MetaView runtime: the foundation every MetaView crate builds on.
//!
//! - [`device`]: the device core, `no_std` and heap-free: [`geometry`] (the view grid, camera
//!   poses and moves), [`gallery`] (enrolled objects, the adaptation step, the decision),
//!   [`selection`] (the one move-selection module), the perception-engine trait, the native
//!   engine and the glimpse loop. Re-exported here under their own names.
//! - [`dataset`] (feature `std`): the packed view-grid dataset format that the simulator writes and
//!   the trainer and runtime read.
//! - [`split`] (feature `std`): class-level and instance-level splits for meta-learning.
//! - [`view`] (feature `std`): turning a photograph of any size and colour into a model view.
//! - [`limits`] (feature `std`): the size limits every input is checked against before
//!   anything is allocated, and the bounded file read.
//! - [`atomic`] (feature `std`): atomic file writes, used by every file this project writes.
//! - [`episode`] (feature `std`): N-way K-shot tasks, sampled as a pure function of a seed (the
//!   trainer and the runtime's `eval` draw the same ones).
//! - [`model`] (feature `std`): an exported model folder (manifest, ONNX graph, adaptation).
//! - [`engine`] (feature `std`; tract with feature `tract`): the host's engines: the native one
//!   over an owned weights file and arena, and tract-onnx as the reference.
//! - [`source`], [`gallery_file`], [`recognizer`] (feature `std`): cameras and rigs, the gallery
//!   file, looking at objects and whole enroll/recognize episodes.
//! - [`open_set`] (feature `std`): telling enrolled objects from unknown ones by confidence
//!   (AUROC, false-accept rate, the calibrated threshold).
//!
//! Without the default `std` feature the crate is `no_std` and needs no allocator.
#![cfg_attr(not(any(test, feature = "std")), no_std)]

pub mod device;

pub use device::{gallery, geometry, selection};

#[cfg(feature = "std")]
pub mod atomic;
#[cfg(feature = "std")]
pub mod dataset;
#[cfg(feature = "std")]
pub mod engine;
#[cfg(feature = "std")]
pub mod episode;
#[cfg(feature = "std")]
pub mod gallery_file;
#[cfg(feature = "std")]
pub mod heap;
#[cfg(feature = "std")]
pub mod limits;
#[cfg(feature = "std")]
pub mod model;
#[cfg(feature = "std")]
pub mod open_set;
#[cfg(feature = "std")]
pub mod recognizer;
#[cfg(feature = "std")]
pub mod source;
#[cfg(feature = "std")]
pub mod split;
#[cfg(feature = "std")]
pub mod trace;
#[cfg(feature = "std")]
pub mod view;

pub use geometry::{GridError, GridSpec, Move, MoveSet, Pose, ViewSet};
