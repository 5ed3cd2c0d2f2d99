use std::process::ExitCode;

use clap::Parser;
use metaview_runtime::heap::CountingAllocator;
use metaview_runtime::process;

/// Counts, and for `device --heap-limit` caps, the heap.
#[global_allocator]
static HEAP: CountingAllocator = CountingAllocator::new();

fn main() -> ExitCode {
    process::install();
    if let Err(e) = process::check_thread_counts() {
        return process::exit_code(Err(anyhow::Error::from(e)));
    }
    let cli = metaview_firmware_sim::cli::Cli::parse();
    process::exit_code(metaview_firmware_sim::cli::run(cli, &HEAP))
}
