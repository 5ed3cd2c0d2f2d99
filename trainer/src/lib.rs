//! MetaView's offline meta-trainer on candle.
//!
//! - [`episode`]: N-way K-shot tasks, sampled as a pure function of a seed.
//! - [`model`]: the network (Conv4 encoder, move embedding, fusion, GRU cell, policy head) and
//!   its rollouts over the view grid.
//! - [`head`]: the per-task Proto-MAML classifier head and its closed-form adaptation steps.
//! - [`learner`]: the meta-training loss, evaluation, checkpoints, the optimizer.

pub mod config;
pub mod episode;
pub mod head;
pub mod learner;
pub mod model;
pub mod run;
