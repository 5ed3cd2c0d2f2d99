use std::process::ExitCode;

use clap::Parser;
use metaview_runtime::heap::CountingAllocator;

/// Counts, and for `device --heap-limit` caps, the heap.
#[global_allocator]
static HEAP: CountingAllocator = CountingAllocator::new();

fn main() -> ExitCode {
    let cli = metaview_firmware_sim::cli::Cli::parse();
    match metaview_firmware_sim::cli::run(cli, &HEAP) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
