//! MetaView runtime: the foundation every MetaView crate builds on.
//!
//! - [`geometry`]: the view grid, camera poses and moves. `no_std`, allocation-free.
//! - [`dataset`] (feature `std`): the packed view-grid dataset format that the simulator writes and
//!   the trainer and runtime read.
//! - [`split`] (feature `std`): class-level and instance-level splits for meta-learning.
//! - [`view`] (feature `std`): turning a photograph of any size and colour into a model view.
//! - [`atomic`] (feature `std`): atomic file writes, used by every file this project writes.
//!
//! Without the default `std` feature the crate is `no_std` and needs no allocator.
#![cfg_attr(not(any(test, feature = "std")), no_std)]

pub mod geometry;

#[cfg(feature = "std")]
pub mod atomic;
#[cfg(feature = "std")]
pub mod dataset;
#[cfg(feature = "std")]
pub mod split;
#[cfg(feature = "std")]
pub mod view;

pub use geometry::{GridError, GridSpec, Move, MoveSet, Pose, ViewSet};
