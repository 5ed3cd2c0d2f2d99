use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = metaview_firmware_sim::cli::Cli::parse();
    match metaview_firmware_sim::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
