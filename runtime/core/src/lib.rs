//! MetaView's device core: everything a microcontroller needs to enrol and recognise, `no_std` and
//! heap-free. Nothing in this crate uses `std` or `alloc`, and it depends on no host crate; the
//! host runtime (`metaview-runtime`: files, images, rigs, tract, the CLI) calls into it.
//!
//! - [`geometry`]: the view grid, camera poses and moves;
//! - [`gallery`]: enrolled objects, the adaptation step, the decision;
//! - [`selection`]: the one move-selection rule set (greedy with no revisit, random-unseen,
//!   largest, one-view), shared with the trainer;
//! - [`perception`]: the [`perception::PerceptionEngine`] trait and its small `Copy` error;
//! - [`native`]: the native perception engine, its weights format and kernels;
//! - [`walk`]: the observe, select, move loop.

#![cfg_attr(not(test), no_std)]

pub mod gallery;
pub mod geometry;
pub mod native;
pub mod perception;
pub mod selection;
pub mod walk;

pub use geometry::{GridError, GridSpec, Move, MoveSet, Pose, ViewSet};
