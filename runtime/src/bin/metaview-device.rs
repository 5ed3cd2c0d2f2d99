//! `metaview-device`: the runtime as a device runs it. `enroll`, `recognize`, `gallery` and
//! `bench` with the flags, gallery format and output of `metaview-runtime`, on the native engines
//! only: no tract, no ONNX parser, no datasets' evaluation. Built by
//!
//! ```sh
//! cargo build --release -p metaview-runtime --no-default-features --features device --bin metaview-device
//! ```

#[path = "../cli/mod.rs"]
mod cli;

fn main() -> std::process::ExitCode {
    cli::app::main()
}
