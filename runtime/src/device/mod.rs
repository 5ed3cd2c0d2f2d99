//! The device core: everything a microcontroller needs to enrol and recognise, `no_std` and
//! heap-free. Nothing in this folder uses `std` or `alloc`; the host-only parts of the crate
//! (files, images, rigs, tract) live beside it and call into it.
//!
//! - [`geometry`]: the view grid, camera poses and moves;
//! - [`gallery`]: enrolled objects, the adaptation step, the decision;
//! - [`selection`]: the one move-selection rule set (greedy with no revisit, random-unseen,
//!   largest, one-view), shared with the trainer;
//! - [`engine`]: the [`engine::PerceptionEngine`] trait and its small `Copy` error;
//! - [`native`]: the native perception engine, its weights format and kernels;
//! - [`walk`]: the observe, select, move loop.

pub mod engine;
pub mod gallery;
pub mod geometry;
pub mod native;
pub mod selection;
pub mod walk;
