//! The `metaview-runtime` subcommands that live in files of their own.

pub mod bench;
