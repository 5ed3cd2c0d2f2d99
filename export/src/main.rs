use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use metaview_export::{export_run, ExportOptions};

/// Export a trained MetaView run as a model folder for the runtime: `perception.onnx` (one
/// glimpse, BatchNorm folded), `adaptation.safetensors` and `manifest.json`. Every export is
/// verified: tract and candle-onnx must agree with the trainer's candle network on real views,
/// or nothing is written.
#[derive(Debug, Parser)]
#[command(name = "metaview-export", version)]
struct Cli {
    /// The trainer's run folder (its config.toml and best.safetensors).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The model folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Dataset of real views for the verification (default: the run's).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Glimpse steps compared in the verification.
    #[arg(long, default_value_t = 256)]
    samples: usize,
    /// Largest allowed absolute difference of any output value.
    #[arg(long, default_value_t = 1e-4)]
    tolerance: f32,
    /// Softmax confidence below which the runtime answers "unknown" (0 = never).
    #[arg(long, default_value_t = 0.0)]
    unknown_below: f32,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let command = std::env::args()
        .enumerate()
        .map(|(i, a)| if i == 0 { "metaview-export".to_string() } else { a })
        .collect::<Vec<_>>()
        .join(" ");
    let options = ExportOptions {
        run: cli.checkpoint,
        out: cli.out,
        dataset: cli.dataset,
        samples: cli.samples,
        tolerance: cli.tolerance,
        unknown_below: cli.unknown_below,
        command,
    };
    match export_run(&options) {
        Ok((manifest, d)) => {
            let v = &manifest.verification;
            println!(
                "{}: verified on {} glimpse steps: max abs diff tract {:.2e}, candle-onnx {:.2e} (tolerance {:.0e})",
                options.out.display(),
                v.samples,
                v.max_abs_diff_tract,
                v.max_abs_diff_candle_onnx,
                v.tolerance
            );
            eprintln!(
                "glimpse step, batch 1, same run: candle {:.0} us, tract {:.0} us ({:.2}x candle), candle-onnx {:.0} us",
                d.candle_us,
                d.tract_us,
                d.candle_us / d.tract_us,
                d.candle_onnx_us
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("metaview-export: {e:#}");
            ExitCode::from(2)
        }
    }
}
