use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use metaview_core::gallery::OpenSetScore;
use metaview_export::{
    add_int8, add_weights, calibrate_unknown, centre_head, export_run, CalibrationOptions, CentreOptions,
    ExportOptions, Int8Options,
};
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::data::episode::TaskShape;
use metaview_runtime::data::split::{ClassSplit, SplitPart};
use metaview_runtime::process::data_out;
use metaview_trainer::config::TrainConfig;

/// Export a trained MetaView run as a model folder for the runtime: `perception.onnx` (one
/// glimpse, BatchNorm folded), `perception.weights` (the native engine's), `adaptation.safetensors`
/// and `manifest.json`. Every export is verified: tract and candle-onnx must agree with the
/// trainer's candle network on real views, and the native engine with tract, or nothing is
/// written.
#[derive(Debug, Parser)]
#[command(name = "metaview-export", version)]
struct Cli {
    /// The trainer's run folder (its config.toml and best.safetensors).
    #[arg(long, required_unless_present_any = ["add_weights", "add_int8", "model", "centre"], requires = "out")]
    checkpoint: Option<PathBuf>,
    /// The model folder to write.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Instead of exporting a run: give the model folder DIR, exported before the weights file
    /// existed, its native weights file (made from its perception.onnx, verified against tract on
    /// --dataset's views, which is then required) and a version 2 manifest.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["checkpoint", "out"], requires = "dataset")]
    add_weights: Option<PathBuf>,
    /// Instead of exporting a run: give the model folder DIR (with native weights) the int8 form
    /// of them, `perception.int8.weights`: dense layers int8 per output row, their inputs int16
    /// with scales calibrated on --calibration-views views of --calibration-part of --dataset
    /// split by --split, verified against the f32 engine (--int8-tolerance). The model's id
    /// changes with its manifest.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["checkpoint", "out", "add_weights", "model"], requires_all = ["dataset", "split"])]
    add_int8: Option<PathBuf>,
    /// With --add-int8: quantise the convolutions as well (int8 filters, one scale per output
    /// channel, int8 inputs calibrated per block: weights element type 2), for CPUs
    /// with int8 dot products (AArch64 `sdot`; elsewhere they run the portable kernel).
    #[arg(long, requires = "add_int8")]
    int8_convolutions: bool,
    /// Instead of exporting a run: give the model folder DIR a centred head (SimpleShot's
    /// centring). The mean state of its walks over --centre-tasks tasks of --centre-part of
    /// --dataset split by --split is subtracted from every state before the head sees it, and the
    /// head is normalised (to the centred states' root mean square length, unless it was
    /// normalised already). The open-set score `support-cosine` stays of the states as walked, so
    /// its threshold holds; a confidence threshold would not, and is refused. The model's id
    /// changes with its manifest.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["checkpoint", "out", "add_weights", "add_int8", "model"], requires_all = ["dataset", "split"])]
    centre: Option<PathBuf>,
    /// With --centre: the split part whose tasks the mean is taken over (meta-train: the
    /// classes the network learned; never meta-test).
    #[arg(long, default_value = "meta-train", value_parser = SplitPart::parse)]
    centre_part: SplitPart,
    /// With --centre: tasks (5-way 1-shot, 5 queries per label: 30 walks each).
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    centre_tasks: u64,
    /// With --add-int8: calibration views.
    #[arg(long, default_value_t = 4096, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    calibration_views: u32,
    /// With --add-int8: the largest allowed absolute difference of any output against the f32
    /// engine [default: 0.05, with --int8-convolutions 0.3 (the shipped model: 0.20, and +0.01
    /// points on 1,000 meta-test tasks)].
    #[arg(long, value_parser = tolerance)]
    int8_tolerance: Option<f32>,
    /// Dataset of real views for the verification (default: the run's).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Glimpse steps compared in the verification against candle.
    #[arg(long, default_value_t = 256, value_parser = sample_count)]
    samples: usize,
    /// Glimpse steps compared between the native engine and tract.
    #[arg(long, default_value_t = 1024, value_parser = sample_count)]
    native_samples: usize,
    /// Largest allowed absolute difference of any output value.
    #[arg(long, default_value_t = 1e-4, value_parser = tolerance)]
    tolerance: f32,
    /// Softmax confidence below which the runtime answers "unknown" (0 = never).
    #[arg(long, default_value_t = 0.0, conflicts_with = "calibrate_unknown", value_parser = unknown_below)]
    unknown_below: f32,
    /// Calibrate the "unknown" threshold instead: the lowest confidence at which at most RATE
    /// (say 0.1) of objects in no gallery are accepted, measured on open-set tasks of
    /// --calibration-part of the dataset (the run's, or --dataset) split by the run's split (or
    /// --split). With --model DIR, calibrates an existing model folder: its id changes with its
    /// manifest, so galleries enrolled with it must be enrolled again.
    #[arg(long, value_name = "RATE", value_parser = false_accept_rate)]
    calibrate_unknown: Option<f64>,
    /// With --calibrate-unknown: the open-set score the threshold applies to, `confidence` (the
    /// chosen label's softmax probability) or `support-cosine` (the nearest enrolled object's
    /// cosine similarity).
    #[arg(long, default_value = "confidence", requires = "calibrate_unknown", value_parser = open_set_score)]
    unknown_score: OpenSetScore,
    /// With --calibrate-unknown: the model folder to calibrate (then --dataset and --split are
    /// needed).
    #[arg(long, value_name = "DIR", requires_all = ["calibrate_unknown", "dataset", "split"], conflicts_with_all = ["checkpoint", "out", "add_weights"])]
    model: Option<PathBuf>,
    /// Class split of the calibration (default: the run's split.json).
    #[arg(long)]
    split: Option<PathBuf>,
    #[arg(long, default_value = "meta-val", value_parser = SplitPart::parse)]
    calibration_part: SplitPart,
    /// Calibration tasks (5-way 1-shot, 5 queries per label).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    calibration_tasks: u64,
    /// Unknown classes per calibration task (the part needs 5 more classes than this).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    unknown_classes: u32,
}

/// Calibrates `dir`'s threshold on `dataset` split by `split` and says what it measured.
/// A verification's glimpse steps: 1 to 1,000,000 (0 would verify nothing).
fn sample_count(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(n) if (1..=1_000_000).contains(&n) => Ok(n),
        _ => Err(format!("`{text}`: a count of glimpse steps from 1 to 1000000")),
    }
}

/// A largest allowed difference: finite, above 0, at most 1.
fn tolerance(text: &str) -> Result<f32, String> {
    match text.parse::<f32>() {
        Ok(v) if v > 0.0 && v <= 1.0 => Ok(v),
        _ => Err(format!("`{text}`: a tolerance must be above 0 and at most 1")),
    }
}

/// A confidence threshold: from 0 (never "unknown") to below 1.
fn unknown_below(text: &str) -> Result<f32, String> {
    match text.parse::<f32>() {
        Ok(v) if (0.0..1.0).contains(&v) => Ok(v),
        _ => Err(format!("`{text}`: a confidence threshold must be at least 0 and below 1")),
    }
}

/// An open-set score by its name.
fn open_set_score(text: &str) -> Result<OpenSetScore, String> {
    OpenSetScore::from_name(text).ok_or_else(|| format!("`{text}`: the scores are confidence and support-cosine"))
}

/// A false-accept rate: above 0 and below 1.
fn false_accept_rate(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if v > 0.0 && v < 1.0 => Ok(v),
        _ => Err(format!("`{text}`: a false-accept rate must be above 0 and below 1")),
    }
}

fn calibrate(cli: &Cli, rate: f64, dir: &Path, dataset: &Path, split: &Path) -> anyhow::Result<()> {
    let dataset = std::sync::Arc::new(ViewGridDataset::open(dataset)?);
    let split = ClassSplit::load(split)?;
    let options = CalibrationOptions {
        false_accept_rate: rate,
        score: cli.unknown_score,
        tasks: cli.calibration_tasks,
        seed: 7,
        shape: TaskShape::default(),
        unknown_classes: cli.unknown_classes as usize,
        part: cli.calibration_part,
    };
    let manifest = calibrate_unknown(dir, dataset, &split, &options)?;
    if let Some(c) = &manifest.unknown_calibration {
        data_out().line(format_args!(
            "{}: unknown_below {:.4} of {} on {} {} tasks ({} unknown classes each): false accepts {:.2} % (target {:.2} %), \
             known accuracy {:.2} % (closed set {:.2} %), AUROC {:.3}",
            dir.display(),
            manifest.unknown_below,
            manifest.unknown_score.name(),
            c.tasks,
            c.part,
            c.unknown_classes,
            100.0 * c.false_accept_rate,
            100.0 * c.target_false_accept_rate,
            100.0 * c.known_accuracy,
            100.0 * c.closed_accuracy,
            c.auroc
        ))?;
    }
    Ok(())
}

fn main() -> ExitCode {
    metaview_runtime::process::install();
    let cli = Cli::parse();
    metaview_runtime::process::exit_code(run(&cli))
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    if cli.calibration_part == SplitPart::MetaTest && (cli.add_int8.is_some() || cli.calibrate_unknown.is_some()) {
        anyhow::bail!("--calibration-part meta-test: calibrating on the test classes would leak them into the model's figures; use meta-val or meta-train");
    }
    if let (Some(rate), Some(dir), Some(dataset), Some(split)) =
        (cli.calibrate_unknown, &cli.model, &cli.dataset, &cli.split)
    {
        return calibrate(cli, rate, dir, dataset, split);
    }
    if let (Some(dir), Some(dataset), Some(split)) = (&cli.centre, &cli.dataset, &cli.split) {
        if cli.centre_part == SplitPart::MetaTest {
            anyhow::bail!("--centre-part meta-test: a centre of the test classes would leak them into the model's figures; use meta-train");
        }
        let dataset = std::sync::Arc::new(ViewGridDataset::open(dataset)?);
        let split = ClassSplit::load(split)?;
        let options =
            CentreOptions { tasks: cli.centre_tasks, seed: 13, shape: TaskShape::default(), part: cli.centre_part };
        let (manifest, spread) = centre_head(dir, dataset, &split, &options)?;
        data_out().line(format_args!(
            "{}: centred on the mean state of {} {} tasks (root mean square spread {:.4}), head `{}`",
            dir.display(),
            options.tasks,
            options.part.key(),
            spread,
            manifest.adaptation.embedding
        ))?;
        return Ok(());
    }
    let mut out = data_out();
    if let (Some(dir), Some(dataset), Some(split)) = (&cli.add_int8, &cli.dataset, &cli.split) {
        let dataset = ViewGridDataset::open(dataset)?;
        let split = ClassSplit::load(split)?;
        let options = Int8Options {
            part: cli.calibration_part,
            views: cli.calibration_views as usize,
            seed: 11,
            samples: cli.native_samples,
            tolerance: cli.int8_tolerance.unwrap_or(if cli.int8_convolutions { 0.3 } else { 0.05 }),
            convolutions: cli.int8_convolutions,
        };
        let manifest = add_int8(dir, &dataset, &split, &options)?;
        let q = manifest.int8.as_ref().context("the new manifest has no `int8` section")?;
        out.line(format_args!(
            "{}: {} ({} bytes) calibrated on {} {} views, verified against the f32 engine on {} glimpse steps: max abs diff {:.2e}",
            dir.display(),
            q.file,
            q.weights_bytes,
            q.calibration_views,
            q.calibration_part,
            q.samples,
            q.max_abs_diff_f32
        ))?;
        return Ok(());
    }
    if let (Some(dir), Some(dataset)) = (&cli.add_weights, &cli.dataset) {
        let dataset = ViewGridDataset::open(dataset)?;
        let manifest = add_weights(dir, &dataset, cli.native_samples, cli.tolerance)?;
        let native = manifest
            .native
            .as_ref()
            .with_context(|| format!("{}: the new manifest has no `native` section", dir.display()))?;
        out.line(format_args!(
            "{}: {} ({} bytes, arena {} bytes) verified against tract on {} glimpse steps: max abs diff {:.2e}",
            dir.display(),
            native.file,
            native.weights_bytes,
            native.arena_bytes,
            native.samples,
            native.max_abs_diff_tract
        ))?;
        return Ok(());
    }
    let command = std::env::args_os()
        .enumerate()
        .map(|(i, a)| if i == 0 { "metaview-export".to_string() } else { a.to_string_lossy().into_owned() })
        .collect::<Vec<_>>()
        .join(" ");
    let (Some(run), Some(out_dir)) = (cli.checkpoint.clone(), cli.out.clone()) else {
        anyhow::bail!("--checkpoint RUN and --out DIR are both needed (or --add-weights DIR --dataset FILE)");
    };
    let options = ExportOptions {
        run,
        out: out_dir,
        dataset: cli.dataset.clone(),
        samples: cli.samples,
        native_samples: cli.native_samples,
        tolerance: cli.tolerance,
        unknown_below: cli.unknown_below,
        command,
    };
    let (manifest, d) = export_run(&options)?;
    let v = &manifest.verification;
    out.line(format_args!(
        "{}: verified on {} glimpse steps: max abs diff tract {:.2e}, candle-onnx {:.2e} (tolerance {:.0e})",
        options.out.display(),
        v.samples,
        v.max_abs_diff_tract,
        v.max_abs_diff_candle_onnx,
        v.tolerance
    ))?;
    if let Some(n) = &manifest.native {
        out.line(format_args!(
            "native engine against tract on {} glimpse steps: max abs diff {:.2e}",
            n.samples, n.max_abs_diff_tract
        ))?;
    }
    eprintln!(
        "glimpse step, batch 1, same run: candle {:.0} us, tract {:.0} us ({:.2}x candle), candle-onnx {:.0} us",
        d.candle_us,
        d.tract_us,
        d.candle_us / d.tract_us,
        d.candle_onnx_us
    );
    let Some(rate) = cli.calibrate_unknown else { return Ok(()) };
    let dataset = match cli.dataset.clone() {
        Some(d) => d,
        None => TrainConfig::load(Some(&options.run.join("config.toml")), &[])?.data.dataset,
    };
    let split = cli.split.clone().unwrap_or_else(|| options.run.join("split.json"));
    drop(out);
    calibrate(cli, rate, &options.out, &dataset, &split)
}
