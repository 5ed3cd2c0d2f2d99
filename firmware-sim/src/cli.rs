//! The `metaview-sim` command line. Data goes to stdout, progress and diagnostics to stderr; any
//! error exits with code 2 after one `error: ...` line naming the file and the problem.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use metaview_core::GridSpec;
use metaview_runtime::atomic::write_atomically;
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::data::split::ClassSplit;
use metaview_runtime::process::data_out;

use crate::augment::Augmentation;
use crate::catalog::{render_catalog, BulkRender, Catalog};
use crate::mesh::Alignment;
use crate::occluder::{Occluder, OccluderLayout, MAX_BOARDS};
use crate::render::RenderOptions;
use crate::sheet::contact_sheet;

/// MetaView's simulated world: render meshes into view-grid datasets, import turntable photos,
/// and look at the results.
#[derive(Debug, Parser)]
#[command(name = "metaview-sim", version)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Render every mesh of a `<Class>/<model>.<ext>` tree (OBJ, OFF, STL), or the built-in
    /// procedural objects, into a packed view-grid dataset.
    Render(RenderArgs),
    /// Import real turntable photographs into a view-grid dataset.
    ImportImages(ImportArgs),
    /// Draw a contact sheet of objects' whole view grids as a PNG.
    Sheet(SheetArgs),
    /// Print a dataset's grid, classes and object counts.
    Info {
        /// The dataset file.
        #[arg(long)]
        dataset: PathBuf,
    },
    /// Draw a seeded meta-train / meta-validation / meta-test class split of a dataset and write
    /// it as JSON.
    Split(SplitArgs),
    /// Measure the renderer (per-view time at several supersampling levels, side by side) and,
    /// given a dataset, how long opening and verifying it takes.
    Bench(BenchArgs),
    /// Be a camera rig for `metaview-runtime`'s `rig:` source: a simulated turntable around a
    /// mesh, a procedural object or a dataset object, speaking the rig protocol on stdin/stdout.
    Rig(RigArgs),
    /// Run enrolment and recognition as the firmware would, on a dataset's tasks: capture and
    /// preprocessing on one core, inference (native engine) on the other, a simulated camera
    /// latency, the heap counted (and capped with --heap-limit). Prints accuracy, latency per
    /// recognition, heap use per glimpse, the arena and the weights.
    Device(DeviceArgs),
}

#[derive(Debug, clap::Args)]
pub struct DeviceArgs {
    /// Model folder (with its native weights file).
    #[arg(long, default_value = "models/default")]
    pub model: PathBuf,
    /// View-grid dataset whose objects the camera sees.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Class split (JSON); tasks use the classes of `--part`. Default: every class.
    #[arg(long)]
    pub split: Option<PathBuf>,
    #[arg(long, default_value = "meta-test", value_parser = parse_part)]
    pub part: metaview_runtime::data::split::SplitPart,
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub way: u32,
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub shot: u32,
    /// Queries per label.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub query: u32,
    /// Tasks (enrol, then recognise every query).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub episodes: u64,
    /// Simulated camera latency per frame, milliseconds (0 to 10,000).
    #[arg(long, default_value_t = 0.0, value_parser = parse_capture_ms)]
    pub capture_ms: f64,
    /// Cap the heap's growth once the loop runs, in bytes (0: the loop may not allocate at all).
    #[arg(long)]
    pub heap_limit: Option<usize>,
    /// Seed of the task stream (as `metaview-runtime eval --seed`).
    #[arg(long, default_value_t = 2024)]
    pub seed: u64,
    /// One JSON object on stdout instead of a summary.
    #[arg(long)]
    pub json: bool,
}

fn parse_part(text: &str) -> Result<metaview_runtime::data::split::SplitPart, String> {
    metaview_runtime::data::split::SplitPart::ALL
        .into_iter()
        .find(|p| p.key().replace('_', "-") == text)
        .ok_or_else(|| "expected meta-train, meta-val or meta-test".into())
}

/// Largest rendered or imported view or frame side, pixels.
pub const MAX_RENDER_SIDE: u32 = 1024;
/// Most supersamples per pixel along each axis; the side times this is at most
/// [`MAX_SUPERSAMPLED_SIDE`] as well.
pub const MAX_SUPERSAMPLE: u32 = 16;
/// Largest side of the supersampled image a render draws, pixels.
pub const MAX_SUPERSAMPLED_SIDE: u32 = 4096;
/// Largest total of view bytes a rendered dataset may hold (views x side x side).
pub const MAX_DATASET_VIEW_BYTES: u64 = 8 << 30;
/// Most classes a split part may ask for.
pub const MAX_SPLIT_CLASSES: u32 = 100_000;

fn parse_radii(text: &str) -> Result<f32, String> {
    let v: f32 = text.parse().map_err(|_| format!("`{text}` is not a number"))?;
    if !(v.is_finite() && v > 0.0 && v <= 100.0) {
        return Err(format!("{v} is not in (0, 100] object radii"));
    }
    Ok(v)
}

fn parse_capture_ms(text: &str) -> Result<f64, String> {
    let v: f64 = text.parse().map_err(|_| format!("`{text}` is not a number"))?;
    if !(0.0..=10_000.0).contains(&v) {
        return Err(format!("{v} is not in 0..=10000 milliseconds"));
    }
    Ok(v)
}

#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("world").required(true).multiple(false)))]
pub struct RigArgs {
    /// A mesh file (OBJ, OFF, STL) on the turntable.
    #[arg(long, group = "world")]
    pub mesh: Option<PathBuf>,
    /// A built-in procedural object, `CLASS:INSTANCE` (bottle, chair, lamp, mug, table).
    #[arg(long, group = "world")]
    pub procedural: Option<String>,
    /// An object of a view-grid dataset, `FILE#OBJECT` (name or index): serves its stored views.
    #[arg(long, group = "world")]
    pub dataset: Option<String>,
    /// The view grid for meshes (a dataset brings its own).
    #[arg(long, default_value = "5x6", value_parser = parse_grid)]
    pub grid: GridSpec,
    /// Start pose `E,A` (grid indices).
    #[arg(long, default_value = "2,0")]
    pub start: String,
    /// Side of the rendered frames, pixels (the runtime converts frames to its view size).
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=MAX_RENDER_SIDE as i64))]
    pub frame_size: u32,
    /// Supersampling of the renders (the frame side times this is at most 4096).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=MAX_SUPERSAMPLE as i64))]
    pub supersample: u32,
    /// Pose normalisation of meshes.
    #[arg(long, value_enum, default_value_t = Alignment::None)]
    pub align: Alignment,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Mesh files to time (default: the procedural mug and chair).
    #[arg(long)]
    pub mesh: Vec<PathBuf>,
    /// A dataset to time opening.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Repetitions per measurement (the median is reported).
    #[arg(long, default_value_t = 15, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub repeat: u32,
}

#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("input").required(true).args(["meshes", "procedural"])))]
pub struct RenderArgs {
    /// Root folder of the mesh tree: one subfolder per class.
    #[arg(long)]
    pub meshes: Option<PathBuf>,
    /// Render the built-in procedural objects instead of mesh files.
    #[arg(long)]
    pub procedural: bool,
    /// Instances per class of the procedural set.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub instances: u32,
    /// Only these classes (comma-separated); default all.
    #[arg(long, value_delimiter = ',')]
    pub classes: Vec<String>,
    /// Output dataset file (safetensors).
    #[arg(long)]
    pub out: PathBuf,
    /// View grid, ELEVATIONSxAZIMUTHS; elevations evenly spaced over [-60, 60] degrees.
    #[arg(long, default_value = "5x6", value_parser = parse_grid)]
    pub grid: GridSpec,
    /// Side of each view in pixels.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..=MAX_RENDER_SIDE as i64))]
    pub size: u32,
    /// Anti-aliasing samples per pixel along each axis (the side times this is at most 4096).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=MAX_SUPERSAMPLE as i64))]
    pub supersample: u32,
    /// Orientation normalisation before rendering.
    #[arg(long, value_enum, default_value_t = Alignment::None)]
    pub align: Alignment,
    /// Skip meshes that fail to load (listed on stderr) instead of stopping at the first.
    #[arg(long)]
    pub skip_invalid: bool,
    /// Stand a board beside every object, facing it from a direction drawn per object from this
    /// seed: it hides the object from the views behind it (about a fifth of the view sphere by
    /// default).
    #[arg(long)]
    pub occluder_seed: Option<u64>,
    /// The board's distance from the object's centre (inner face), in object radii.
    #[arg(long, default_value_t = Occluder::default().distance, requires = "occluder_seed", value_parser = parse_radii)]
    pub occluder_distance: f32,
    /// The board's side (a square), in object radii.
    #[arg(long, default_value_t = Occluder::default().width, requires = "occluder_seed", value_parser = parse_radii)]
    pub occluder_size: f32,
    /// Boards beside every object, each placed as the first (they may cross).
    #[arg(long, default_value_t = 1, requires = "occluder_seed", value_parser = clap::value_parser!(u32).range(1..=MAX_BOARDS as i64))]
    pub occluder_count: u32,
    /// Augmented copies: render N more copies of every mesh of the meta-training classes of
    /// --augment-split, each turned off the azimuth lattice, tilted, scaled, maybe mirrored and
    /// lit otherwise (`<name>~aug<k>`, same class). Tasks never hold two renderings of one mesh.
    #[arg(long, value_name = "N", requires = "augment_split", conflicts_with = "occluder_seed", value_parser = clap::value_parser!(u32).range(1..=crate::augment::MAX_COPIES as i64))]
    pub augment: Option<u32>,
    /// With --augment: the class split whose meta-training classes are augmented (validation and
    /// test classes stay plain).
    #[arg(long, requires = "augment")]
    pub augment_split: Option<PathBuf>,
    /// With --augment: the seed of the copies' jitters.
    #[arg(long, default_value_t = 1, requires = "augment")]
    pub augment_seed: u64,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Layout {
    /// `obj<N>__<pose>.png`, pose p at azimuth 5p degrees (COIL-20).
    Coil,
}

#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    /// How the photos are named.
    #[arg(long, value_enum)]
    pub layout: Layout,
    /// Folder of photos.
    #[arg(long)]
    pub dir: PathBuf,
    /// Output dataset file (safetensors).
    #[arg(long)]
    pub out: PathBuf,
    /// View grid; turntable photos need one elevation.
    #[arg(long, default_value = "1x12", value_parser = parse_grid)]
    pub grid: GridSpec,
    /// Side of each view in pixels (photos are centre-cropped and resized).
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..=MAX_RENDER_SIDE as i64))]
    pub size: u32,
    /// Put every object into this one class (for intra-instance tasks) instead of a class each.
    #[arg(long)]
    pub one_class: Option<String>,
}

#[derive(Debug, clap::Args)]
pub struct SheetArgs {
    /// The dataset file.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Object to draw, by index or name (repeat for several, stacked top to bottom).
    #[arg(long, required = true)]
    pub object: Vec<String>,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// Upscaling factor of each view.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub scale: u32,
}

#[derive(Debug, clap::Args)]
pub struct SplitArgs {
    /// The dataset file.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Meta-training classes.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=MAX_SPLIT_CLASSES as i64))]
    pub train: u32,
    /// Meta-validation classes.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=MAX_SPLIT_CLASSES as i64))]
    pub val: u32,
    /// Meta-test classes.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=MAX_SPLIT_CLASSES as i64))]
    pub test: u32,
    /// Seed of the class permutation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output JSON file.
    #[arg(long)]
    pub out: PathBuf,
}

fn parse_grid(text: &str) -> Result<GridSpec, String> {
    GridSpec::parse(text).map_err(|e| e.to_string())
}

/// Runs one command.
/// Runs a parsed command line; `heap` is the binary's global allocator (for `device`).
pub fn run(cli: Cli, heap: &metaview_runtime::heap::CountingAllocator) -> Result<()> {
    match cli.command {
        Command::Device(args) => device(args, heap),
        Command::Render(args) => render(args),
        Command::ImportImages(args) => import(args),
        Command::Sheet(args) => sheet(args),
        Command::Info { dataset } => info(&dataset),
        Command::Split(args) => split(args),
        Command::Bench(args) => bench(args),
        Command::Rig(args) => rig(args),
    }
}

fn device(args: DeviceArgs, heap: &metaview_runtime::heap::CountingAllocator) -> Result<()> {
    use crate::firmware::{run_device, DeviceOptions};
    use metaview_runtime::data::episode::{TaskMode, TaskPool, TaskShape};
    let bundle = metaview_runtime::model_folder::ModelBundle::load(&args.model)?;
    let dataset = open_dataset(&args.dataset)?;
    let classes: Vec<usize> = match &args.split {
        Some(path) => ClassSplit::load(path)?.class_indices(&dataset, args.part)?,
        None => (0..dataset.classes().len()).collect(),
    };
    let shape = TaskShape {
        mode: TaskMode::Category,
        way: args.way as usize,
        shot: args.shot as usize,
        query: args.query as usize,
    };
    let pool = TaskPool::new(&dataset, &classes, shape).with_context(|| args.dataset.display().to_string())?;
    let options = DeviceOptions {
        capture: std::time::Duration::from_secs_f64(args.capture_ms / 1e3),
        heap_limit: args.heap_limit,
        episodes: args.episodes,
        seed: args.seed,
    };
    let report = run_device(&bundle, &dataset, &pool, &options, heap)?;
    if args.json {
        data_out().line(format_args!("{}", serde_json::to_string(&report)?))?;
    } else {
        data_out().line(format_args!(
            "{} tasks, {} recognitions: {:.2} +- {:.2} % | latency p50 {:.3} ms, p95 {:.3} ms (capture {} ms a frame) | \
             compute p50 {:.3} ms | heap {} allocations ({:.2} per glimpse), peak {} bytes | arena {} bytes, weights {} bytes ({})",
            report.episodes,
            report.recognitions,
            100.0 * report.accuracy,
            100.0 * report.ci95,
            report.latency_ms_p50,
            report.latency_ms_p95,
            report.capture_ms,
            report.compute_ms_p50,
            report.heap_allocations,
            report.heap_allocations_per_glimpse,
            report.peak_heap_bytes,
            report.arena_bytes,
            report.weights_bytes,
            report.kernels
        ))?;
    }
    Ok(())
}

/// Refuses a render whose supersampled image would be above [`MAX_SUPERSAMPLED_SIDE`] a side.
fn check_supersampled_side(size: u32, supersample: u32) -> Result<()> {
    if size.saturating_mul(supersample) > MAX_SUPERSAMPLED_SIDE {
        bail!("a side of {size} px supersampled {supersample}x is above the limit of {MAX_SUPERSAMPLED_SIDE} px");
    }
    Ok(())
}

fn rig(args: RigArgs) -> Result<()> {
    use crate::rig::{parse_start, serve, World};
    check_supersampled_side(args.frame_size, args.supersample)?;
    let options = RenderOptions { size: args.frame_size, supersample: args.supersample, ..Default::default() };
    let prepare = |mut mesh: crate::mesh::Mesh, name: &str| -> Result<World> {
        mesh.prepare(args.align).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
        Ok(World::Mesh { mesh, options })
    };
    let (world, grid) = if let Some(path) = &args.mesh {
        (prepare(crate::mesh::load_mesh(path)?, &path.display().to_string())?, args.grid)
    } else if let Some(spec) = &args.procedural {
        let (class, instance) = spec.split_once(':').unwrap_or((spec, "0"));
        let index = crate::procedural::PROCEDURAL_CLASSES.iter().position(|c| *c == class).with_context(|| {
            format!("--procedural `{spec}`: classes are {:?}", crate::procedural::PROCEDURAL_CLASSES)
        })?;
        let instance: u32 = instance.parse().with_context(|| format!("--procedural `{spec}`: bad instance number"))?;
        (prepare(crate::procedural::procedural_object(index, instance), spec)?, args.grid)
    } else {
        let spec = args.dataset.as_deref().expect("clap requires one world");
        let (file, object) =
            spec.rsplit_once('#').with_context(|| format!("--dataset `{spec}`: expected FILE#OBJECT"))?;
        let dataset = open_dataset(Path::new(file))?;
        let object = dataset
            .find_object(object)
            .or_else(|| object.parse::<usize>().ok().filter(|&i| i < dataset.len()))
            .with_context(|| format!("{file}: no object `{object}`"))?;
        let grid = *dataset.grid();
        (World::Dataset { dataset, object }, grid)
    };
    let start = parse_start(&grid, &args.start)?;
    Ok(serve(&world, grid, start, std::io::stdin().lock(), std::io::stdout().lock())?)
}

fn open_dataset(path: &Path) -> Result<ViewGridDataset> {
    Ok(ViewGridDataset::open(path)?)
}

fn render(args: RenderArgs) -> Result<()> {
    check_supersampled_side(args.size, args.supersample)?;
    let mut catalog = match &args.meshes {
        Some(root) => Catalog::scan(root)?,
        None => Catalog::procedural(args.instances),
    };
    if !args.classes.is_empty() {
        if let Some(missing) = args.classes.iter().find(|c| !catalog.classes.contains(c)) {
            bail!("--classes: no class `{missing}` (have: {})", catalog.classes.join(", "));
        }
        catalog.retain_classes(&args.classes);
    }
    let augment = match (args.augment, &args.augment_split) {
        (Some(copies), Some(path)) => {
            let split = metaview_runtime::data::split::ClassSplit::load(path)?;
            let train = split.part(metaview_runtime::data::split::SplitPart::MetaTrain);
            if let Some(missing) = train.iter().find(|c| !catalog.classes.contains(c)) {
                bail!("{}: meta-training class `{missing}` is not in the mesh tree", path.display());
            }
            let classes = catalog.classes.iter().map(|c| train.contains(c)).collect();
            Some(Augmentation { copies, seed: args.augment_seed, classes })
        }
        _ => None,
    };
    // Every object, augmented copies included, checked before anything is rendered.
    let copies: u64 = augment.as_ref().map_or(0, |a| {
        let augmented = catalog.entries.iter().filter(|e| a.classes[e.class]).count() as u64;
        augmented * a.copies as u64
    });
    let total = catalog.entries.len() as u64 + copies;
    let views = total
        .checked_mul(args.grid.view_count() as u64)
        .and_then(|v| v.checked_mul(args.size as u64 * args.size as u64))
        .filter(|&bytes| bytes <= MAX_DATASET_VIEW_BYTES);
    if views.is_none() {
        bail!(
            "{total} objects ({copies} of them augmented copies) x {} views of {}x{} px is above the dataset limit of {MAX_DATASET_VIEW_BYTES} bytes",
            args.grid.view_count(),
            args.size,
            args.size
        );
    }
    let options = RenderOptions { size: args.size, supersample: args.supersample, ..RenderOptions::default() };
    let occluder = match args.occluder_seed {
        Some(seed) => {
            let board = Occluder {
                distance: args.occluder_distance,
                width: args.occluder_size,
                height: args.occluder_size,
                ..Occluder::default()
            };
            Some(
                OccluderLayout::for_grid(board, args.occluder_count as usize, seed, &args.grid, &options)
                    .context("--occluder-*")?,
            )
        }
        None => None,
    };
    let settings = BulkRender {
        grid: args.grid,
        options,
        alignment: args.align,
        skip_invalid: args.skip_invalid,
        occluder,
        augment,
    };
    eprintln!(
        "rendering {} objects ({copies} of them augmented copies) in {} classes on a {} grid at {}px, {} threads",
        total,
        catalog.classes.len(),
        args.grid,
        args.size,
        rayon::current_num_threads()
    );
    let bar = ProgressBar::new(catalog.entries.len() as u64).with_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} meshes [{elapsed_precise}<{eta_precise}] {per_sec}")
            .expect("valid template"),
    );
    let started = Instant::now();
    let rendered = render_catalog(&catalog, &settings, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let seconds = started.elapsed().as_secs_f64();
    for skipped in &rendered.skipped {
        eprintln!("skipped: {skipped}");
    }
    let mut dataset = rendered.dataset;
    if dataset.is_empty() {
        bail!("no mesh could be rendered");
    }
    dataset.provenance(
        "command",
        std::env::args_os().map(|a| a.to_string_lossy().into_owned()).collect::<Vec<_>>().join(" "),
    );
    dataset.write(&args.out)?;
    eprintln!(
        "rendered {} objects ({} views) in {seconds:.1} s, skipped {}",
        dataset.len(),
        dataset.len() * args.grid.view_count(),
        rendered.skipped.len()
    );
    data_out().line(format_args!("{}", args.out.display()))?;
    Ok(())
}

fn import(args: ImportArgs) -> Result<()> {
    if args.size == 0 {
        bail!("--size must be positive");
    }
    let mut dataset = match args.layout {
        Layout::Coil => crate::coil::import_coil(&args.dir, &args.grid, args.size, args.one_class.as_deref())?,
    };
    dataset.provenance(
        "command",
        std::env::args_os().map(|a| a.to_string_lossy().into_owned()).collect::<Vec<_>>().join(" "),
    );
    dataset.write(&args.out)?;
    eprintln!("imported {} objects on a {} grid", dataset.len(), args.grid);
    data_out().line(format_args!("{}", args.out.display()))?;
    Ok(())
}

fn sheet(args: SheetArgs) -> Result<()> {
    let dataset = open_dataset(&args.dataset)?;
    let objects = args
        .object
        .iter()
        .map(|id| {
            let by_index = id.parse::<usize>().ok().filter(|&i| i < dataset.len());
            by_index.or_else(|| dataset.find_object(id)).with_context(|| {
                format!(
                    "{}: no object `{id}` (give an index below {} or a name)",
                    args.dataset.display(),
                    dataset.len()
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let image = contact_sheet(&dataset, &objects, args.scale);
    let mut png = Vec::new();
    image
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .context("encoding the contact sheet")?;
    write_atomically(&args.out, &png).with_context(|| format!("{}: cannot write", args.out.display()))?;
    for &o in &objects {
        let record = &dataset.objects()[o];
        eprintln!("object {o}: {} ({})", record.name, dataset.classes()[record.class as usize]);
    }
    data_out().line(format_args!("{}", args.out.display()))?;
    Ok(())
}

fn info(path: &Path) -> Result<()> {
    let started = Instant::now();
    let dataset = open_dataset(path)?;
    let seconds = started.elapsed().as_secs_f64();
    data_out().line(format_args!("dataset   {}", path.display()))?;
    data_out().line(format_args!("grid      {}", dataset.grid()))?;
    data_out().line(format_args!("size      {0}x{0}", dataset.image_size()))?;
    data_out().line(format_args!("objects   {}", dataset.len()))?;
    data_out().line(format_args!("classes   {}", dataset.classes().len()))?;
    for (c, name) in dataset.classes().iter().enumerate() {
        data_out().line(format_args!("  {name:<28} {:>5}", dataset.objects_of_class(c).len()))?;
    }
    for (key, value) in dataset.provenance() {
        data_out().line(format_args!("{key:<9} {value}"))?;
    }
    if dataset.has_visibility() {
        let poses: Vec<_> = dataset.grid().poses().collect();
        let views = dataset.len() * poses.len();
        let hidden = (0..dataset.len())
            .flat_map(|o| poses.iter().map(move |&p| (o, p)))
            .filter(|&(o, p)| dataset.hidden(o, p) == Some(true))
            .count();
        data_out().line(format_args!("hidden    {hidden} of {views} views show less than half of their object"))?;
    }
    eprintln!("opened and verified in {:.3} s", seconds);
    Ok(())
}

fn split(args: SplitArgs) -> Result<()> {
    let dataset = open_dataset(&args.dataset)?;
    let split =
        ClassSplit::seeded(dataset.classes(), args.train as usize, args.val as usize, args.test as usize, args.seed)
            .with_context(|| format!("{}", args.dataset.display()))?;
    split.save(&args.out)?;
    data_out().line(format_args!("{}", args.out.display()))?;
    Ok(())
}

/// Median wall time of `repeat` runs of `f`, in seconds.
fn median_seconds(repeat: u32, mut f: impl FnMut()) -> f64 {
    let mut times: Vec<f64> = (0..repeat.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn bench(args: BenchArgs) -> Result<()> {
    use crate::catalog::{render_grid, MeshSource};
    let sources: Vec<MeshSource> = if args.mesh.is_empty() {
        vec![MeshSource::Procedural { class: 3, instance: 0 }, MeshSource::Procedural { class: 1, instance: 0 }]
    } else {
        args.mesh.iter().cloned().map(MeshSource::File).collect()
    };
    let grid = GridSpec::PAPER;
    data_out().line(format_args!("{:<48} {:>9} {:>4} {:>12} {:>8}", "mesh", "triangles", "ss", "us/view", "ratio"))?;
    for source in &sources {
        let mut mesh = source.load()?;
        mesh.prepare(Alignment::None)?;
        let mut baseline = None;
        for ss in [1, 2, 4] {
            let options = RenderOptions { supersample: ss, ..RenderOptions::default() };
            let seconds = median_seconds(args.repeat, || {
                std::hint::black_box(render_grid(&mesh, &grid, &options));
            }) / grid.view_count() as f64;
            let base = *baseline.get_or_insert(seconds);
            data_out().line(format_args!(
                "{:<48} {:>9} {:>4} {:>12.1} {:>8.2}",
                source.describe(),
                mesh.triangles.len(),
                ss,
                seconds * 1e6,
                seconds / base
            ))?;
        }
    }
    if let Some(path) = &args.dataset {
        let seconds = median_seconds(args.repeat, || {
            std::hint::black_box(ViewGridDataset::open(path).map(|d| d.len()).unwrap_or(0));
        });
        let dataset = open_dataset(path)?;
        let bytes = std::fs::metadata(path)?.len();
        data_out().line(format_args!(
            "open+verify {} ({} objects, {:.1} MB): {:.1} ms",
            path.display(),
            dataset.len(),
            bytes as f64 / 1e6,
            seconds * 1e3
        ))?;
    }
    Ok(())
}
