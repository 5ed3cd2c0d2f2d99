//! MetaView model export: a trained run's meta-learned initialization and adaptation step as a
//! model folder the runtime loads (see `metaview_runtime::model_folder` for the format).
//!
//! [`export_run`] writes `perception.onnx` ([`onnx::perception_graph`]), `perception.weights`
//! (the native engine's weights, [`weights::weights_file`], made from the graph's initializers),
//! `adaptation.safetensors` and `manifest.json`, and verifies the model three ways as part of
//! every export: on real views with random states and previous moves, tract (through the
//! runtime's own engine) and candle-onnx must both agree with the trainer's candle network, and
//! the native engine with tract, within the tolerance, or the export fails and writes no
//! manifest. [`add_weights`] gives a folder exported before the weights file existed its weights
//! file, verified against tract the same way. [`add_int8`] gives a folder the int8 form of its
//! native weights, calibrated on real views and verified against the f32 engine.

pub mod onnx;
pub mod weights;

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use metaview_core::gallery::{Embedding, OpenSetScore};
use metaview_core::native::format::{quantize_file_as, ACTIVATION_SCALES};
use metaview_core::native::kernels::{INT16_MAX_CODE, INT8_ACTIVATION_MAX_CODE};
use metaview_core::native::{Architecture, Precision};
use metaview_core::selection::MovePolicy;
use metaview_runtime::atomic::FolderWrite;
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::data::episode::{TaskPool, TaskShape};
use metaview_runtime::data::split::{ClassSplit, SplitPart};
use metaview_runtime::engine::{load_engine, native_engine, native_engine_of, PerceptionEngine, TractEngine};
use metaview_runtime::model_folder::{
    adaptation_file, check_weights, embedding_name, sha256_hex, Adaptation, AdaptationSpec, ImageSpec, Int8Spec,
    Manifest, ModelBundle, NativeSpec, Producer, UnknownCalibration, Verification, ADAPTATION_FILE,
    INPUT_PREVIOUS_MOVE, INPUT_STATE, INPUT_VIEW, INT8_WEIGHTS_FILE, MANIFEST_FILE, MODEL_FORMAT, MODEL_FORMAT_VERSION,
    OUTPUT_POLICY, OUTPUT_STATE, PERCEPTION_FILE, WEIGHTS_FILE,
};
use metaview_runtime::recognizer::{evaluate_open_set, mean_state};
use metaview_trainer::run::TrainedRun;
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Why an export, a calibration or a verification failed. The errors of the crates below pass
/// through whole; a variant that adds context keeps the error it wraps as its source.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Config(#[from] metaview_trainer::config::ConfigError),
    #[error(transparent)]
    Run(#[from] metaview_trainer::run::RunError),
    #[error(transparent)]
    Model(#[from] metaview_runtime::model_folder::ModelError),
    #[error(transparent)]
    EngineLoad(#[from] metaview_runtime::engine::EngineLoadError),
    #[error(transparent)]
    Engine(#[from] metaview_runtime::engine::EngineError),
    #[error(transparent)]
    Observe(#[from] metaview_runtime::recognizer::ObserveError),
    #[error(transparent)]
    Split(#[from] metaview_runtime::data::split::SplitError),
    #[error(transparent)]
    Dataset(#[from] metaview_runtime::data::dataset::DatasetError),
    #[error(transparent)]
    Layout(#[from] metaview_core::native::WeightsError),
    #[error(transparent)]
    GraphWeights(#[from] weights::GraphWeightsError),
    #[error(transparent)]
    WeightsFile(#[from] metaview_runtime::model_folder::WeightsFileError),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// A temporary file of the verification.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// A file or folder of the model that could not be written or created.
    #[error("{}: cannot {action}", path.display())]
    File { path: PathBuf, action: &'static str, source: std::io::Error },
    #[error(
        "{}: the runtime's adaptation step is the deployable variant's (heads only, prototype), \
         so only runs with adaptation.variant = heads export",
        .0.display()
    )]
    NotDeployable(PathBuf),
    #[error("verification failed: native engine against tract {diff:.3e}, tolerance {tolerance:.1e}")]
    NativeMismatch { diff: f32, tolerance: f32 },
    #[error(
        "verification failed: max abs diff tract {tract:.3e}, candle-onnx {candle_onnx:.3e} against candle, tolerance {tolerance:.1e}"
    )]
    Mismatch { tract: f32, candle_onnx: f32, tolerance: f32 },
    #[error("int8 verification failed: int8 against f32 {worst:.3e}, tolerance {tolerance:.1e}")]
    Int8Mismatch { worst: f32, tolerance: f32 },
    #[error("--calibrate-unknown {0}: the false-accept rate must be above 0 and below 1")]
    FalseAcceptRate(f64),
    #[error("the calibration tasks")]
    CalibrationTasks(#[source] metaview_runtime::data::episode::PoolError),
    /// A manifest made here that its own range checks refuse.
    #[error("{}: the {which} manifest: {error}", dir.display())]
    Manifest { dir: PathBuf, which: &'static str, error: metaview_runtime::model_folder::ManifestError },
    #[error("{}: its views are not the model's grid and size", .0.display())]
    ViewsMismatch(PathBuf),
    #[error("{}: perception.onnx is not a readable ONNX model", dir.display())]
    NotOnnx { dir: PathBuf, source: prost::DecodeError },
    #[error("int8 calibration needs at least one view and one verification sample")]
    NoCalibrationSamples,
    #[error("{}: no object of the calibration part {part}", dataset.display())]
    EmptyPart { dataset: PathBuf, part: &'static str },
    #[error("calibration saw no activation (ranges {0}): the model's dense inputs are all zero")]
    NoActivation(String),
    #[error("candle-onnx gave no `{0}`")]
    MissingOutput(String),
    #[error("a verification of 0 glimpse steps verifies nothing: give at least one (--samples, --native-samples)")]
    NoVerifiedSteps,
    #[error("the centring tasks' states do not vary (root mean square spread {0}): no direction to normalise")]
    StatesDoNotVary(f32),
    #[error(
        "{}: its \"unknown\" threshold is of the confidence, which a centred head changes: centre it first, then calibrate",
        .0.display()
    )]
    ConfidenceThreshold(PathBuf),
}

type Result<T, E = ExportError> = std::result::Result<T, E>;

/// Writes the model folder `dir` anew, whole: `files` (name, bytes) replace or add to its
/// files, the model files named in `fresh` that `files` does not hold are left out, and every
/// other file (a README) is kept. The new version is written in a temporary folder beside
/// `dir`, loaded there as the runtime loads it (the manifest's ranges, the checksums, the
/// weights), and only then swapped in with one rename: on any error, or a kill, `dir` is as it
/// was.
fn write_folder(dir: &std::path::Path, fresh: &[&str], files: &[(&str, &[u8])]) -> Result<()> {
    let folder = FolderWrite::begin(dir, fresh).map_err(|source| ExportError::File {
        path: dir.to_path_buf(),
        action: "write",
        source,
    })?;
    for (name, bytes) in files {
        folder.write(name, bytes).map_err(|source| ExportError::File {
            path: dir.join(name),
            action: "write",
            source,
        })?;
    }
    ModelBundle::load(folder.path())?;
    folder.commit().map_err(|source| ExportError::File { path: dir.to_path_buf(), action: "replace", source })
}

/// The manifest as written: pretty JSON and a newline.
fn manifest_bytes(manifest: &Manifest) -> Result<Vec<u8>> {
    Ok((serde_json::to_string_pretty(manifest)? + "\n").into_bytes())
}

/// What to export and how to check it.
#[derive(Clone, Debug)]
pub struct ExportOptions {
    /// The trainer's run folder (its `config.toml` and `best.safetensors`).
    pub run: PathBuf,
    /// The model folder to write.
    pub out: PathBuf,
    /// Dataset of real views for the verification (default: the run's).
    pub dataset: Option<PathBuf>,
    /// Glimpse steps compared (candle, tract, candle-onnx).
    pub samples: usize,
    /// Glimpse steps compared between the native engine and tract.
    pub native_samples: usize,
    /// Largest allowed absolute difference of any output.
    pub tolerance: f32,
    /// Softmax confidence below which the runtime answers "unknown".
    pub unknown_below: f32,
    /// The command line, recorded in the manifest.
    pub command: String,
}

/// Differences found by the verification, and the time per glimpse step (microseconds, mean)
/// of each implementation in the same run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Differences {
    pub tract: f32,
    pub candle_onnx: f32,
    pub candle_us: f64,
    pub tract_us: f64,
    pub candle_onnx_us: f64,
}

fn revision() -> String {
    std::process::Command::new("git")
        .args(["describe", "--always", "--dirty"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(if a.len() == b.len() { 0.0 } else { f32::INFINITY }, worse)
}

/// The larger of two differences, NaN when either is: a NaN output fails the verification
/// (`f32::max` would drop it and report the model as verified).
fn worse(a: f32, b: f32) -> f32 {
    if a.is_nan() || b.is_nan() {
        f32::NAN
    } else {
        a.max(b)
    }
}

/// Exports `options.run` into `options.out` and returns the manifest written, with the
/// verification's figures.
pub fn export_run(options: &ExportOptions) -> Result<(Manifest, Differences)> {
    let config_path = options.run.join("config.toml");
    let run_config = std::fs::read_to_string(&config_path).map_err(|source| ExportError::File {
        path: config_path.clone(),
        action: "read",
        source,
    })?;
    let dataset_path = match &options.dataset {
        Some(p) => p.clone(),
        None => metaview_trainer::config::TrainConfig::load(Some(&config_path), &[])?.data.dataset,
    };
    let dataset = ViewGridDataset::open(&dataset_path)?;
    let trained = TrainedRun::load(&options.run, &dataset)?;
    let c = &trained.config;
    use metaview_trainer::config::Objective;
    // Every objective trains the same network; the deployed head is the prototype head over its
    // states. A many-shot run's training classifier and fine-tuned rule stay in the trainer, and
    // its step sizes are as initialised (the many-shot objective does not train them).
    if c.adaptation.variant != metaview_trainer::learner::Variant::Heads {
        return Err(ExportError::NotDeployable(options.run.clone()));
    }
    // The moves the recognizer was trained with; a contrastive run never trains its policy head,
    // so its walks are random whatever moved it.
    let policy = match metaview_trainer::run::deploy_policy(c.optim.policy) {
        p if c.optim.objective == Objective::Contrastive && p.uses_policy_head() => MovePolicy::Random,
        p => p,
    };
    let learner = &trained.learner;
    let net = &learner.net;
    let step_sizes: Vec<f32> = learner.step_sizes.to_dtype(candle_core::DType::F32)?.to_vec1()?;
    let revision = revision();
    let graph = onnx::perception_graph(net, &revision)?;
    let perception = graph.encode_to_vec();
    let embedding = learner.head_input.embedding()?;
    let adaptation = adaptation_file(&Adaptation::new(&step_sizes, embedding));
    let arch = weights::architecture(&graph, net.image_size)?;
    let weights_bytes = weights::weights_file(&graph, &arch)?;

    let mut manifest = Manifest {
        format: MODEL_FORMAT.into(),
        format_version: MODEL_FORMAT_VERSION,
        elevations_deg: net.grid.elevations_deg().to_vec(),
        azimuths: net.grid.azimuth_count(),
        move_radius: [net.moves.elevation_radius(), net.moves.azimuth_radius()],
        moves: net.moves.iter().map(|m| [m.d_elevation, m.d_azimuth]).collect(),
        glimpses: net.config.glimpses,
        image: ImageSpec {
            size: net.image_size,
            color: "grayscale".into(),
            crop: "centre-square".into(),
            resize: "triangle".into(),
            scale: 1.0 / 255.0,
            offset: 0.0,
        },
        hidden: net.config.hidden,
        adaptation: AdaptationSpec {
            head_init: "prototype".into(),
            steps: step_sizes.len(),
            embedding: embedding_name(embedding).into(),
            centred: false,
        },
        unknown_below: options.unknown_below,
        unknown_score: OpenSetScore::Confidence,
        policy,
        unknown_calibration: None,
        onnx_opset: onnx::OPSET,
        onnx_ir_version: onnx::IR_VERSION,
        producer: Producer {
            command: options.command.clone(),
            revision,
            run: options.run.display().to_string(),
            training_config: run_config,
        },
        verification: Verification {
            samples: options.samples,
            max_abs_diff_tract: f32::NAN,
            max_abs_diff_candle_onnx: f32::NAN,
            tolerance: options.tolerance,
        },
        native: None,
        int8: None,
        files: BTreeMap::from([
            (PERCEPTION_FILE.to_string(), sha256_hex(&perception)),
            (ADAPTATION_FILE.to_string(), sha256_hex(&adaptation)),
        ]),
    };
    let bundle = ModelBundle {
        dir: options.out.clone(),
        grid: net.grid,
        moves: net.moves,
        adaptation: Adaptation::new(&step_sizes, embedding),
        id: String::new(),
        manifest: manifest.clone(),
        perception: perception.clone(),
        weights: None,
        int8_weights: None,
    };
    let differences = verify(&trained, &dataset, &bundle, options.samples, 0)?;
    let (bundle, native) = with_weights(bundle, weights_bytes.clone())?;
    let native_diff = verify_native(&dataset, &bundle, options.native_samples, 1)?;
    if !(native_diff <= options.tolerance) {
        return Err(ExportError::NativeMismatch { diff: native_diff, tolerance: options.tolerance });
    }
    manifest.native = Some(NativeSpec {
        samples: options.native_samples,
        max_abs_diff_tract: native_diff,
        tolerance: options.tolerance,
        ..native
    });
    manifest.files.insert(WEIGHTS_FILE.to_string(), sha256_hex(&weights_bytes));
    manifest.verification.max_abs_diff_tract = differences.tract;
    manifest.verification.max_abs_diff_candle_onnx = differences.candle_onnx;
    if !(differences.tract <= options.tolerance && differences.candle_onnx <= options.tolerance) {
        return Err(ExportError::Mismatch {
            tract: differences.tract,
            candle_onnx: differences.candle_onnx,
            tolerance: options.tolerance,
        });
    }
    let manifest_file = manifest_bytes(&manifest)?;
    let model_files = [PERCEPTION_FILE, WEIGHTS_FILE, INT8_WEIGHTS_FILE, ADAPTATION_FILE, MANIFEST_FILE];
    let files: [(&str, &[u8]); 4] = [
        (PERCEPTION_FILE, &perception),
        (WEIGHTS_FILE, &weights_bytes),
        (ADAPTATION_FILE, &adaptation),
        (MANIFEST_FILE, &manifest_file),
    ];
    write_folder(&options.out, &model_files, &files)?;
    Ok((manifest, differences))
}

/// `bundle` with the weights file `bytes` loaded as the runtime would load it, and the
/// manifest's `native` section for it (verification fields unset).
fn with_weights(mut bundle: ModelBundle, bytes: Vec<u8>) -> Result<(ModelBundle, NativeSpec)> {
    let words = check_weights(&bytes, &bundle.manifest, bundle.moves.len(), Precision::F32)?;
    let engine = {
        bundle.weights = Some(words.into());
        native_engine(&bundle, None)?
    };
    let arch = *engine.model().architecture();
    let spec = NativeSpec {
        file: WEIGHTS_FILE.to_string(),
        weights_bytes: bytes.len(),
        arena_bytes: arch.arena_len() * 4,
        samples: 0,
        max_abs_diff_tract: f32::NAN,
        tolerance: f32::NAN,
    };
    Ok((bundle, spec))
}

/// One verification sample: a real view of `dataset` (normalized as the bundle says), a random
/// previous move and a random state in [-1, 1).
fn sample(dataset: &ViewGridDataset, bundle: &ModelBundle, rng: &mut ChaCha8Rng) -> (Vec<f32>, usize, Vec<f32>) {
    let object = rng.random_range(0..dataset.len());
    let pose = dataset.grid().pose_at(rng.random_range(0..dataset.grid().view_count())).expect("index below count");
    let view = bundle.normalize(dataset.view(object, pose));
    let previous = rng.random_range(0..bundle.moves.len());
    let state: Vec<f32> = (0..bundle.manifest.hidden).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    (view, previous, state)
}

/// The folder's default engine and the task pool of `shape` over `part`'s classes of `dataset`:
/// what a calibration or a centring runs its tasks on. Views of another grid or size than the
/// model's are refused ([`ExportError::ViewsMismatch`]): a threshold or a centre is of the
/// model's own views.
fn engine_and_tasks(
    bundle: &ModelBundle,
    dataset: &ViewGridDataset,
    split: &ClassSplit,
    part: SplitPart,
    shape: TaskShape,
) -> Result<(Box<dyn PerceptionEngine>, TaskPool)> {
    check_views_fit(dataset, bundle)?;
    let (engine, _) = load_engine(bundle, None)?;
    let classes = split.class_indices(dataset, part)?;
    let pool = TaskPool::new(dataset, &classes, shape).map_err(ExportError::CalibrationTasks)?;
    Ok((engine, pool))
}

/// The open-set tasks a threshold is calibrated on.
#[derive(Clone, Debug)]
pub struct CalibrationOptions {
    /// The false-accept rate to hold, in (0, 1).
    pub false_accept_rate: f64,
    /// The open-set score the threshold applies to (the manifest's `unknown_score`).
    pub score: OpenSetScore,
    /// Tasks, their stream's seed, their shape, unknown classes per task, and the split part.
    pub tasks: u64,
    pub seed: u64,
    pub shape: TaskShape,
    pub unknown_classes: usize,
    pub part: SplitPart,
}

/// Sets the `unknown_below` of the model folder `dir` (and its `unknown_score` to
/// `options.score`) to the lowest threshold of that score at which at most
/// `options.false_accept_rate` of unknown queries are accepted, on open-set tasks of the split
/// part (meta-validation, normally: never the tasks a result is reported on), run through the
/// runtime with the folder's default engine; records how in `unknown_calibration` and rewrites
/// the manifest (format version 3), atomically. Returns the new manifest. The model's id (the
/// manifest's SHA-256) changes with it, so galleries enrolled before must be enrolled again.
pub fn calibrate_unknown(
    dir: &std::path::Path,
    dataset: std::sync::Arc<ViewGridDataset>,
    split: &ClassSplit,
    options: &CalibrationOptions,
) -> Result<Manifest> {
    let rate = options.false_accept_rate;
    if !(rate > 0.0 && rate < 1.0) {
        return Err(ExportError::FalseAcceptRate(rate));
    }
    let bundle = ModelBundle::load(dir)?;
    let (mut engine, pool) = engine_and_tasks(&bundle, &dataset, split, options.part, options.shape)?;
    let (_, scores) = evaluate_open_set(
        &bundle,
        engine.as_mut(),
        dataset.clone(),
        &pool,
        options.tasks,
        options.seed,
        bundle.manifest.policy,
        options.unknown_classes,
    )?;
    let rule = scores.rule_for(options.score, rate);
    let report = scores.report(options.unknown_classes, rule);
    let mut manifest = bundle.manifest.clone();
    manifest.format_version = MODEL_FORMAT_VERSION;
    manifest.unknown_below = rule.below;
    manifest.unknown_score = rule.score;
    manifest.unknown_calibration = Some(UnknownCalibration {
        target_false_accept_rate: rate,
        dataset: dataset.path().file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        part: options.part.key().to_string(),
        tasks: options.tasks,
        seed: options.seed,
        way: options.shape.way,
        shot: options.shape.shot,
        query: options.shape.query,
        unknown_classes: options.unknown_classes,
        false_accept_rate: report.false_accept_rate,
        known_accuracy: report.known_accuracy,
        closed_accuracy: report.closed_accuracy,
        auroc: report.auroc,
    });
    manifest.check_ranges().map_err(|error| ExportError::Manifest {
        dir: dir.to_path_buf(),
        which: "calibrated",
        error,
    })?;
    write_folder(dir, &[MANIFEST_FILE], &[(MANIFEST_FILE, &manifest_bytes(&manifest)?)])?;
    Ok(manifest)
}

/// The tasks a centre is the mean state of.
#[derive(Clone, Debug)]
pub struct CentreOptions {
    /// Tasks, their stream's seed, their shape, and the split part (meta-training, normally: the
    /// classes the network was trained on).
    pub tasks: u64,
    pub seed: u64,
    pub shape: TaskShape,
    pub part: SplitPart,
}

/// Gives the model folder `dir` a centred head (SimpleShot's centring, Wang et al. 2019): the
/// mean of the states its walks end in over `options`' tasks ([`mean_state`], through the
/// folder's default engine and policy) is subtracted from every state before the head sees it,
/// and the head is normalised: to the root mean square length of the centred states when it saw
/// the state itself (so its step sizes act at the lengths they were trained at), keeping its
/// scale when it was normalised already. Rewrites the adaptation file and the manifest (format
/// version 8), together and atomically; returns the new manifest and the centre's spread. The
/// model's id changes, so galleries enrolled before must be enrolled again (their states are
/// kept as they were walked, and stay valid to enroll anew).
pub fn centre_head(
    dir: &std::path::Path,
    dataset: std::sync::Arc<ViewGridDataset>,
    split: &ClassSplit,
    options: &CentreOptions,
) -> Result<(Manifest, f32)> {
    let bundle = ModelBundle::load(dir)?;
    if bundle.manifest.unknown_score == OpenSetScore::Confidence && bundle.manifest.unknown_below > 0.0 {
        return Err(ExportError::ConfidenceThreshold(dir.to_path_buf()));
    }
    let (mut engine, pool) = engine_and_tasks(&bundle, &dataset, split, options.part, options.shape)?;
    let (centre, spread) =
        mean_state(&bundle, engine.as_mut(), dataset, &pool, options.tasks, options.seed, bundle.manifest.policy)?;
    if !(spread.is_finite() && spread > 0.0) {
        return Err(ExportError::StatesDoNotVary(spread));
    }
    let embedding = match bundle.adaptation.embedding {
        Embedding::State => Embedding::Normalised { scale: spread },
        normalised => normalised,
    };
    let adaptation = Adaptation { embedding, centre, ..bundle.adaptation.clone() };
    let adaptation_bytes = adaptation_file(&adaptation);
    let mut manifest = bundle.manifest.clone();
    manifest.format_version = MODEL_FORMAT_VERSION;
    manifest.adaptation.embedding = embedding_name(embedding).into();
    manifest.adaptation.centred = true;
    manifest.files.insert(ADAPTATION_FILE.to_string(), sha256_hex(&adaptation_bytes));
    write_folder(
        dir,
        &[ADAPTATION_FILE, MANIFEST_FILE],
        &[(ADAPTATION_FILE, &adaptation_bytes), (MANIFEST_FILE, &manifest_bytes(&manifest)?)],
    )?;
    Ok((manifest, spread))
}

/// Runs `samples` glimpse steps (real views of `dataset`, random states and previous moves,
/// stream `seed`) through the native engine and tract, and returns the largest absolute
/// difference of any output.
pub fn verify_native(dataset: &ViewGridDataset, bundle: &ModelBundle, samples: usize, seed: u64) -> Result<f32> {
    check_views_fit(dataset, bundle)?;
    let mut native = native_engine(bundle, None)?;
    let mut tract = TractEngine::new(bundle)?;
    largest_difference(dataset, bundle, &mut native, &mut tract, samples, seed)
}

/// Refuses a dataset whose views are not the model's grid and size.
fn check_views_fit(dataset: &ViewGridDataset, bundle: &ModelBundle) -> Result<()> {
    if dataset.grid() != &bundle.grid || dataset.image_size() != bundle.manifest.image.size {
        return Err(ExportError::ViewsMismatch(dataset.path().to_path_buf()));
    }
    Ok(())
}

/// Runs `samples` glimpse steps ([`sample`]: real views of `dataset`, random states and previous
/// moves, stream `seed`) through engines `a` and `b` and returns the largest absolute difference
/// of any output.
fn largest_difference(
    dataset: &ViewGridDataset,
    bundle: &ModelBundle,
    a: &mut dyn PerceptionEngine,
    b: &mut dyn PerceptionEngine,
    samples: usize,
    seed: u64,
) -> Result<f32> {
    if samples == 0 {
        return Err(ExportError::NoVerifiedSteps);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let m = bundle.moves.len();
    let mut worst = 0f32;
    for _ in 0..samples {
        let (view, previous, state) = sample(dataset, bundle, &mut rng);
        let (mut a_state, mut a_logits) = (state.clone(), vec![0f32; m]);
        let (mut b_state, mut b_logits) = (state, vec![0f32; m]);
        a.step(&view, previous, &mut a_state, &mut a_logits)?;
        b.step(&view, previous, &mut b_state, &mut b_logits)?;
        worst = worse(worst, max_abs_diff(&[a_state, a_logits].concat(), &[b_state, b_logits].concat()));
    }
    Ok(worst)
}

/// Gives the model folder `dir` the weights file `name` and its new `manifest`, together
/// ([`write_folder`]).
fn write_with_manifest(dir: &std::path::Path, name: &str, bytes: &[u8], manifest: &Manifest) -> Result<()> {
    write_folder(dir, &[name, MANIFEST_FILE], &[(name, bytes), (MANIFEST_FILE, &manifest_bytes(manifest)?)])
}

/// Gives the model folder `dir` (of any readable format version) the native weights file made
/// from its own `perception.onnx`, verified against tract on `samples` glimpse steps of
/// `dataset`'s views; rewrites the manifest in the current format version. Returns the new manifest.
pub fn add_weights(
    dir: &std::path::Path,
    dataset: &ViewGridDataset,
    samples: usize,
    tolerance: f32,
) -> Result<Manifest> {
    let bundle = ModelBundle::load(dir)?;
    let graph = tract_onnx::pb::ModelProto::decode(bundle.perception.as_slice())
        .map_err(|source| ExportError::NotOnnx { dir: dir.to_path_buf(), source })?;
    let arch = weights::architecture(&graph, bundle.manifest.image.size)?;
    let bytes = weights::weights_file(&graph, &arch)?;
    let mut manifest = bundle.manifest.clone();
    let (bundle, native) = with_weights(bundle, bytes.clone())?;
    let diff = verify_native(dataset, &bundle, samples, 1)?;
    if !(diff <= tolerance) {
        return Err(ExportError::NativeMismatch { diff, tolerance });
    }
    manifest.format_version = MODEL_FORMAT_VERSION;
    manifest.native = Some(NativeSpec { samples, max_abs_diff_tract: diff, tolerance, ..native });
    manifest.files.insert(WEIGHTS_FILE.to_string(), sha256_hex(&bytes));
    write_with_manifest(dir, WEIGHTS_FILE, &bytes, &manifest)?;
    Ok(manifest)
}

/// How [`add_int8`] calibrates and checks.
#[derive(Clone, Debug)]
pub struct Int8Options {
    /// The split part whose objects' views calibrate the activation scales (never meta-test).
    pub part: SplitPart,
    /// Calibration views (walks of T glimpses from the zero state, each glimpse a random view of a
    /// random object of the part with a random previous move), and their stream's seed.
    pub views: usize,
    pub seed: u64,
    /// Glimpse steps compared against the f32 engine, and the largest difference allowed.
    pub samples: usize,
    pub tolerance: f32,
    /// Element type 2 ([`Precision::Int8Conv`]): the convolutions int8 too, for CPUs with int8
    /// dot products; else element type 1 (dense layers only).
    pub convolutions: bool,
}

/// Headroom of the fusion and GRU inputs' int16 range over the largest value calibration saw:
/// inputs up to twice that are represented, beyond it they saturate; 14 bits remain for the
/// calibrated range.
pub const INT8_ACTIVATION_HEADROOM: f32 = 2.0;

/// Gives the model folder `dir` (which must have the f32 native weights) `perception.int8.weights`:
/// its dense layers quantised to int8 per output row (`quantize_file`; with
/// `options.convolutions` every block's convolution per output channel too, `quantize_file_as`), their inputs' int16
/// scales calibrated on `options.views` real views of the split part (the f32 engine's largest
/// fusion and GRU inputs, times [`INT8_ACTIVATION_HEADROOM`]; the state's scale is fixed by the
/// GRU's range, |h| < 1). Verified against the f32 engine on `options.samples` glimpse steps,
/// or nothing is written. Rewrites the manifest (format version 4, `int8` section) atomically;
/// the model's id changes with it. Returns the new manifest.
pub fn add_int8(
    dir: &std::path::Path,
    dataset: &ViewGridDataset,
    split: &ClassSplit,
    options: &Int8Options,
) -> Result<Manifest> {
    let mut bundle = ModelBundle::load(dir)?;
    check_views_fit(dataset, &bundle)?;
    if options.views == 0 || options.samples == 0 {
        return Err(ExportError::NoCalibrationSamples);
    }
    let mut engine = native_engine(&bundle, None)?;
    let arch: Architecture = *engine.model().architecture();
    let classes = split.class_indices(dataset, options.part)?;
    let objects: Vec<usize> = classes.iter().flat_map(|&c| dataset.objects_of_class(c).iter().copied()).collect();
    if objects.is_empty() {
        return Err(ExportError::EmptyPart { dataset: dataset.path().to_path_buf(), part: options.part.key() });
    }
    engine.observe_activations();
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let (mut state, mut logits) = (vec![0f32; arch.hidden], vec![0f32; arch.moves]);
    let grid = dataset.grid();
    let glimpses = bundle.manifest.glimpses;
    for i in 0..options.views {
        // Walks of T glimpses from the zero state, as recognition runs them, so the states are
        // real ones too.
        if i % glimpses == 0 {
            state.fill(0.0);
        }
        let object = objects[rng.random_range(0..objects.len())];
        let pose = grid.pose_at(rng.random_range(0..grid.view_count())).expect("index below count");
        let view = bundle.normalize(dataset.view(object, pose));
        engine.step(&view, rng.random_range(0..arch.moves), &mut state, &mut logits)?;
    }
    let ranges = engine.activation_ranges().expect("observed above");
    if !ranges[..2].iter().all(|r| r.is_finite() && *r > 0.0) {
        return Err(ExportError::NoActivation(format!("{ranges:?}")));
    }
    let scales: [f32; ACTIVATION_SCALES] = [
        ranges[0] * INT8_ACTIVATION_HEADROOM / INT16_MAX_CODE,
        ranges[1] * INT8_ACTIVATION_HEADROOM / INT16_MAX_CODE,
        1.0 / INT16_MAX_CODE,
    ];
    // Element type 2: each block's input as int8 codes of its calibrated range, the largest
    // |value| seen (the later blocks' inputs are ReLU outputs, the view's pixels are at least 0
    // for the shipped normalisation, so mostly the 127 positive codes are in use; larger inputs
    // saturate). Clipping
    // below the range was tried on the shipped model and is worse: at 0.7 and 0.5 of it the
    // largest difference from f32 grows from 0.20 to 0.22 and 0.52.
    let precision = if options.convolutions { Precision::Int8Conv } else { Precision::Int8Dense };
    let conv_ranges: Vec<f32> = match precision {
        Precision::Int8Conv => engine.conv_input_ranges().expect("observed above")[..arch.blocks].to_vec(),
        _ => Vec::new(),
    };
    if !conv_ranges.iter().all(|r| r.is_finite() && *r > 0.0) {
        return Err(ExportError::NoActivation(format!("block inputs {conv_ranges:?}")));
    }
    let conv_scales: Vec<f32> = conv_ranges.iter().map(|r| r / INT8_ACTIVATION_MAX_CODE).collect();
    let f32_words = bundle.weights.clone().expect("the f32 engine loaded");
    let mut words = vec![0f32; arch.file_words_for(precision)?];
    quantize_file_as(&f32_words, precision, &[&scales[..], &conv_scales].concat(), &mut words)?;
    let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_bits().to_le_bytes()).collect();
    bundle.int8_weights = Some(check_weights(&bytes, &bundle.manifest, bundle.moves.len(), precision)?.into());
    // Verification: the same glimpse steps through both engines.
    let mut f32_engine = native_engine(&bundle, None)?;
    let mut int8_engine = native_engine_of(&bundle, Precision::Int8Dense, None)?;
    let worst =
        largest_difference(dataset, &bundle, &mut f32_engine, &mut int8_engine, options.samples, options.seed + 1)?;
    if !(worst <= options.tolerance) {
        return Err(ExportError::Int8Mismatch { worst, tolerance: options.tolerance });
    }
    let mut manifest = bundle.manifest.clone();
    manifest.format_version = MODEL_FORMAT_VERSION;
    manifest.int8 = Some(Int8Spec {
        file: INT8_WEIGHTS_FILE.to_string(),
        weights_bytes: bytes.len(),
        weights: match precision {
            Precision::Int8Conv => "int8 dense layers (fusion, GRU, policy), symmetric, one scale per output row; \
                 int8 convolutions, symmetric, one scale per output channel"
                .into(),
            _ => {
                "int8 dense layers (fusion, GRU, policy), symmetric, one scale per output row; convolutions f32".into()
            }
        },
        activations: match precision {
            Precision::Int8Conv => "int16 inputs of the dense layers, symmetric, one scale per layer input; \
                 int8 inputs of the convolutions (the view for block 0), one scale per block"
                .into(),
            _ => "int16 inputs of the dense layers, symmetric, one scale per layer input".into(),
        },
        activation_scales: scales,
        calibration_dataset: dataset.path().file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        calibration_part: options.part.key().to_string(),
        calibration_views: options.views,
        calibration_seed: options.seed,
        calibration_ranges: ranges,
        conv_activation_scales: conv_scales,
        conv_calibration_ranges: conv_ranges,
        samples: options.samples,
        max_abs_diff_f32: worst,
    });
    manifest.files.insert(INT8_WEIGHTS_FILE.to_string(), sha256_hex(&bytes));
    manifest.check_ranges().map_err(|error| ExportError::Manifest { dir: dir.to_path_buf(), which: "new", error })?;
    write_with_manifest(dir, INT8_WEIGHTS_FILE, &bytes, &manifest)?;
    Ok(manifest)
}

/// Runs `samples` glimpse steps (real views of `dataset`, random states and previous moves,
/// stream `seed`) through the candle network, tract and candle-onnx, and returns the largest
/// differences against candle.
pub fn verify(
    trained: &TrainedRun,
    dataset: &ViewGridDataset,
    bundle: &ModelBundle,
    samples: usize,
    seed: u64,
) -> Result<Differences> {
    if samples == 0 {
        return Err(ExportError::NoVerifiedSteps);
    }
    let net = &trained.learner.net;
    let (s, m, h) = (net.image_size, net.moves.len(), net.config.hidden);
    let mut engine = TractEngine::new(bundle)?;
    let onnx_path = tempfile::Builder::new().suffix(".onnx").tempfile()?;
    std::fs::write(onnx_path.path(), &bundle.perception)?;
    let candle_graph = candle_onnx::read_file(onnx_path.path())?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut worst = Differences { tract: 0.0, candle_onnx: 0.0, candle_us: 0.0, tract_us: 0.0, candle_onnx_us: 0.0 };
    let micros = |clock: std::time::Instant| clock.elapsed().as_secs_f64() * 1e6 / samples as f64;
    let device = Device::Cpu;
    for _ in 0..samples {
        let (view, previous, state) = sample(dataset, bundle, &mut rng);
        let mut one_hot = vec![0f32; m];
        one_hot[previous] = 1.0;
        let view_t = Tensor::from_vec(view.clone(), (1, 1, s, s), &device)?;
        let move_t = Tensor::from_vec(one_hot, (1, m), &device)?;
        let state_t = Tensor::from_vec(state.clone(), (1, h), &device)?;
        let clock = std::time::Instant::now();
        let (next, logits) = net.step(&view_t, &move_t, &state_t, false)?;
        worst.candle_us += micros(clock);
        let reference: Vec<f32> =
            [next.flatten_all()?.to_vec1::<f32>()?, logits.flatten_all()?.to_vec1::<f32>()?].concat();

        let mut tract_state = state.clone();
        let mut tract_logits = vec![0f32; m];
        let clock = std::time::Instant::now();
        engine.step(&view, previous, &mut tract_state, &mut tract_logits)?;
        worst.tract_us += micros(clock);
        worst.tract = worse(worst.tract, max_abs_diff(&[tract_state, tract_logits].concat(), &reference));

        let inputs = HashMap::from([
            (INPUT_VIEW.to_string(), view_t),
            (INPUT_PREVIOUS_MOVE.to_string(), move_t),
            (INPUT_STATE.to_string(), state_t),
        ]);
        let clock = std::time::Instant::now();
        let outputs = candle_onnx::simple_eval(&candle_graph, inputs)?;
        worst.candle_onnx_us += micros(clock);
        let get = |name: &str| -> Result<Vec<f32>> {
            Ok(outputs
                .get(name)
                .ok_or_else(|| ExportError::MissingOutput(name.to_string()))?
                .flatten_all()?
                .to_vec1::<f32>()?)
        };
        let onnx_values = [get(OUTPUT_STATE)?, get(OUTPUT_POLICY)?].concat();
        worst.candle_onnx = worse(worst.candle_onnx, max_abs_diff(&onnx_values, &reference));
    }
    Ok(worst)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nan_difference_is_never_dropped() {
        assert_eq!(max_abs_diff(&[1.0, 2.0], &[1.5, 2.0]), 0.5);
        assert!(max_abs_diff(&[1.0, f32::NAN, 3.0], &[1.0, 2.0, 3.0]).is_nan(), "f32::max would say 0");
        assert!(max_abs_diff(&[f32::NAN], &[f32::NAN]).is_nan());
        assert_eq!(max_abs_diff(&[1.0], &[1.0, 2.0]), f32::INFINITY, "lengths differ");
        assert!(worse(0.0, f32::NAN).is_nan() && worse(f32::NAN, 0.0).is_nan());
        assert_eq!(worse(1e-6, 2e-6), 2e-6);
        // A NaN difference fails the check every caller makes.
        let tolerance = 1e-4f32;
        assert!(!(worse(0.0, f32::NAN) <= tolerance));
    }
}
