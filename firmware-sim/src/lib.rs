//! MetaView's simulated world: meshes, a software renderer, view-grid datasets.
//!
//! - [`mesh`]: OBJ / OFF / STL loading, validation, unit-sphere and principal-axes normalisation.
//! - [`procedural`]: built-in object meshes (no data needed).
//! - [`occluder`]: a board beside the object that hides it from a sector of views.
//! - [`render`]: the rasterizer, one grayscale view from any camera pose.
//! - [`augment`]: augmented renders (jittered copies of meta-training meshes).
//! - [`catalog`]: mesh trees and the procedural set, rendered into datasets in parallel.
//! - [`coil`]: real turntable photographs (COIL-20 layout) into the same dataset format.
//! - [`sheet`]: contact sheets of view grids for people to look at.
//! - [`device`]: the firmware loop, simulated on two cores (camera and inference).
//! - [`cli`]: the `metaview-sim` command line.

pub mod augment;
pub mod catalog;
pub mod cli;
pub mod coil;
pub mod firmware;
pub mod mesh;
pub mod occluder;
pub mod procedural;
pub mod render;
pub mod rig;
pub mod sheet;
