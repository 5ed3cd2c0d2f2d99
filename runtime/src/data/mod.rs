//! The data layer: what the simulator writes and the trainer and the runtime's `eval` read.
//!
//! - [`dataset`]: the packed view-grid dataset format;
//! - [`split`]: class-level and instance-level splits for meta-learning;
//! - [`episode`]: N-way K-shot tasks, sampled as a pure function of a seed.

pub mod dataset;
pub mod episode;
pub mod split;
