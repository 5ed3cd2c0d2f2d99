//! MetaView's offline meta-trainer on candle.
//!
//! - [`episode`]: N-way K-shot tasks (re-exported from the runtime, whose `eval` draws the same ones).
//! - [`model`]: the network (Conv4 encoder, move embedding, fusion, GRU cell, policy head) and
//!   its rollouts over the view grid.
//! - [`head`]: the per-task Proto-MAML classifier head and its closed-form adaptation steps.
//! - [`kernels`]: CPU ops candle lacks or gets wrong: the fused channel-major Conv-BatchNorm-ReLU-MaxPool
//!   path, tie-correct 2x2 max pooling.
//! - [`parallel`]: the tasks of a meta-batch or an evaluation on worker threads, in task order.
//! - [`plot`]: the run folder's accuracy and entropy curves as PNG.
//! - [`learner`]: the meta-training loss, evaluation, checkpoints, the optimizer.
//! - [`analysis`]: research diagnostics of walk choice (every walk scored, fixed walks, oracles).

pub mod analysis;
pub mod config;
pub mod head;
pub mod learner;
pub mod network;
pub mod parallel;
pub mod plot;
pub mod run;
pub mod training_ops;

pub use metaview_runtime::data::episode;
