use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use metaview_export::{add_weights, export_run, ExportOptions};
use metaview_runtime::dataset::ViewGridDataset;

/// Export a trained MetaView run as a model folder for the runtime: `perception.onnx` (one
/// glimpse, BatchNorm folded), `perception.weights` (the native engine's), `adaptation.safetensors`
/// and `manifest.json`. Every export is verified: tract and candle-onnx must agree with the
/// trainer's candle network on real views, and the native engine with tract, or nothing is
/// written.
#[derive(Debug, Parser)]
#[command(name = "metaview-export", version)]
struct Cli {
    /// The trainer's run folder (its config.toml and best.safetensors).
    #[arg(long, required_unless_present = "add_weights", requires = "out")]
    checkpoint: Option<PathBuf>,
    /// The model folder to write.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Instead of exporting a run: give the model folder DIR, exported before the weights file
    /// existed, its native weights file (made from its perception.onnx, verified against tract on
    /// --dataset's views, which is then required) and a version 2 manifest.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["checkpoint", "out"], requires = "dataset")]
    add_weights: Option<PathBuf>,
    /// Dataset of real views for the verification (default: the run's).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Glimpse steps compared in the verification against candle.
    #[arg(long, default_value_t = 256)]
    samples: usize,
    /// Glimpse steps compared between the native engine and tract.
    #[arg(long, default_value_t = 1024)]
    native_samples: usize,
    /// Largest allowed absolute difference of any output value.
    #[arg(long, default_value_t = 1e-4)]
    tolerance: f32,
    /// Softmax confidence below which the runtime answers "unknown" (0 = never).
    #[arg(long, default_value_t = 0.0)]
    unknown_below: f32,
}

fn fail(e: anyhow::Error) -> ExitCode {
    eprintln!("error: {e:#}");
    ExitCode::from(2)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let (Some(dir), Some(dataset)) = (&cli.add_weights, &cli.dataset) {
        let dataset = match ViewGridDataset::open(dataset) {
            Ok(d) => d,
            Err(e) => return fail(e.into()),
        };
        return match add_weights(dir, &dataset, cli.native_samples, cli.tolerance) {
            Ok(manifest) => match &manifest.native {
                Some(native) => {
                    println!(
                        "{}: {} ({} bytes, arena {} bytes) verified against tract on {} glimpse steps: max abs diff {:.2e}",
                        dir.display(),
                        native.file,
                        native.weights_bytes,
                        native.arena_bytes,
                        native.samples,
                        native.max_abs_diff_tract
                    );
                    ExitCode::SUCCESS
                }
                None => fail(anyhow::anyhow!("{}: the new manifest has no `native` section", dir.display())),
            },
            Err(e) => fail(e),
        };
    }
    let command = std::env::args()
        .enumerate()
        .map(|(i, a)| if i == 0 { "metaview-export".to_string() } else { a })
        .collect::<Vec<_>>()
        .join(" ");
    let (Some(run), Some(out)) = (cli.checkpoint, cli.out) else {
        return fail(anyhow::anyhow!(
            "--checkpoint RUN and --out DIR are both needed (or --add-weights DIR --dataset FILE)"
        ));
    };
    let options = ExportOptions {
        run,
        out,
        dataset: cli.dataset,
        samples: cli.samples,
        native_samples: cli.native_samples,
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
            if let Some(n) = &manifest.native {
                println!(
                    "native engine against tract on {} glimpse steps: max abs diff {:.2e}",
                    n.samples, n.max_abs_diff_tract
                );
            }
            eprintln!(
                "glimpse step, batch 1, same run: candle {:.0} us, tract {:.0} us ({:.2}x candle), candle-onnx {:.0} us",
                d.candle_us,
                d.tract_us,
                d.candle_us / d.tract_us,
                d.candle_onnx_us
            );
            ExitCode::SUCCESS
        }
        Err(e) => fail(e),
    }
}
