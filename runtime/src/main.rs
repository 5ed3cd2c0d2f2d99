//! `metaview-runtime`: the host's whole command line (enroll, recognize, gallery, eval, demo,
//! bench), with the native engines and tract. The commands live in `cli/` and are shared with the
//! device binary, `metaview-device` (`src/bin/metaview-device.rs`).

mod cli;

fn main() -> std::process::ExitCode {
    cli::app::main()
}
