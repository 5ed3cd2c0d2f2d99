//! The command line of `metaview-runtime` and of `metaview-device` (one module tree, compiled into
//! each binary; without feature `tract` the commands that need tract or a dataset are left out).

pub mod app;
pub mod bench;
