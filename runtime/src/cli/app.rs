use std::path::{Path, PathBuf};
use std::process::ExitCode;
#[cfg(feature = "tract")]
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use metaview_core::native::{Kernels, Precision};
use metaview_core::selection::MovePolicy;
use metaview_core::{GridSpec, Pose};
use metaview_runtime::atomic::check_writable;
#[cfg(feature = "tract")]
use metaview_runtime::atomic::write_atomically;
#[cfg(feature = "tract")]
use metaview_runtime::data::dataset::ViewGridDataset;
#[cfg(feature = "tract")]
use metaview_runtime::data::episode::{TaskMode, TaskPool, TaskShape};
#[cfg(feature = "tract")]
use metaview_runtime::data::split::{ClassSplit, SplitPart};
use metaview_runtime::engine::{load_engine_with, EngineKind, PerceptionEngine};
use metaview_runtime::gallery_file::{load_gallery, new_gallery, save_gallery, GalleryLock};
use metaview_runtime::heap::CountingAllocator;
use metaview_runtime::model_folder::{KeepWeights, ModelBundle};
use metaview_runtime::process::{self, data_out, DataOut, StdoutError};
#[cfg(feature = "tract")]
use metaview_runtime::recognizer::{evaluate_open_set, policy_name};
use metaview_runtime::recognizer::{observe, Glimpse, Observation};
#[cfg(feature = "tract")]
use metaview_runtime::source::RigSource;
use metaview_runtime::source::{open_source, ViewSource};
use metaview_runtime::trace::{draw_trace, trace_png};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use super::bench;

/// `--policy`: the runtime's names of the move policies (the core's [`MovePolicy`]).
fn policy_parser() -> impl clap::builder::TypedValueParser<Value = MovePolicy> {
    use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
    PossibleValuesParser::new([
        PossibleValue::new("metaview")
            .help("The learned policy, greedy, never revisiting while an unseen view is reachable"),
        PossibleValue::new("random").help("A uniformly random move to an unseen view (RandomMultiView)"),
        PossibleValue::new("largest").help("The largest move every time (LargestMultiView)"),
        PossibleValue::new("one-view").help("A single glimpse (RandomOneView)"),
    ])
    .try_map(|name| name.parse::<MovePolicy>())
}

/// Counts the heap, for the benchmark's allocations per glimpse.
#[global_allocator]
static HEAP: CountingAllocator = CountingAllocator::new();

/// MetaView's on-device runtime: enroll a few objects from a camera, then recognize objects by
/// choosing where to look next. Data goes to stdout, progress and diagnostics to stderr.
#[derive(Debug, Parser)]
#[command(name = env!("CARGO_BIN_NAME"), version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, clap::Args)]
struct Common {
    /// Model folder (manifest.json, perception.onnx, adaptation.safetensors).
    #[arg(long, default_value = "models/default")]
    model: PathBuf,
    /// Start pose `E,A` (elevation and azimuth grid indices) for sources that do not report their
    /// pose (grid:, dataset:, -).
    #[arg(long, default_value = "2,0", value_parser = parse_pose_indices)]
    start: (usize, usize),
    /// Seconds to wait for a rig driver's answer (finite, above 0, at most a day).
    #[arg(long, default_value_t = 10.0, value_parser = parse_timeout)]
    rig_timeout: f64,
    #[command(flatten)]
    engine: EngineArg,
}

#[derive(Debug, Clone, Copy, clap::Args)]
struct EngineArg {
    /// Which engine runs the network: the native engine of the device core (f32, or with int8
    /// dense layers where the model has `perception.int8.weights`), or tract on perception.onnx.
    /// Default: native where the model has a weights file, else tract.
    #[arg(long, value_enum)]
    engine: Option<EngineKind>,
}

impl EngineArg {
    /// Says on stderr when the default falls back to tract.
    fn note_fallback(&self, bundle: &ModelBundle) {
        if self.engine.is_none() && bundle.weights.is_none() {
            eprintln!("note: {} has no native weights file; the tract engine runs it", bundle.dir.display());
        }
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Look at support objects (T glimpses each, steered by the policy), adapt, and save the
    /// gallery.
    Enroll {
        #[command(flatten)]
        common: Common,
        /// A support object: its label and source (grid:DIR, dataset:FILE#OBJECT, rig:COMMAND or
        /// -); repeat a label for K shots of it.
        #[arg(long = "object", value_name = "NAME=SOURCE", required = true)]
        objects: Vec<String>,
        /// Gallery file to write.
        #[arg(long)]
        gallery: PathBuf,
        /// Extend the existing gallery (re-adapting over all its objects) instead of replacing it.
        #[arg(long)]
        add: bool,
    },
    /// T glimpses of the object in front of a source, moved by the model's policy, then its
    /// label. JSON lines on stdout: each glimpse, then the decision.
    Recognize {
        #[command(flatten)]
        common: Common,
        #[arg(long)]
        gallery: PathBuf,
        /// grid:DIR, dataset:FILE#OBJECT, rig:COMMAND or - (encoded frames on stdin).
        #[arg(long)]
        source: String,
        /// How to choose moves (default: the model's own, its manifest's `policy`: metaview, or
        /// random for a recognizer trained on random walks).
        #[arg(long, value_parser = policy_parser())]
        policy: Option<MovePolicy>,
        /// Human-readable output instead of JSON lines.
        #[arg(long)]
        pretty: bool,
        /// Draw the view grid with the views seen, numbered in order, as a PNG. `-` writes the
        /// PNG to stdout; the JSON lines (or --pretty text) then go to stderr.
        #[arg(long)]
        trace: Option<PathBuf>,
    },
    /// List or edit a gallery.
    Gallery {
        #[command(subcommand)]
        action: GalleryAction,
    },
    /// Run whole enroll/recognize episodes on a dataset's tasks and print the accuracy with a 95%
    /// confidence interval.
    #[cfg(feature = "tract")]
    Eval(EvalArgs),
    /// Measure the runtime's parts on this machine (median of repetitions): frame conversion, one
    /// glimpse of the network, the adaptation step, the decision.
    Bench {
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        /// Repetitions per measurement.
        #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
        repeat: u32,
        /// The engine of the enrolment, recognition and throughput measurements (the glimpse is
        /// measured on every engine).
        #[command(flatten)]
        engine: EngineArg,
        /// One JSON object on stdout instead of a table.
        #[arg(long)]
        json: bool,
        /// Also time tract's glimpse (`tract_glimpse_us`, `tract_over_native`). Without it tract
        /// runs only where it is the chosen engine (--engine tract, or a model with no native
        /// weights).
        #[cfg(feature = "tract")]
        #[arg(long)]
        tract: bool,
        /// Only run this many glimpses of --engine and exit (for instruction counts under
        /// `valgrind --tool=callgrind`, see bench/device.sh).
        #[arg(long, hide = true, value_name = "N")]
        glimpses_only: Option<u32>,
        /// With --glimpses-only: the native engine on the portable kernels, not the host's
        /// fastest (their instruction counts beside the SIMD ones, bench/aarch64-counts.sh).
        #[arg(long, hide = true, requires = "glimpses_only")]
        portable_kernels: bool,
        /// Only convert the benchmark's 640 x 480 JPEG frame to a view this many times and exit
        /// (instruction counts of the frame path under callgrind).
        #[arg(long, hide = true, value_name = "N", conflicts_with = "glimpses_only")]
        jpeg_frames_only: Option<u32>,
    },
    /// Enroll procedural objects through the simulated rig (`metaview-sim rig`) and recognize
    /// new objects of their classes, printing what happens.
    #[cfg(feature = "tract")]
    Demo {
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        /// The simulator binary (default: `metaview-sim` beside this binary).
        #[arg(long)]
        sim: Option<PathBuf>,
        /// New objects recognized per class.
        #[arg(long, default_value_t = 2)]
        queries: u32,
        /// Seed of the start views.
        #[arg(long, default_value_t = 7)]
        seed: u64,
    },
}

#[derive(Debug, Subcommand)]
enum GalleryAction {
    /// Print the labels and how many objects each has.
    List {
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[arg(long)]
        gallery: PathBuf,
    },
    /// Remove a label and all its objects.
    Remove {
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[arg(long)]
        gallery: PathBuf,
        name: String,
    },
}

#[cfg(feature = "tract")]
#[derive(Debug, clap::Args)]
struct EvalArgs {
    #[arg(long, default_value = "models/default")]
    model: PathBuf,
    /// View-grid dataset.
    #[arg(long)]
    dataset: PathBuf,
    /// Class split (JSON); tasks use the classes of `--part`. Default: every class.
    #[arg(long)]
    split: Option<PathBuf>,
    #[arg(long, default_value = "meta-test", value_parser = SplitPart::parse)]
    part: SplitPart,
    #[arg(long, value_enum, default_value = "category")]
    mode: TaskMode,
    /// Labels per task (2 to 64).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(2..=64))]
    way: u32,
    /// Support objects per label (1 to 256).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=256))]
    shot: u32,
    /// Queries per label (1 to 256).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=256))]
    query: u32,
    /// Tasks (1 to 1,000,000).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    tasks: u64,
    /// How to choose moves (default: the model's own, its manifest's `policy`).
    #[arg(long, value_parser = policy_parser())]
    policy: Option<MovePolicy>,
    /// Seed of the task stream (the trainer's `eval --seed` gives the same tasks).
    #[arg(long, default_value_t = 2024)]
    seed: u64,
    #[arg(long)]
    json: bool,
    /// Open set: after each task's queries, recognise `query` objects of each of K further
    /// classes of the part, which are in no gallery, and report how well the model's open-set
    /// score (its `unknown_score`) tells them apart (AUROC; each score's AUROC beside it), and the
    /// known accuracy and false-accept rate at the model's `unknown_below` and at a 10 %
    /// false-accept rate. The closed-set accuracy is unchanged.
    #[arg(long, value_name = "K", value_parser = clap::value_parser!(u32).range(1..=64))]
    open_set: Option<u32>,
    /// With --open-set: write the ROC curve (false-accept rate, known queries accepted) as CSV.
    #[arg(long, requires = "open_set")]
    roc: Option<PathBuf>,
    #[command(flatten)]
    engine: EngineArg,
    /// Also run the same tasks (closed set) with this engine and report its accuracy beside
    /// --engine's, and the difference: `--engine native-int8 --compare-with native` states what
    /// int8 costs.
    #[arg(long, value_enum, value_name = "ENGINE")]
    compare_with: Option<EngineKind>,
}

fn parse_timeout(text: &str) -> Result<f64, String> {
    let v: f64 = text.parse().map_err(|_| format!("`{text}` is not a number of seconds"))?;
    if !(v.is_finite() && v > 0.0 && v <= 86_400.0) {
        return Err(format!("{v} seconds: a rig timeout must be finite, above 0 and at most 86400"));
    }
    Ok(v)
}

fn parse_pose_indices(text: &str) -> Result<(usize, usize), String> {
    let (e, a) = text.split_once(',').ok_or("expected E,A")?;
    Ok((e.trim().parse().map_err(|_| "bad elevation index")?, a.trim().parse().map_err(|_| "bad azimuth index")?))
}

fn start_pose(grid: &GridSpec, (e, a): (usize, usize)) -> Result<Pose> {
    grid.pose(e, a).with_context(|| format!("start pose {e},{a}"))
}

/// Milliseconds to the microsecond, for output.
fn round_ms(ms: f64) -> f64 {
    (ms * 1e3).round() / 1e3
}

fn glimpse_line(object: Option<&str>, step: usize, g: &Glimpse) -> serde_json::Value {
    json!({"event": "glimpse", "object": object, "step": step, "pose": [g.pose.0, g.pose.1],
           "elevation_deg": g.elevation_deg, "azimuth_deg": g.azimuth_deg, "moved": g.moved.map(|m| [m.0, m.1]),
           "capture_ms": round_ms(g.capture_ms), "network_ms": round_ms(g.network_ms)})
}

struct Runtime {
    bundle: ModelBundle,
    engine: Box<dyn PerceptionEngine>,
    kind: EngineKind,
}

impl Runtime {
    fn load(model: &Path, requested: EngineArg) -> Result<Runtime> {
        Self::load_on(model, requested, None)
    }

    /// [`Runtime::load`] with the native engines on `kernels` (default: the host's).
    fn load_on(model: &Path, requested: EngineArg, kernels: Option<Kernels>) -> Result<Runtime> {
        // Only the weights the engine runs are kept (the default engine is native with f32).
        let keep = match requested.engine {
            None | Some(EngineKind::Native) => KeepWeights::Only(Precision::F32),
            Some(EngineKind::NativeInt8) => KeepWeights::Only(Precision::Int8Dense),
            Some(EngineKind::Tract) => KeepWeights::Neither,
        };
        Self::load_with(model, requested, keep, kernels)
    }

    /// The model keeping the weights `keep` says, its engine the one `requested`, the native
    /// engines on `kernels` (default: the host's).
    fn load_with(model: &Path, requested: EngineArg, keep: KeepWeights, kernels: Option<Kernels>) -> Result<Runtime> {
        let bundle = ModelBundle::load_keeping(model, keep)?;
        let (engine, kind) = load_engine_with(&bundle, requested.engine, kernels)?;
        requested.note_fallback(&bundle);
        Ok(Runtime { bundle, engine, kind })
    }

    fn look(
        &mut self,
        spec: &str,
        common_start: Pose,
        timeout: Duration,
        policy: MovePolicy,
        rng: &mut ChaCha8Rng,
        report: impl FnMut(usize, &Glimpse),
    ) -> Result<Observation> {
        let source = open_source(spec, self.bundle.grid, common_start, timeout)?;
        self.look_at(source, policy, rng, report)
    }

    fn look_at(
        &mut self,
        mut source: Box<dyn ViewSource>,
        policy: MovePolicy,
        rng: &mut ChaCha8Rng,
        mut report: impl FnMut(usize, &Glimpse),
    ) -> Result<Observation> {
        let mut step = 0;
        let seen = observe(&self.bundle, self.engine.as_mut(), source.as_mut(), policy, rng, |g| {
            report(step, g);
            step += 1;
        })?;
        Ok(seen)
    }
}

/// How long a gallery writer waits for another one to finish.
const LOCK_WAIT: Duration = Duration::from_secs(60);

fn enroll(common: Common, objects: Vec<String>, gallery_path: PathBuf, add: bool) -> Result<()> {
    let mut rt = Runtime::load(&common.model, common.engine)?;
    let start = start_pose(&rt.bundle.grid, common.start)?;
    let timeout = Duration::from_secs_f64(common.rig_timeout);
    let (id, hidden) = (rt.bundle.id.clone(), rt.bundle.manifest.hidden);
    let adaptation = rt.bundle.adaptation.clone();
    let load = || load_gallery(&gallery_path, &id, hidden, adaptation.head());
    // Everything that can be refused is refused before the camera moves: the gallery's path
    // (a folder, a device node, a folder that takes no file), the labels and the capacity (a
    // dry run of the enrolment), and with --add the gallery itself.
    check_writable(&gallery_path).with_context(|| format!("--gallery {}", gallery_path.display()))?;
    let mut specs = Vec::with_capacity(objects.len());
    let mut dry_run = if add { load()? } else { new_gallery(hidden) };
    for spec in &objects {
        let (name, source) =
            spec.split_once('=').with_context(|| format!("--object `{spec}`: expected NAME=SOURCE"))?;
        dry_run.enroll(name, &vec![0.0; hidden]).with_context(|| format!("--object `{spec}`"))?;
        specs.push((name, source));
    }
    drop(dry_run);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut out = data_out();
    let mut seen = Vec::with_capacity(objects.len());
    for (name, source) in specs {
        let observation = rt.look(source, start, timeout, rt.bundle.manifest.policy, &mut rng, |step, g| {
            // Data for whoever reads; a closed stdout does not stop the enrolment.
            let _ = out.line(glimpse_line(Some(name), step, g));
        })?;
        eprintln!("looked at `{name}` through {source}");
        seen.push((name, observation.embedding));
    }
    // Held from before the gallery is read until the new one is in place, and only then (the
    // looks above may take an operator minutes): overlapping writers wait their turn instead of
    // losing each other's objects.
    let _lock = GalleryLock::acquire(&gallery_path, LOCK_WAIT)?;
    let mut gallery = if add { load()? } else { new_gallery(hidden) };
    for (name, embedding) in &seen {
        gallery.enroll(name, embedding).with_context(|| format!("enrolling `{name}`"))?;
    }
    gallery.adapt(rt.bundle.head())?;
    save_gallery(&gallery, &rt.bundle.id, &gallery_path)?;
    // The commit is said on stderr too, so a closed or failing stdout can neither hide it nor
    // turn it into a failure (a retry would enrol the same shots twice).
    let labels: Vec<&str> = gallery.labels().iter().map(|l| l.as_str()).collect();
    eprintln!("saved {}: {} objects, labels {}", gallery_path.display(), gallery.len(), labels.join(", "));
    let line =
        json!({"event": "gallery", "file": gallery_path.to_string_lossy(), "objects": gallery.len(), "labels": labels});
    match out.line(line) {
        Ok(()) | Err(StdoutError::Closed) => {}
        Err(e) => eprintln!("note: the gallery is saved; {e}"),
    }
    Ok(())
}

/// The moves of `--policy`, or the model's own; a policy head the model never trained is refused.
fn walk_policy(rt: &Runtime, asked: Option<MovePolicy>) -> Result<MovePolicy> {
    rt.bundle.manifest.walk_policy(asked).with_context(|| format!("--policy, model {}", rt.bundle.dir.display()))
}

fn recognize(
    common: Common,
    gallery_path: PathBuf,
    source: String,
    policy: Option<MovePolicy>,
    pretty: bool,
    trace: Option<PathBuf>,
) -> Result<()> {
    let mut rt = Runtime::load(&common.model, common.engine)?;
    let policy = walk_policy(&rt, policy)?;
    let start = start_pose(&rt.bundle.grid, common.start)?;
    let gallery = load_gallery(&gallery_path, &rt.bundle.id, rt.bundle.manifest.hidden, rt.bundle.head())?;
    if gallery.is_empty() {
        bail!("{}: the gallery is empty; enroll objects first", gallery_path.display());
    }
    // `--trace -` streams the PNG on stdout; the events then go to stderr.
    let trace_to_stdout = trace.as_deref() == Some(Path::new("-"));
    if let Some(path) = trace.as_ref().filter(|_| !trace_to_stdout) {
        check_writable(path).with_context(|| format!("--trace {}", path.display()))?;
    }
    let clock = Instant::now();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut out = data_out();
    let say = |out: &mut DataOut, text: String| -> Result<(), StdoutError> {
        if trace_to_stdout {
            eprintln!("{text}");
            Ok(())
        } else {
            out.line(text)
        }
    };
    let mut closed = None;
    let seen = rt.look(&source, start, Duration::from_secs_f64(common.rig_timeout), policy, &mut rng, |step, g| {
        let text = if pretty {
            let moved = g.moved.map(|m| format!("after move ({:+}, {:+}) ", m.0, m.1)).unwrap_or_default();
            format!(
                "glimpse {}: {moved}at elevation {} deg, azimuth {} deg ({:.1} ms network)",
                step + 1,
                g.elevation_deg,
                g.azimuth_deg,
                g.network_ms
            )
        } else {
            glimpse_line(None, step, g).to_string()
        };
        if let Err(e) = say(&mut out, text) {
            closed.get_or_insert(e);
        }
    })?;
    if let Some(e) = closed {
        return Err(e.into());
    }
    let mut scores = vec![0f32; gallery.labels().len()];
    let decision = gallery.classify(&seen.embedding, rt.bundle.manifest.unknown_rule(), &mut scores)?;
    let label = gallery.labels()[decision.class].as_str();
    let total_ms = clock.elapsed().as_secs_f64() * 1e3;
    if pretty {
        let answer = if decision.known { label.to_string() } else { format!("unknown (closest: {label})") };
        say(
            &mut out,
            format!(
                "=> {answer}, confidence {:.1}%, nearest enrolled cosine {:.3} ({total_ms:.1} ms in all)",
                100.0 * decision.confidence,
                decision.support_cosine
            ),
        )?;
    } else {
        let all: serde_json::Map<String, serde_json::Value> =
            gallery.labels().iter().zip(&scores).map(|(l, &p)| (l.to_string(), json!(p))).collect();
        let line = json!({"event": "decision", "label": if decision.known { Some(label) } else { None }, "closest": label,
            "confidence": decision.confidence, "support_cosine": decision.support_cosine, "known": decision.known,
            "scores": all, "total_ms": round_ms(total_ms)});
        say(&mut out, line.to_string())?;
    }
    match trace {
        Some(_) if trace_to_stdout => out.bytes(&trace_png(&rt.bundle.grid, &seen)?)?,
        Some(path) => {
            draw_trace(&rt.bundle.grid, &seen, &path).with_context(|| format!("--trace {}", path.display()))?;
            eprintln!("trace written to {}", path.display());
        }
        None => {}
    }
    Ok(())
}

fn gallery_action(action: GalleryAction) -> Result<()> {
    match action {
        GalleryAction::List { model, gallery } => {
            let bundle = ModelBundle::load_keeping(&model, KeepWeights::Neither)?;
            let g = load_gallery(&gallery, &bundle.id, bundle.manifest.hidden, bundle.head())?;
            let mut out = data_out();
            for (c, label) in g.labels().iter().enumerate() {
                let n = g.objects().iter().filter(|o| o.class == c).count();
                out.line(format_args!("{label}\t{n}"))?;
            }
        }
        GalleryAction::Remove { model, gallery, name } => {
            let bundle = ModelBundle::load_keeping(&model, KeepWeights::Neither)?;
            let _lock = GalleryLock::acquire(&gallery, LOCK_WAIT)?;
            let mut g = load_gallery(&gallery, &bundle.id, bundle.manifest.hidden, bundle.head())?;
            let removed = g.remove(&name);
            if removed == 0 {
                bail!("{}: no label `{name}`", gallery.display());
            }
            if !g.is_empty() {
                g.adapt(bundle.head())?;
            }
            save_gallery(&g, &bundle.id, &gallery)?;
            eprintln!("removed `{name}` ({removed} objects)");
        }
    }
    Ok(())
}

#[cfg(feature = "tract")]
fn eval(args: EvalArgs) -> Result<()> {
    if let Some(path) = &args.roc {
        check_writable(path).with_context(|| format!("--roc {}", path.display()))?;
    }
    // --compare-with runs a second engine on the same bundle: every weights file is kept.
    let mut rt = Runtime::load_with(&args.model, args.engine, KeepWeights::All, None)?;
    let policy = walk_policy(&rt, args.policy)?;
    let dataset = Arc::new(ViewGridDataset::open(&args.dataset)?);
    if *dataset.grid() != rt.bundle.grid {
        bail!("{}: grid {} is not the model's {}", args.dataset.display(), dataset.grid(), rt.bundle.grid);
    }
    if dataset.image_size() != rt.bundle.manifest.image.size {
        let (found, size) = (dataset.image_size(), rt.bundle.manifest.image.size);
        bail!("{}: its views are {found} x {found} pixels, the model's are {size} x {size}", args.dataset.display());
    }
    let classes: Vec<usize> = match &args.split {
        Some(path) => ClassSplit::load(path)?.class_indices(&dataset, args.part)?,
        None => (0..dataset.classes().len()).collect(),
    };
    let shape =
        TaskShape { mode: args.mode, way: args.way as usize, shot: args.shot as usize, query: args.query as usize };
    let pool = TaskPool::new(&dataset, &classes, shape).with_context(|| args.dataset.display().to_string())?;
    let clock = Instant::now();
    let unknown_classes = args.open_set.unwrap_or(0) as usize;
    let (result, scores) = evaluate_open_set(
        &rt.bundle,
        rt.engine.as_mut(),
        dataset.clone(),
        &pool,
        args.tasks,
        args.seed,
        policy,
        unknown_classes,
    )?;
    let open_set = args.open_set.map(|_| scores.report(unknown_classes, rt.bundle.manifest.unknown_rule()));
    let compared = match args.compare_with {
        None => None,
        Some(kind) => {
            let (mut engine, _) = load_engine_with(&rt.bundle, Some(kind), None)?;
            let (other, _) = evaluate_open_set(
                &rt.bundle,
                engine.as_mut(),
                dataset.clone(),
                &pool,
                args.tasks,
                args.seed,
                policy,
                0,
            )?;
            Some((kind, other))
        }
    };
    if let Some(path) = &args.roc {
        let mut csv = String::from("false_accept_rate,known_accepted\n");
        for (far, accepted) in scores.roc(rt.bundle.manifest.unknown_score) {
            csv.push_str(&format!("{far:.6},{accepted:.6}\n"));
        }
        write_atomically(path, csv.as_bytes()).with_context(|| format!("--roc {}", path.display()))?;
    }
    let mut out = data_out();
    if args.json {
        let mut value = serde_json::to_value(&result)?;
        value["engine"] = json!(rt.kind);
        if let Some(report) = &open_set {
            value["open_set"] = serde_json::to_value(report)?;
        }
        if let Some((kind, other)) = &compared {
            value["compare"] = json!({"engine": kind, "accuracy": other.accuracy, "ci95": other.ci95,
                                      "difference": result.accuracy - other.accuracy});
        }
        out.line(format_args!("{}", serde_json::to_string(&value)?))?;
    } else {
        out.line(format_args!(
            "{:?} {}-way {}-shot, policy {}, {:?} engine: {:.2} +- {:.2} % over {} tasks ({:.3} ms per glimpse, {:.1} s)",
            args.mode,
            args.way,
            args.shot,
            policy_name(policy),
            rt.kind,
            100.0 * result.accuracy,
            100.0 * result.ci95,
            result.tasks,
            result.network_ms_per_glimpse,
            clock.elapsed().as_secs_f64()
        ))?;
        if let Some((kind, other)) = &compared {
            out.line(format_args!(
                "the same tasks, {kind:?} engine: {:.2} +- {:.2} %; {:?} minus {kind:?}: {:+.2} points",
                100.0 * other.accuracy,
                100.0 * other.ci95,
                rt.kind,
                100.0 * (result.accuracy - other.accuracy)
            ))?;
        }
        if let Some(r) = &open_set {
            out.line(format_args!(
                "open set, {} unknown classes per task ({} known, {} unknown queries): AUROC {:.3} by {} \
                 (by confidence {:.3}, by nearest-support cosine {:.3}); at unknown_below {}: known accuracy {:.2} %, false accepts {:.2} %; \
                 at 10 % false accepts (threshold {:.4}): known accuracy {:.2} % (closed set {:.2} %)",
                r.unknown_classes,
                r.known_queries,
                r.unknown_queries,
                r.auroc,
                r.score,
                r.auroc_confidence,
                r.auroc_nearest_support_cosine,
                r.threshold,
                100.0 * r.known_accuracy,
                100.0 * r.false_accept_rate,
                r.threshold_at_10pct,
                100.0 * r.known_accuracy_at_10pct,
                100.0 * r.closed_accuracy
            ))?;
        }
    }
    Ok(())
}

#[cfg(feature = "tract")]
fn demo(model: PathBuf, sim: Option<PathBuf>, queries: u32, seed: u64) -> Result<()> {
    let sim = match sim {
        Some(p) => p,
        None => std::env::current_exe()?.with_file_name("metaview-sim"),
    };
    if !sim.exists() {
        bail!("{}: the simulator is not built (run `cargo build --release` first, or pass --sim)", sim.display());
    }
    let mut rt = Runtime::load(&model, EngineArg { engine: None })?;
    let grid = rt.bundle.grid;
    let m = &rt.bundle.manifest;
    let policy = m.policy;
    let mut out = data_out();
    out.line(format_args!(
        "model {}: {} glimpses on a {} grid, {} moves, trained by `{}`, run by the {:?} engine",
        model.display(),
        m.glimpses,
        grid,
        rt.bundle.moves.len(),
        m.producer.run,
        rt.kind
    ))?;
    let classes = ["bottle", "chair", "lamp", "mug", "table"];
    let timeout = Duration::from_secs(30);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let start_of = |rng: &mut ChaCha8Rng| {
        use rand::Rng;
        grid.pose_at(rng.random_range(0..grid.view_count())).expect("index below count")
    };
    // The simulator's rig, started with an argument vector: no shell sees the path.
    let rig = |class: &str, instance: u32, start: Pose| -> Result<Box<dyn ViewSource>> {
        let args = [
            "rig".into(),
            "--procedural".into(),
            format!("{class}:{instance}").into(),
            "--start".into(),
            format!("{},{}", start.elevation, start.azimuth).into(),
        ];
        Ok(Box::new(RigSource::spawn_program(&sim, &args, grid, timeout)?))
    };
    let describe = |g: &Glimpse| format!("({:+.0},{:.0})", g.elevation_deg, g.azimuth_deg);
    let mut gallery = new_gallery(m.hidden);
    out.line(format_args!("\nenrolling one object of each class through the simulated turntable rig:"))?;
    for class in classes {
        let start = start_of(&mut rng);
        let mut path = Vec::new();
        let seen = rt.look_at(rig(class, 0, start)?, policy, &mut rng, |_, g| path.push(describe(g)))?;
        gallery.enroll(class, &seen.embedding)?;
        out.line(format_args!("  {class:<7} views (elevation, azimuth) {}", path.join(" -> ")))?;
    }
    gallery.adapt(rt.bundle.head())?;
    out.line(format_args!("\nrecognizing {queries} new objects of each class from random start views:"))?;
    let mut correct = 0;
    let mut total = 0;
    let mut scores = vec![0f32; classes.len()];
    for class in classes {
        for instance in 1..=queries {
            let start = start_of(&mut rng);
            let mut path = Vec::new();
            let clock = Instant::now();
            let seen = rt.look_at(rig(class, instance, start)?, policy, &mut rng, |_, g| path.push(describe(g)))?;
            let d = gallery.classify(&seen.embedding, metaview_core::gallery::UnknownRule::ACCEPT_ALL, &mut scores)?;
            let answer = gallery.labels()[d.class].as_str();
            correct += usize::from(answer == class);
            total += 1;
            out.line(format_args!(
                "  {class:<7} #{instance}: {} => {answer} ({:.0}%) {} [{:.0} ms]",
                path.join(" -> "),
                100.0 * d.confidence,
                if answer == class { "right" } else { "wrong" },
                clock.elapsed().as_secs_f64() * 1e3
            ))?;
        }
    }
    out.line(format_args!(
        "\n{correct} of {total} recognized ({:.0}%; chance {:.0}%)",
        100.0 * correct as f64 / total as f64,
        100.0 / classes.len() as f64
    ))?;
    Ok(())
}

fn bench_glimpses(model: PathBuf, engine: EngineArg, n: u32, portable: bool) -> Result<()> {
    let kernels = if portable { Kernels::PORTABLE } else { metaview_runtime::engine::host_kernels() };
    let mut rt = Runtime::load_on(&model, engine, Some(kernels))?;
    if portable && rt.kind == EngineKind::Tract {
        bail!("--portable-kernels: only the native engines have kernels to choose");
    }
    let (h, m, s) = (rt.bundle.manifest.hidden, rt.bundle.moves.len(), rt.bundle.manifest.image.size);
    let view: Vec<f32> = (0..s * s).map(|i| (i % 13) as f32 / 13.0).collect();
    let (mut state, mut logits) = (vec![0.1f32; h], vec![0f32; m]);
    let clock = Instant::now();
    for i in 0..n as usize {
        rt.engine.step(&view, i % m, &mut state, &mut logits)?;
    }
    let mut out = data_out();
    out.line(format_args!(
        "{} glimpses ({:?} engine, {} kernels): {:.1} us each",
        n,
        rt.kind,
        kernels.name(),
        clock.elapsed().as_secs_f64() * 1e6 / n.max(1) as f64
    ))?;
    Ok(())
}

fn bench_jpeg_frames(model: PathBuf, n: u32) -> Result<()> {
    let size = ModelBundle::load_keeping(&model, KeepWeights::Neither)?.manifest.image.size as u32;
    let jpeg = bench::encoded_test_frame(image::ImageFormat::Jpeg)?;
    let clock = Instant::now();
    for _ in 0..n {
        std::hint::black_box(metaview_runtime::view::decode_to_view(&jpeg, size)?);
    }
    let each = clock.elapsed().as_secs_f64() * 1e6 / n.max(1) as f64;
    data_out()
        .line(format_args!("{n} JPEG frames of {} bytes to {size} x {size} views: {each:.1} us each", jpeg.len()))?;
    Ok(())
}

fn bench(model: PathBuf, repeat: usize, engine: EngineArg, as_json: bool, tract: bool) -> Result<()> {
    let bundle = ModelBundle::load(&model)?;
    engine.note_fallback(&bundle);
    let report = bench::run(&bundle, repeat, engine.engine, tract, &HEAP)?;
    let mut out = data_out();
    if as_json {
        out.line(format_args!("{}", serde_json::to_string(&report)?))?;
        return Ok(());
    }
    out.line(format_args!("| measurement | median | p10 | p90 |"))?;
    out.line(format_args!("|---|---:|---:|---:|"))?;
    let fields = report.as_object().context("the benchmark report is not a JSON object")?;
    for (key, value) in fields {
        if key.ends_with("_p10") || key.ends_with("_p90") {
            continue;
        }
        let spread = |q: &str| fields.get(&format!("{key}_{q}")).map(|v| v.to_string()).unwrap_or_default();
        out.line(format_args!("| {key} | {value} | {} | {} |", spread("p10"), spread("p90")))?;
    }
    Ok(())
}

pub fn main() -> ExitCode {
    process::install();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Enroll { common, objects, gallery, add } => enroll(common, objects, gallery, add),
        Command::Recognize { common, gallery, source, policy, pretty, trace } => {
            recognize(common, gallery, source, policy, pretty, trace)
        }
        Command::Gallery { action } => gallery_action(action),
        #[cfg(feature = "tract")]
        Command::Eval(args) => eval(args),
        #[cfg(feature = "tract")]
        Command::Demo { model, sim, queries, seed } => demo(model, sim, queries, seed),
        Command::Bench {
            model,
            repeat,
            engine,
            json,
            #[cfg(feature = "tract")]
            tract,
            glimpses_only,
            portable_kernels,
            jpeg_frames_only,
        } => {
            #[cfg(not(feature = "tract"))]
            let tract = false;
            match (glimpses_only, jpeg_frames_only) {
                (Some(n), _) => bench_glimpses(model, engine, n, portable_kernels),
                (None, Some(n)) => bench_jpeg_frames(model, n),
                (None, None) => bench(model, repeat as usize, engine, json, tract),
            }
        }
    };
    process::exit_code(result)
}
