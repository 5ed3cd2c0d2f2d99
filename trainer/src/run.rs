//! Training runs: a run folder, the meta-training loop, resuming, evaluation on a split part.
//!
//! A run folder holds `config.toml` (the resolved configuration), `split.json` (the class split
//! used; `instances.json` for intra-instance runs), `metrics.csv` (one row per validation), `accuracy.png` and `entropy.png` (its curves),
//! `latest.safetensors` (weights, optimizer state and the run's progress at the last validation,
//! in one file), `best.safetensors` (weights with the best validation accuracy) and
//! `state.json` (a readable copy of the progress: tasks done, best accuracy). Every file is
//! replaced atomically, and `latest.safetensors` is the commit point: a run killed at any moment
//! resumes from it. Task `i` and its sampled moves depend only on the seed and `i`, so a resumed
//! run repeats an uninterrupted one, bit for bit.
//!
//! - A folder holds a run once it has `latest.safetensors`: a start writes `config.toml` and the
//!   split only once its data, pools and network are ready, and a folder without a checkpoint
//!   (a start that failed, or was killed before its first validation) is started afresh, never
//!   resumed.
//! - `latest.safetensors`'s header also holds the `metrics.csv` rows up to its progress and the
//!   configuration it was trained with. `metrics.csv` is a copy, rewritten from the checkpoint
//!   when a run resumes: a kill between the two writes loses no row. A resume whose
//!   `config.toml` differs from the checkpoint's configuration (but for `optim.tasks`) is refused
//!   unless the change is allowed ([`resume_with`]).
//! - A process that starts or resumes a run holds `run.lock` in its folder (an exclusive
//!   `flock`) for as long as it trains: a second writer gets an error, not a share of the files.
//! - Every file of the folder is read bounded ([`MAX_METRICS_BYTES`], [`MAX_STATE_BYTES`],
//!   [`crate::config::MAX_CONFIG_BYTES`], [`crate::learner::MAX_CHECKPOINT_BYTES`]) and only if
//!   it is a regular file: a FIFO in its place is an error, not a wait.
//! - Training stops with an error at the first non-finite loss or weight, before anything of
//!   that step is saved.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use metaview_core::MoveSet;
use metaview_runtime::atomic::{remove_stale_temporaries, write_atomically, FileLock};
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::data::split::{ClassSplit, InstanceSplit, SplitPart};
use metaview_runtime::limits::{read_limited, ReadError};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, Objective, TrainConfig};
use crate::learner::{
    checkpoint_metadata, load_checkpoint, load_checkpoint_with, save_checkpoint, save_checkpoint_with, Adam, HeadRule,
    Learner, TaskStats, Variant, WeightAverage,
};
use metaview_core::selection::{MovePolicy, WalkSettings};
use metaview_runtime::data::dataset::DatasetError;
use metaview_runtime::data::episode::{mean_ci95, move_rng};
use metaview_runtime::data::episode::{Episode, PoolError, TaskItem, TaskMode, TaskPool, TaskShape};
use metaview_runtime::data::split::SplitError;

/// Why a run could not be started, resumed, trained, evaluated or loaded. The network's and the
/// data layer's own errors pass through whole; a variant that adds context keeps the error it
/// wraps as its source.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Split(#[from] SplitError),
    #[error(transparent)]
    Pool(#[from] PoolError),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
    /// A file or folder of the run that could not be written or created.
    #[error("{}: cannot {action}", path.display())]
    File { path: PathBuf, action: &'static str, source: std::io::Error },
    #[error("{}: corrupt run state", path.display())]
    CorruptState { path: PathBuf, source: serde_json::Error },
    #[error(
        "loss.lookahead_horizon = \"next-visibility\": {} does not record visibility (render it with --occluder-seed)",
        .0.display()
    )]
    NoVisibility(PathBuf),
    #[error("data.intra_class: no class `{class}` in {}", dataset.display())]
    NoClass { class: String, dataset: PathBuf },
    #[error("{}: a seeded split", dataset.display())]
    SeededSplit { dataset: PathBuf, source: SplitError },
    #[error("{part} part of {}", dataset.display())]
    Part { part: &'static str, dataset: PathBuf, source: PoolError },
    #[error("{}: already holds a run; use --resume to continue it", .0.display())]
    Exists(PathBuf),
    /// A file of the run folder that could not be read (not a regular file, too large, ...).
    #[error("{}: {reason}", path.display())]
    Read { path: PathBuf, reason: ReadError },
    #[error("{}: another metaview-train process is training this run; wait for it to finish", .0.display())]
    Locked(PathBuf),
    #[error(
        "{}: no checkpoint (latest.safetensors) to resume from (a run that failed or stopped before its first validation has none); start it with --out",
        .0.display()
    )]
    NoCheckpoint(PathBuf),
    #[error(
        "{}: differs from the configuration the checkpoint was trained with: {changes}; give --allow-changed-config to train on with it",
        path.display()
    )]
    ChangedConfig { path: PathBuf, changes: String },
    #[error(
        "training stopped at task {task}: {what} is not finite (NaN or infinite); nothing of this step was saved (is optim.learning_rate too large?)"
    )]
    NonFinite { task: u64, what: String },
    #[error("{}: --tasks {tasks} is fewer than the {done} tasks the run has trained", dir.display())]
    FewerTasks { dir: PathBuf, tasks: u64, done: u64 },
    #[error("{}: --tasks", dir.display())]
    Tasks { dir: PathBuf, source: ConfigError },
    #[error("optim.init_from")]
    InitFrom(#[source] candle_core::Error),
    #[error("optim.teacher {}: {why}", dir.display())]
    Teacher { dir: PathBuf, why: String },
}

/// The run module's results.
pub type Result<T, E = RunError> = std::result::Result<T, E>;

/// Largest `metrics.csv` read, in bytes: [`crate::config::MAX_VALIDATIONS`] rows of about 150
/// bytes, four times over.
pub const MAX_METRICS_BYTES: u64 = 64 << 20;
/// Largest `state.json` read, in bytes (it holds three numbers).
pub const MAX_STATE_BYTES: u64 = 64 << 10;

/// The run folder's files that are replaced by atomic writes: a writer that holds the folder's
/// lock removes the temporary files that a killed writer left of them.
const RUN_FILES: [&str; 9] = [
    "config.toml",
    "split.json",
    "instances.json",
    "metrics.csv",
    "accuracy.png",
    "entropy.png",
    "latest.safetensors",
    "best.safetensors",
    "state.json",
];

/// Seed offset of the validation task stream (disjoint from training's).
const VALIDATION_STREAM: u64 = 0x7661_6c69_6461_7465;

/// Progress saved beside the checkpoint.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    pub tasks_done: u64,
    pub best_validation_accuracy: f64,
    pub best_at_tasks: u64,
}

/// One validation row of `metrics.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricsRow {
    pub tasks: u64,
    pub seconds: f64,
    pub train: TaskStats,
    pub validation_accuracy: f64,
    pub validation_ci95: f64,
    pub validation_entropy: f64,
    pub distinct_first_moves: usize,
}

const METRICS_HEADER: &str = "tasks,seconds,loss,cross_entropy,reinforce,entropy,train_accuracy,val_accuracy,val_ci95,val_policy_entropy,val_distinct_first_moves,lookahead,lookahead_variance";

impl MetricsRow {
    fn csv(&self) -> String {
        let t = &self.train;
        format!(
            "{},{:.1},{:.5},{:.5},{:.5},{:.5},{:.4},{:.4},{:.4},{:.4},{},{:.5},{:.5}",
            self.tasks,
            self.seconds,
            t.loss,
            t.cross_entropy,
            t.reinforce,
            t.entropy,
            t.accuracy,
            self.validation_accuracy,
            self.validation_ci95,
            self.validation_entropy,
            self.distinct_first_moves,
            t.lookahead,
            t.lookahead_variance
        )
    }
}

/// How a dataset's objects are divided among meta-training, meta-validation and meta-testing.
#[derive(Clone, Debug, PartialEq)]
pub enum Partition {
    /// Disjoint classes (category and inter-category instance tasks).
    Classes(ClassSplit),
    /// The instances of one class, cut into train / validation / test (by default 60 / 15 /
    /// 25 %; intra-category instance tasks).
    Instances { class: usize, train: Vec<usize>, val: Vec<usize>, test: Vec<usize> },
}

impl Partition {
    /// The instance partition of `class`, drawn with `seed`: `fractions[0]` of the instances
    /// held out for meta-testing, then `fractions[1]` of the rest for meta-validation.
    pub fn instances(dataset: &ViewGridDataset, class: usize, fractions: [f64; 2], seed: u64) -> Partition {
        let outer = InstanceSplit::seeded(dataset.objects_of_class(class), fractions[0], seed);
        let inner = InstanceSplit::seeded(&outer.seen, fractions[1], seed.wrapping_add(1));
        Partition::Instances { class, train: inner.seen, val: inner.held_out, test: outer.held_out }
    }

    /// The object lists (one per class) of `part`.
    pub fn part_classes(&self, dataset: &ViewGridDataset, part: SplitPart) -> Result<Vec<Vec<usize>>> {
        match self {
            Partition::Classes(split) => {
                let classes = split.class_indices(dataset, part)?;
                Ok(classes.iter().map(|&c| dataset.objects_of_class(c).to_vec()).collect())
            }
            Partition::Instances { train, val, test, .. } => Ok(vec![match part {
                SplitPart::MetaTrain => train.clone(),
                SplitPart::MetaVal => val.clone(),
                SplitPart::MetaTest => test.clone(),
            }]),
        }
    }

    /// Writes the partition into a run folder: `split.json`, or `instances.json` with the
    /// class name and the object names of each part.
    pub fn save(&self, dataset: &ViewGridDataset, dir: &Path) -> Result<()> {
        match self {
            Partition::Classes(split) => Ok(split.save(&dir.join("split.json"))?),
            Partition::Instances { class, train, val, test } => {
                let names =
                    |objects: &[usize]| objects.iter().map(|&o| dataset.objects()[o].name.clone()).collect::<Vec<_>>();
                let json = serde_json::json!({
                    "class": dataset.classes()[*class], "meta_train": names(train), "meta_val": names(val), "meta_test": names(test),
                });
                write_text(&dir.join("instances.json"), &serde_json::to_string_pretty(&json)?)
            }
        }
    }
}

/// A dataset with its partition, ready to draw tasks from.
pub struct TaskData {
    pub dataset: ViewGridDataset,
    pub partition: Partition,
}

impl TaskData {
    /// Opens `config.data.dataset` and its partition: for intra-instance tasks the instances of
    /// `data.intra_class`; otherwise the class split file, or a seeded 60 / 15 / 25 % split.
    pub fn open(config: &TrainConfig) -> Result<TaskData> {
        let dataset = ViewGridDataset::open(&config.data.dataset)?;
        let visibility_teacher = config.loss.lookahead > 0.0
            && config.loss.lookahead_horizon == crate::learner::LookaheadHorizon::NextVisibility;
        if visibility_teacher && !dataset.has_visibility() {
            return Err(RunError::NoVisibility(config.data.dataset.clone()));
        }
        let partition = if config.data.task.mode == TaskMode::IntraInstance {
            let name = &config.data.intra_class;
            let class = dataset
                .class_index(name)
                .ok_or_else(|| RunError::NoClass { class: name.clone(), dataset: config.data.dataset.clone() })?;
            Partition::instances(&dataset, class, config.data.instance_fractions, config.data.split_seed)
        } else if config.data.split.as_os_str().is_empty() {
            let n = dataset.classes().len();
            let test = (n / 4).max(1);
            let val = (n * 15 / 100).max(1);
            Partition::Classes(
                ClassSplit::seeded(dataset.classes(), n.saturating_sub(test + val), val, test, config.data.split_seed)
                    .map_err(|source| RunError::SeededSplit { dataset: config.data.dataset.clone(), source })?,
            )
        } else {
            Partition::Classes(ClassSplit::load(&config.data.split)?)
        };
        Ok(TaskData { dataset, partition })
    }

    /// The many-shot baseline's labels of the meta-training objects: the index of the object's
    /// class among the meta-training classes (category tasks), or one label per object
    /// (instance tasks, where instances are the labels).
    pub fn many_shot_labels(&self, mode: TaskMode) -> Result<HashMap<usize, usize>> {
        let classes = self.partition.part_classes(&self.dataset, SplitPart::MetaTrain)?;
        Ok(match mode {
            TaskMode::Category => {
                classes.iter().enumerate().flat_map(|(k, objects)| objects.iter().map(move |&o| (o, k))).collect()
            }
            _ => classes.iter().flatten().enumerate().map(|(k, &o)| (o, k)).collect(),
        })
    }

    pub fn pool(&self, part: SplitPart, shape: TaskShape) -> Result<TaskPool> {
        let classes = self.partition.part_classes(&self.dataset, part)?;
        TaskPool::from_objects(*self.dataset.grid(), classes, shape).map_err(|source| RunError::Part {
            part: part.key(),
            dataset: self.dataset.path().to_path_buf(),
            source,
        })
    }
}

/// Builds a learner shaped for `config` on `dataset`.
pub fn learner_for(config: &TrainConfig, dataset: &ViewGridDataset) -> Result<Learner> {
    let moves = MoveSet::for_grid(dataset.grid());
    let a = config.adaptation;
    let mut learner = Learner::new(config.model, a, *dataset.grid(), moves, dataset.image_size(), config.optim.seed)?;
    if a.variant == Variant::AllParameters {
        learner.use_all_parameter_step(config.data.task.way, &a, config.loss)?;
    }
    Ok(learner)
}

/// Results of evaluating on many tasks.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Evaluation {
    pub tasks: usize,
    pub accuracy: f64,
    pub ci95: f64,
    /// Per glimpse step before the last: how many distinct moves the queries made.
    pub distinct_moves_per_step: Vec<usize>,
    /// Per step: entropy (nats) of the empirical distribution of the moves made.
    pub move_entropy_per_step: Vec<f64>,
    /// Per step: the most frequent move `(d_elevation, d_azimuth)` and the fraction of queries
    /// that made it.
    pub most_common_move_per_step: Vec<(i8, i8, f64)>,
    /// Where the dataset records visibility: the queries' hidden glimpses per walk
    /// ([`ViewGridDataset::hidden`]), on average.
    pub hidden_glimpses_per_walk: Option<f64>,
    /// Per task, in task order: the query accuracy.
    #[serde(skip)]
    pub task_accuracies: Vec<f64>,
}

impl Evaluation {
    /// The paired difference `self - other` of the accuracy over the same tasks: mean and 95%
    /// confidence half-width of the per-task differences (narrower than the two intervals
    /// side by side, since a task's difficulty cancels); `None` unless both cover as many tasks.
    pub fn paired_difference(&self, other: &Evaluation) -> Option<(f64, f64)> {
        if self.task_accuracies.len() != other.task_accuracies.len() || self.task_accuracies.is_empty() {
            return None;
        }
        let differences: Vec<f64> =
            self.task_accuracies.iter().zip(&other.task_accuracies).map(|(a, b)| a - b).collect();
        Some(mean_ci95(&differences))
    }
}

/// The tasks an evaluation runs: tasks `0 .. tasks` of `pool`'s stream from `seed` (the same
/// seed gives every method the same tasks), each object walked under `walk` (policy, no revisit,
/// largest-move prior, glimpses).
#[derive(Clone, Copy)]
pub struct EvalTasks<'a> {
    pub dataset: &'a ViewGridDataset,
    pub pool: &'a TaskPool,
    pub tasks: u64,
    pub seed: u64,
    pub walk: WalkSettings,
}

impl EvalTasks<'_> {
    /// `f(i, task i, its move stream)` for every task, on the task threads, in task order.
    pub(crate) fn map<T: Send>(&self, f: impl Fn(&Episode, &mut ChaCha8Rng) -> Result<T> + Sync) -> Result<Vec<T>> {
        crate::parallel::map_tasks(self.tasks as usize, |i| {
            f(&self.pool.sample(self.seed, i as u64), &mut move_rng(self.seed, i as u64))
        })
    }
}

/// Accuracy over the tasks of `on`, deployment mode.
pub fn evaluate(learner: &Learner, on: &EvalTasks) -> Result<Evaluation> {
    let steps = on.walk.glimpses().saturating_sub(1);
    let mut counts = vec![vec![0usize; learner.net.moves.len()]; steps];
    let results = on.map(|task, rng| {
        // Only the moves leave the task: the rollout's tensors hold the task's whole graph.
        let (accuracy, rollout) = learner.evaluate_task(on.dataset, task, &on.walk, rng)?;
        let hidden: Option<usize> = task
            .query
            .iter()
            .zip(&rollout.paths)
            .map(|(item, path)| crate::learner::hidden_glimpses(on.dataset, item.object, path))
            .sum();
        Ok((accuracy, rollout.moves, hidden.map(|h| (h, task.query.len()))))
    })?;
    let mut accuracies = Vec::with_capacity(on.tasks as usize);
    let mut hidden_total: Option<(usize, usize)> = on.dataset.has_visibility().then_some((0, 0));
    for (accuracy, walks, hidden) in results {
        accuracies.push(accuracy);
        if let (Some(total), Some((h, n))) = (hidden_total.as_mut(), hidden) {
            *total = (total.0 + h, total.1 + n);
        }
        for moves in &walks {
            for (t, &m) in moves.iter().enumerate() {
                counts[t][m] += 1;
            }
        }
    }
    let (accuracy, ci95) = mean_ci95(&accuracies);
    let distinct_moves_per_step = counts.iter().map(|c| c.iter().filter(|&&k| k > 0).count()).collect();
    let move_entropy_per_step = counts
        .iter()
        .map(|c| {
            let total: usize = c.iter().sum();
            c.iter()
                .filter(|&&k| k > 0)
                .map(|&k| {
                    let p = k as f64 / total as f64;
                    -p * p.ln()
                })
                .sum()
        })
        .collect();
    let most_common_move_per_step = counts
        .iter()
        .map(|c| {
            let total: usize = c.iter().sum();
            let (best, &n) = c.iter().enumerate().max_by_key(|(_, &k)| k).expect("a move set is never empty");
            let mv = learner.net.moves.get(best).expect("index from the move set");
            (mv.d_elevation, mv.d_azimuth, n as f64 / total.max(1) as f64)
        })
        .collect();
    Ok(Evaluation {
        tasks: on.tasks as usize,
        accuracy,
        ci95,
        distinct_moves_per_step,
        move_entropy_per_step,
        most_common_move_per_step,
        hidden_glimpses_per_walk: hidden_total.map(|(h, n)| h as f64 / n.max(1) as f64),
        task_accuracies: accuracies,
    })
}

fn write_text(path: &Path, text: &str) -> Result<()> {
    write_atomically(path, text.as_bytes()).map_err(|source| RunError::File {
        path: path.to_path_buf(),
        action: "write",
        source,
    })
}

/// The text of a run folder's file at `path`, read bounded (`limit`); `None` when it does not
/// exist.
fn read_run_text(path: &Path, limit: u64) -> Result<Option<String>> {
    match read_limited(path, limit) {
        Ok(bytes) => String::from_utf8(bytes).map(Some).map_err(|e| RunError::Read {
            path: path.to_path_buf(),
            reason: ReadError::Io(std::io::Error::new(std::io::ErrorKind::InvalidData, e)),
        }),
        Err(ReadError::Io(e)) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(reason) => Err(RunError::Read { path: path.to_path_buf(), reason }),
    }
}

/// Reads `metrics.csv` rows (as text) up to `tasks`: for checkpoints saved before they carried
/// their rows.
fn metrics_rows_until(dir: &Path, tasks: u64) -> Result<Vec<String>> {
    let Some(text) = read_run_text(&dir.join("metrics.csv"), MAX_METRICS_BYTES)? else { return Ok(Vec::new()) };
    Ok(text
        .lines()
        .skip(1)
        .filter(|l| l.split(',').next().and_then(|t| t.parse::<u64>().ok()).is_some_and(|t| t <= tasks))
        .map(str::to_string)
        .collect())
}

/// The exclusive lock of the run folder `dir` (`dir/run.lock`), held while the value lives;
/// taking it removes what writes killed mid-way left beside the run's files.
pub struct RunLock {
    _lock: FileLock,
}

/// How long [`RunLock::acquire`] waits for another holder.
pub const RUN_LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

impl RunLock {
    /// Takes the lock of `dir` (an existing folder), waiting at most [`RUN_LOCK_WAIT`]: an error
    /// names the lock file when another process holds it. (The short wait covers a lock that a
    /// program being started holds for an instant: a forked child shares its parent's open
    /// files until it runs its program.)
    pub fn acquire(dir: &Path) -> Result<RunLock> {
        let path = dir.join("run.lock");
        let until = std::time::Instant::now() + RUN_LOCK_WAIT;
        let lock = loop {
            let taken = FileLock::try_acquire(&path).map_err(|source| RunError::File {
                path: path.clone(),
                action: "lock",
                source,
            })?;
            match taken {
                Some(lock) => break lock,
                None if std::time::Instant::now() < until => std::thread::sleep(std::time::Duration::from_millis(20)),
                None => return Err(RunError::Locked(path.clone())),
            }
        };
        for name in RUN_FILES {
            remove_stale_temporaries(&dir.join(name)).map_err(|source| RunError::File {
                path: dir.to_path_buf(),
                action: "remove the temporary files of an interrupted write in",
                source,
            })?;
        }
        Ok(RunLock { _lock: lock })
    }
}

/// Starts a run in `dir` (which must not hold a run yet: no `latest.safetensors`; what a failed
/// start left there is replaced).
pub fn start(config: TrainConfig, dir: &Path, progress: bool) -> Result<RunState> {
    std::fs::create_dir_all(dir).map_err(|source| RunError::File {
        path: dir.to_path_buf(),
        action: "create",
        source,
    })?;
    let _lock = RunLock::acquire(dir)?;
    if saved_checkpoint(dir)?.is_some() {
        return Err(RunError::Exists(dir.to_path_buf()));
    }
    train(dir, &config, None, progress)
}

/// Continues the run in `dir` from its last checkpoint, up to its configured task count, or,
/// with `extend_to`, up to that many tasks in all: the new count is written into the run's
/// `config.toml` first. Since the task stream, the moves and the optimizer depend on a task's
/// index and not on the total, an extended run equals a run configured with the larger count
/// from the start (when the first count was a multiple of `optim.tasks_per_batch`).
pub fn resume(dir: &Path, extend_to: Option<u64>, progress: bool) -> Result<RunState> {
    resume_with(dir, extend_to, false, progress)
}

/// [`resume`], and when `allow_changed_config`, also with a `config.toml` that differs from the
/// configuration the checkpoint was trained with (each change is said on stderr); otherwise
/// such a resume is refused. `optim.tasks` may always change.
pub fn resume_with(dir: &Path, extend_to: Option<u64>, allow_changed_config: bool, progress: bool) -> Result<RunState> {
    let _lock = match RunLock::acquire(dir) {
        Err(RunError::File { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            return Err(RunError::NoCheckpoint(dir.to_path_buf()))
        }
        other => other?,
    };
    let saved = saved_checkpoint(dir)?.ok_or_else(|| RunError::NoCheckpoint(dir.to_path_buf()))?;
    let config_path = dir.join("config.toml");
    let mut config = TrainConfig::load(Some(&config_path), &[])?;
    if let Some(trained) = &saved.config {
        let changes = config_changes(trained, &config);
        if !changes.is_empty() && !allow_changed_config {
            return Err(RunError::ChangedConfig { path: config_path, changes: changes.join(", ") });
        }
        for change in &changes {
            eprintln!("warning: {}: resuming with a changed configuration: {change}", config_path.display());
        }
    }
    if let Some(tasks) = extend_to {
        let done = saved.state.tasks_done;
        if tasks < done {
            return Err(RunError::FewerTasks { dir: dir.to_path_buf(), tasks, done });
        }
        config.optim.tasks = tasks;
        config.validate().map_err(|source| RunError::Tasks { dir: dir.to_path_buf(), source })?;
        write_text(&config_path, &config.to_toml())?;
    }
    train(dir, &config, Some(saved), progress)
}

/// The fields in which `now` differs from `trained` (`optim.tasks` aside), as
/// `field: old -> new`, in field order.
fn config_changes(trained: &TrainConfig, now: &TrainConfig) -> Vec<String> {
    fn flatten(prefix: &str, table: &toml::Table, out: &mut std::collections::BTreeMap<String, String>) {
        for (key, value) in table {
            let name = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
            match value {
                toml::Value::Table(t) => flatten(&name, t, out),
                v => {
                    out.insert(name, v.to_string());
                }
            }
        }
    }
    let fields = |c: &TrainConfig| {
        let mut out = std::collections::BTreeMap::new();
        if let Ok(table) = toml::Table::try_from(c) {
            flatten("", &table, &mut out);
        }
        out
    };
    let (before, after) = (fields(trained), fields(now));
    let names: std::collections::BTreeSet<&String> = before.keys().chain(after.keys()).collect();
    let shown = |v: Option<&String>| v.cloned().unwrap_or_else(|| "(default)".into());
    names
        .into_iter()
        .filter(|n| n.as_str() != "optim.tasks" && before.get(*n) != after.get(*n))
        .map(|n| format!("{n}: {} -> {}", shown(before.get(n)), shown(after.get(n))))
        .collect()
}

/// The header entry of `latest.safetensors` that holds the run state: the weights, the optimizer
/// and the progress they belong to change in one atomic write, so a run killed at any moment
/// resumes from a consistent checkpoint. `state.json` is a readable copy, written after it.
const RUN_STATE_ENTRY: &str = "run_state";
/// The header entry of `latest.safetensors` with the `metrics.csv` rows (without the header
/// line, one per line) up to its progress: they commit with the checkpoint.
const METRICS_ENTRY: &str = "metrics";
/// The header entry of `latest.safetensors` with the configuration (TOML) it was trained with.
const CONFIG_ENTRY: &str = "config";

/// What `latest.safetensors` records beside the weights.
pub struct SavedCheckpoint {
    pub state: RunState,
    /// The `metrics.csv` rows up to `state` (`None` for checkpoints saved before they carried
    /// them).
    pub metrics: Option<Vec<String>>,
    /// The configuration the weights were trained with (`None` for older checkpoints).
    pub config: Option<TrainConfig>,
}

/// What the latest checkpoint of `dir` records, or `None` when the folder has none (it holds no
/// run yet). The progress comes from the checkpoint, or from `state.json` for runs saved before
/// the checkpoint carried it.
fn saved_checkpoint(dir: &Path) -> Result<Option<SavedCheckpoint>> {
    let latest = dir.join("latest.safetensors");
    let Some(mut meta) = checkpoint_metadata(&latest)? else { return Ok(None) };
    let state = match meta.remove(RUN_STATE_ENTRY) {
        Some(text) => {
            serde_json::from_str(&text).map_err(|source| RunError::CorruptState { path: latest.clone(), source })?
        }
        None => {
            let path = dir.join("state.json");
            let text = read_run_text(&path, MAX_STATE_BYTES)?.ok_or_else(|| RunError::Read {
                path: path.clone(),
                reason: ReadError::Io(std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "missing, and latest.safetensors holds no run state",
                )),
            })?;
            serde_json::from_str(&text).map_err(|source| RunError::CorruptState { path: path.clone(), source })?
        }
    };
    let metrics = meta.remove(METRICS_ENTRY).map(|text| text.lines().map(str::to_string).collect());
    let config =
        meta.remove(CONFIG_ENTRY).map(|text| toml::from_str::<TrainConfig>(&text)).transpose().map_err(|e| {
            RunError::Config(ConfigError::Parse {
                where_: format!("{} (its config)", latest.display()),
                message: e.to_string(),
            })
        })?;
    Ok(Some(SavedCheckpoint { state, metrics, config }))
}

/// What one meta-batch produced: per task, in task order, its gradients and statistics, and the
/// seconds its forward and backward passes took on its thread.
pub struct BatchOutcome {
    pub grads: Vec<candle_core::backprop::GradStore>,
    pub stats: Vec<TaskStats>,
    pub forward_seconds: Vec<f64>,
    pub backward_seconds: Vec<f64>,
}

/// The many-shot objective's labels: object to label over all training classes, and the count.
pub type ManyShotLabels = (HashMap<usize, usize>, usize);

/// Training tasks `first .. first + batch` of `pool`'s stream: each task's loss and gradients, on
/// up to [`crate::parallel::task_threads`] threads (each task on a private copy of the BatchNorm
/// running statistics, folded back in task order afterwards, so the result does not depend on
/// the thread count).
pub fn train_batch(
    learner: &Learner,
    dataset: &ViewGridDataset,
    pool: &TaskPool,
    config: &TrainConfig,
    many_shot: Option<&ManyShotLabels>,
    first: u64,
    batch: u64,
) -> Result<BatchOutcome> {
    let o = &config.optim;
    let results = crate::parallel::map_tasks(batch as usize, |j| -> Result<_> {
        let index = first + j as u64;
        let mut task = pool.sample(o.seed, index);
        if let Some((labels, count)) = many_shot {
            task = Episode {
                way: *count,
                support: Vec::new(),
                query: task
                    .support
                    .iter()
                    .chain(&task.query)
                    .map(|i| TaskItem { label: labels[&i.object], ..*i })
                    .collect(),
            };
        }
        let mut local = learner.clone();
        local.net = learner.net.with_private_statistics()?;
        let mut rng = move_rng(o.seed, index);
        let walk = WalkSettings {
            policy: o.policy,
            no_revisit: o.no_revisit,
            largest_move_prior: 0.0,
            glimpses: local.net.config.glimpses,
        };
        let started = Instant::now();
        let (loss, stats) = if o.objective == Objective::PolicyHead {
            local.policy_head_loss(dataset, &task, &walk, config.loss, &mut rng)?
        } else if o.objective == Objective::Contrastive {
            local.contrastive_loss(dataset, &task, &walk, config.loss.contrastive_temperature, &mut rng)?
        } else {
            let unknown = if config.loss.unknown > 0.0 {
                pool.sample_unknown(o.seed, index, &task, config.loss.unknown_classes)
                    .map_err(|e| candle_core::Error::Msg(format!("unknown objects of task {index}: {e}")))?
            } else {
                Vec::new()
            };
            local.task_loss(dataset, &task, &unknown, &walk, config.loss, &mut rng)?
        };
        let forward = started.elapsed().as_secs_f64();
        let grads = loss.backward()?;
        Ok((grads, stats, local.net, forward, started.elapsed().as_secs_f64() - forward))
    })?;
    let mut outcome = BatchOutcome {
        grads: Vec::new(),
        stats: Vec::new(),
        forward_seconds: Vec::new(),
        backward_seconds: Vec::new(),
    };
    let mut nets = Vec::with_capacity(results.len());
    for (grads, stats, net, forward, backward) in results {
        outcome.grads.push(grads);
        outcome.stats.push(stats);
        nets.push(net);
        outcome.forward_seconds.push(forward);
        outcome.backward_seconds.push(backward);
    }
    learner.net.absorb_statistics(&nets)?;
    Ok(outcome)
}

/// The self-distillation teacher in the run folder `dir`: a many-shot run on the same split
/// whose classifier has the student's `labels`, with its best weights.
fn load_teacher(dir: &Path, data: &TaskData, labels: usize) -> Result<Learner> {
    let config = TrainConfig::load(Some(&dir.join("config.toml")), &[])?;
    let bad = |why: String| RunError::Teacher { dir: dir.to_path_buf(), why };
    if config.optim.objective != Objective::ManyShot {
        return Err(bad("not a many-shot run (optim.objective)".into()));
    }
    let mut teacher = learner_for(&config, &data.dataset)?;
    teacher.add_classifier(labels)?;
    load_checkpoint(&teacher, None, &dir.join("best.safetensors")).map_err(|e| bad(e.to_string()))?;
    Ok(teacher)
}

/// Trains the run in `dir` (whose lock the caller holds): from `saved`, the folder's latest
/// checkpoint, or afresh, writing `config.toml` and the split once everything the run needs is
/// ready.
fn train(dir: &Path, config: &TrainConfig, saved: Option<SavedCheckpoint>, progress: bool) -> Result<RunState> {
    if config.adaptation.second_order() {
        crate::learner::keep_gradient_graphs();
    }
    let data = TaskData::open(config)?;
    let shape = config.data.task;
    let train_pool = data.pool(SplitPart::MetaTrain, shape)?;
    let val_pool = data.pool(SplitPart::MetaVal, shape)?;
    let mut learner = learner_for(config, &data.dataset)?;
    let many_shot = match config.optim.objective {
        Objective::Meta | Objective::PolicyHead | Objective::Contrastive => None,
        Objective::ManyShot => {
            let labels = data.many_shot_labels(config.data.task.mode)?;
            let count = labels.values().max().map_or(0, |&l| l + 1);
            learner.add_classifier(count)?;
            learner.head_rule = fine_tuning_rule(config);
            if !config.optim.teacher.as_os_str().is_empty() {
                learner.teacher = Some(std::sync::Arc::new(load_teacher(&config.optim.teacher, &data, count)?));
            }
            Some((labels, count))
        }
    };
    let mut adam = Adam::new(&learner, config.optim.learning_rate, config.optim.weight_decay)?;
    let state_path = dir.join("state.json");
    let metrics_path = dir.join("metrics.csv");
    let write_metrics =
        |rows: &[String]| write_text(&metrics_path, &format!("{METRICS_HEADER}\n{}\n", rows.join("\n")));
    let o = &config.optim;
    if saved.is_none() && !o.init_from.as_os_str().is_empty() {
        load_checkpoint(&learner, None, &o.init_from.join("best.safetensors")).map_err(RunError::InitFrom)?;
    }
    // The average starts from the weights the run starts from (a checkpoint's replaces it).
    let mut average = match o.average_tasks {
        0 => None,
        horizon => Some(WeightAverage::new(&learner, horizon, o.tasks_per_batch)?),
    };
    let (mut state, mut rows) = match saved {
        Some(saved) => {
            load_checkpoint_with(&learner, Some(&mut adam), average.as_mut(), &dir.join("latest.safetensors"))?;
            let rows = match saved.metrics {
                Some(rows) => rows,
                None => metrics_rows_until(dir, saved.state.tasks_done)?,
            };
            // The copy catches up with the checkpoint (a kill may have come between the two).
            if !rows.is_empty() {
                write_metrics(&rows)?;
            }
            (saved.state, rows)
        }
        None => {
            // The run can begin: what describes it goes into the folder.
            write_text(&dir.join("config.toml"), &config.to_toml())?;
            (RunState::default(), Vec::new())
        }
    };
    data.partition.save(&data.dataset, dir)?;
    let bar = if progress { indicatif::ProgressBar::new(o.tasks) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} tasks [{elapsed_precise}<{eta_precise}] {per_sec} {msg}",
        )
        .expect("valid template"),
    );
    bar.set_position(state.tasks_done);
    let started = Instant::now();
    let mut interval = (TaskStats::default(), 0u64);
    while state.tasks_done < o.tasks {
        let batch = o.tasks_per_batch.min(o.tasks - state.tasks_done);
        let outcome =
            train_batch(&learner, &data.dataset, &train_pool, config, many_shot.as_ref(), state.tasks_done, batch)?;
        for (j, stats) in outcome.stats.iter().enumerate() {
            if !stats.loss.is_finite() {
                let what = format!("its loss ({})", stats.loss);
                return Err(RunError::NonFinite { task: state.tasks_done + j as u64 + 1, what });
            }
            interval.0.add(stats);
            interval.1 += 1;
        }
        adam.step(&outcome.grads)?;
        if let Some(name) = learner.first_non_finite_var()? {
            let what = format!("weight `{name}` after the outer step of its batch");
            return Err(RunError::NonFinite { task: state.tasks_done + batch, what });
        }
        if let Some(average) = average.as_mut() {
            average.update()?;
        }
        let before = state.tasks_done;
        state.tasks_done += batch;
        bar.set_position(state.tasks_done);
        let n = interval.1.max(1) as f64;
        bar.set_message(format!("loss {:.3} acc {:.3}", interval.0.loss / n, interval.0.accuracy / n));
        let crossed = state.tasks_done / o.validate_every > before / o.validate_every;
        if crossed || state.tasks_done == o.tasks {
            let on = EvalTasks {
                dataset: &data.dataset,
                pool: &val_pool,
                tasks: o.validation_tasks,
                seed: validation_seed(o.seed),
                walk: WalkSettings {
                    policy: deploy_policy(o.policy),
                    no_revisit: o.no_revisit,
                    largest_move_prior: 0.0,
                    glimpses: config.model.glimpses,
                },
            };
            // Validation reads the average, and the best checkpoint keeps it; then the live
            // weights come back for the next step and for `latest.safetensors`.
            if let Some(average) = average.as_mut() {
                average.swap()?;
            }
            let eval = evaluate(&learner, &on)?;
            let s = interval.0;
            let row = MetricsRow {
                tasks: state.tasks_done,
                seconds: started.elapsed().as_secs_f64(),
                train: s.divided(n),
                validation_accuracy: eval.accuracy,
                validation_ci95: eval.ci95,
                validation_entropy: eval.move_entropy_per_step.first().copied().unwrap_or(0.0),
                distinct_first_moves: eval.distinct_moves_per_step.first().copied().unwrap_or(0),
            };
            bar.println(format!(
                "tasks {:>7}: train loss {:.3} acc {:.3} | val acc {:.3} +- {:.3}, first-move entropy {:.2} ({} distinct)",
                row.tasks, row.train.loss, row.train.accuracy, row.validation_accuracy, row.validation_ci95, row.validation_entropy, row.distinct_first_moves
            ));
            rows.push(row.csv());
            interval = (TaskStats::default(), 0);
            if eval.accuracy > state.best_validation_accuracy || state.best_at_tasks == 0 {
                state.best_validation_accuracy = eval.accuracy;
                state.best_at_tasks = state.tasks_done;
                save_checkpoint(&learner, None, &dir.join("best.safetensors"))?;
            }
            if let Some(average) = average.as_mut() {
                average.swap()?;
            }
            let progress = HashMap::from([
                (RUN_STATE_ENTRY.to_string(), serde_json::to_string(&state)?),
                (METRICS_ENTRY.to_string(), rows.join("\n")),
                (CONFIG_ENTRY.to_string(), config.to_toml()),
            ]);
            let latest = dir.join("latest.safetensors");
            save_checkpoint_with(&learner, Some(&adam), average.as_ref(), Some(progress), &latest)?;
            write_metrics(&rows)?;
            crate::plot::draw_run_plots(dir)?;
            write_text(&state_path, &serde_json::to_string_pretty(&state)?)?;
        }
    }
    bar.finish_and_clear();
    Ok(state)
}

/// The policy a model trained with `training` uses at test time: greedy for the learned policy,
/// the same rule for the baselines.
pub fn deploy_policy(training: MovePolicy) -> MovePolicy {
    match training {
        MovePolicy::Sample => MovePolicy::Greedy,
        other => other,
    }
}

/// The head rule of a many-shot run as configured (`adaptation.fine_tune_*`).
pub fn fine_tuning_rule(config: &TrainConfig) -> HeadRule {
    let a = &config.adaptation;
    HeadRule::FineTuned { iterations: a.fine_tune_iterations, rate: a.fine_tune_rate }
}

/// The fine-tuning grid searched by [`tune_fine_tuning`]: iterations x learning rates.
pub const FINE_TUNING_GRID: ([usize; 4], [f64; 4]) = ([10, 30, 100, 300], [0.03, 0.1, 0.3, 1.0]);

/// Meta-validation accuracy of one fine-tuning setting.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct FineTuningScore {
    pub iterations: usize,
    pub rate: f64,
    pub accuracy: f64,
}

/// Tunes the many-shot baseline's fine-tuning (iterations and rate, [`FINE_TUNING_GRID`]) on
/// the tasks of `on` (meta-validation): every task is looked at once (deployment mode) and every
/// setting fits its head to the same support embeddings. Returns the scores, best first.
pub fn tune_fine_tuning(learner: &Learner, on: &EvalTasks) -> Result<Vec<FineTuningScore>> {
    let (iteration_grid, rate_grid) = FINE_TUNING_GRID;
    let settings: Vec<(usize, f64)> =
        iteration_grid.iter().flat_map(|&i| rate_grid.iter().map(move |&r| (i, r))).collect();
    let per_task = on.map(|task, rng| {
        let rollout = learner.look_at_task(on.dataset, task, &on.walk, false, rng)?;
        let ns = task.support.len();
        let support = rollout.embedding.narrow(0, 0, ns)?;
        let query = rollout.embedding.narrow(0, ns, task.query.len())?;
        let labels: Vec<usize> = task.support.iter().map(|i| i.label).collect();
        settings
            .iter()
            .map(|&(iterations, rate)| {
                let head = crate::head::fine_tuned_head(&support, &labels, task.way, iterations, rate)?;
                Ok(crate::learner::query_accuracy(&head.logits(&query)?, task)?)
            })
            .collect::<Result<Vec<f64>>>()
    })?;
    let mut totals = vec![0.0; settings.len()];
    for accuracies in &per_task {
        for (total, accuracy) in totals.iter_mut().zip(accuracies) {
            *total += accuracy;
        }
    }
    let tasks = on.tasks;
    let mut scores: Vec<FineTuningScore> = settings
        .iter()
        .zip(totals)
        .map(|(&(iterations, rate), total)| FineTuningScore { iterations, rate, accuracy: total / tasks.max(1) as f64 })
        .collect();
    scores.sort_by(|a, b| b.accuracy.total_cmp(&a.accuracy));
    Ok(scores)
}

/// The validation task stream of a run seeded `seed`.
pub fn validation_seed(seed: u64) -> u64 {
    seed ^ VALIDATION_STREAM
}

/// A trained run loaded for evaluation: its config and best weights.
pub struct TrainedRun {
    pub dir: PathBuf,
    pub config: TrainConfig,
    pub learner: Learner,
}

impl TrainedRun {
    /// Loads `dir/config.toml` and `dir/best.safetensors`; the learner is shaped for `dataset`.
    pub fn load(dir: &Path, dataset: &ViewGridDataset) -> Result<TrainedRun> {
        let config = TrainConfig::load(Some(&dir.join("config.toml")), &[])?;
        let mut learner = learner_for(&config, dataset)?;
        load_checkpoint(&learner, None, &dir.join("best.safetensors"))?;
        if config.optim.objective == Objective::ManyShot {
            learner.head_rule = fine_tuning_rule(&config);
        }
        Ok(TrainedRun { dir: dir.to_path_buf(), config, learner })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn evaluation(task_accuracies: Vec<f64>) -> Evaluation {
        let (accuracy, ci95) = mean_ci95(&task_accuracies);
        Evaluation {
            tasks: task_accuracies.len(),
            accuracy,
            ci95,
            distinct_moves_per_step: vec![],
            move_entropy_per_step: vec![],
            most_common_move_per_step: vec![],
            hidden_glimpses_per_walk: None,
            task_accuracies,
        }
    }

    #[test]
    fn paired_difference_cancels_what_the_tasks_share() {
        // Task difficulty varies widely, the first policy is always 0.1 better: the paired
        // interval is zero while the two unpaired intervals overlap.
        let a = evaluation(vec![0.9, 0.5, 0.3, 0.7]);
        let b = evaluation(vec![0.8, 0.4, 0.2, 0.6]);
        let (mean, ci95) = a.paired_difference(&b).unwrap();
        assert!((mean - 0.1).abs() < 1e-12 && ci95 < 1e-12, "{mean} +- {ci95}");
        assert!(a.accuracy - a.ci95 < b.accuracy + b.ci95, "unpaired, the intervals overlap");
        let (mean, ci95) = b.paired_difference(&evaluation(vec![0.8, 0.6, 0.2, 0.4])).unwrap();
        assert!(mean.abs() < 1e-12 && (ci95 - 1.96 * (0.08f64 / 3.0 / 4.0).sqrt()).abs() < 1e-12);
        assert_eq!(a.paired_difference(&evaluation(vec![0.5])), None, "different task counts");
    }
}
