//! MetaView runtime: the foundation every MetaView crate builds on.
//!
//! - [`geometry`]: the view grid, camera poses and moves. `no_std`, allocation-free.
//! - [`dataset`] (feature `std`): the packed view-grid dataset format that the simulator writes and
//!   the trainer and runtime read.
//! - [`split`] (feature `std`): class-level and instance-level splits for meta-learning.
//! - [`view`] (feature `std`): turning a photograph of any size and colour into a model view.
//! - [`atomic`] (feature `std`): atomic file writes, used by every file this project writes.
//! - [`episode`] (feature `std`): N-way K-shot tasks, sampled as a pure function of a seed (the
//!   trainer and the runtime's `eval` draw the same ones).
//! - [`gallery`] and [`selection`]: the on-device core, `no_std` and heap-free: enrolled objects,
//!   the adaptation step, the decision, greedy view selection.
//! - [`model`] (feature `std`): an exported model folder (manifest, ONNX graph, adaptation).
//! - [`engine`] (feature `std`; tract with feature `tract`): what runs one glimpse.
//! - [`source`], [`gallery_file`], [`recognizer`] (feature `std`): cameras and rigs, the gallery
//!   file, looking at objects and whole enroll/recognize episodes.
//!
//! Without the default `std` feature the crate is `no_std` and needs no allocator.
#![cfg_attr(not(any(test, feature = "std")), no_std)]

pub mod gallery;
pub mod geometry;
pub mod selection;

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
pub mod model;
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
