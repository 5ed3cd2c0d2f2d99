//! Looking at an object: T glimpses through a source, steered by a move policy, into an
//! embedding; and whole enroll/recognize episodes over a dataset's tasks ([`evaluate`]).

use std::cell::Cell;
use std::time::{Duration, Instant};

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::data::dataset::ViewGridDataset;
use crate::data::episode::{mean_ci95, move_rng, PoolError, TaskPool};
use crate::engine::{EngineError, PerceptionEngine};
use crate::gallery_file::new_gallery;
use crate::model_folder::ModelBundle;
use crate::open_set::OpenSetScores;
use crate::source::{DatasetSource, SourceError, ViewSource};
use crate::view::{frame_to_view, Frame};
use metaview_core::gallery::{GalleryError, UnknownRule};
use metaview_core::geometry::{Move, Pose};
use metaview_core::selection::{MovePolicy, WalkSettings};
use metaview_core::walk::{walk, Camera, WalkError};

/// The runtime's name of a move policy, as `--policy` takes it and the reports print it:
/// `metaview` for the greedy learned policy, the core's [`MovePolicy::name`] for the others.
pub const fn policy_name(policy: MovePolicy) -> &'static str {
    match policy {
        MovePolicy::Greedy => "metaview",
        other => other.name(),
    }
}

fn serialize_policy<S: serde::Serializer>(policy: &MovePolicy, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(policy_name(*policy))
}

/// One glimpse of an observation.
#[derive(Clone, Debug, Serialize)]
pub struct Glimpse {
    /// Grid pose `(elevation index, azimuth index)` and angles in degrees.
    pub pose: (u8, u16),
    pub elevation_deg: f32,
    pub azimuth_deg: f32,
    /// The move that led here (none for the first glimpse).
    pub moved: Option<(i8, i8)>,
    /// Time to get and convert the frame, and to run the network.
    pub capture_ms: f64,
    pub network_ms: f64,
}

/// What T glimpses of one object gave.
#[derive(Clone, Debug)]
pub struct Observation {
    /// The final state `[H]`.
    pub embedding: Vec<f32>,
    pub glimpses: Vec<Glimpse>,
    /// The views seen, `S * S` pixels each, in order.
    pub views: Vec<Vec<u8>>,
}

/// Why looking at an object failed.
#[derive(Debug, thiserror::Error)]
pub enum ObserveError {
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error("perception: {0}")]
    Engine(#[from] EngineError),
    /// An engine failure with the backend's own reason.
    #[error("perception: {0}")]
    EngineFailed(String),
    #[error(transparent)]
    Gallery(#[from] GalleryError),
    #[error("{0}")]
    Walk(String),
    #[error("the task pool: {0}")]
    Pool(#[from] PoolError),
}

/// A host [`ViewSource`] as the device core's [`Camera`]: each frame converted as the manifest
/// says, the time it took kept in `capture`.
struct SourceCamera<'a> {
    source: &'a mut dyn ViewSource,
    bundle: &'a ModelBundle,
    views: Vec<Vec<u8>>,
    capture: &'a Cell<Duration>,
}

impl SourceCamera<'_> {
    fn take(&mut self, clock: Instant, pose: Pose, frame: Frame, view: &mut [f32]) -> Result<Pose, SourceError> {
        let pixels = frame_to_view(&frame, self.bundle.manifest.image.size as u32)
            .map_err(|e| SourceError { source_name: self.source.frame_name(), message: e.to_string() })?;
        self.bundle.normalize_into(&pixels, view);
        self.views.push(pixels);
        self.capture.set(clock.elapsed());
        Ok(pose)
    }
}

impl Camera for SourceCamera<'_> {
    type Error = SourceError;

    fn start(&mut self, view: &mut [f32]) -> Result<Pose, SourceError> {
        let clock = Instant::now();
        let (pose, frame) = self.source.start()?;
        self.take(clock, pose, frame, view)
    }

    fn step(&mut self, mv: Move, view: &mut [f32]) -> Result<Pose, SourceError> {
        let clock = Instant::now();
        let (pose, frame) = self.source.step(mv)?;
        self.take(clock, pose, frame, view)
    }
}

/// An engine whose every step is timed into `network`.
struct Timed<'a, E: ?Sized> {
    engine: &'a mut E,
    network: &'a Cell<Duration>,
}

impl<E: PerceptionEngine + ?Sized> PerceptionEngine for Timed<'_, E> {
    fn hidden(&self) -> usize {
        self.engine.hidden()
    }
    fn move_count(&self) -> usize {
        self.engine.move_count()
    }
    fn step(
        &mut self,
        view: &[f32],
        previous: usize,
        state: &mut [f32],
        logits: &mut [f32],
    ) -> Result<(), EngineError> {
        let clock = Instant::now();
        let result = self.engine.step(view, previous, state, logits);
        self.network.set(clock.elapsed());
        result
    }
    fn failure(&self) -> Option<&str> {
        self.engine.failure()
    }
}

/// Looks at the object in front of `source` for the model's T glimpses (one for
/// [`MovePolicy::OneView`]) through the device core's loop ([`walk`]), choosing moves by
/// `policy` (`rng` for the random one). `on_glimpse` is called after each glimpse, before the
/// next move.
pub fn observe(
    bundle: &ModelBundle,
    engine: &mut dyn PerceptionEngine,
    source: &mut dyn ViewSource,
    policy: MovePolicy,
    rng: &mut ChaCha8Rng,
    mut on_glimpse: impl FnMut(&Glimpse),
) -> Result<Observation, ObserveError> {
    let (grid, moves) = (&bundle.grid, &bundle.moves);
    let size = bundle.manifest.image.size;
    let (capture, network) = (Cell::new(Duration::ZERO), Cell::new(Duration::ZERO));
    let mut camera = SourceCamera { source, bundle, views: Vec::new(), capture: &capture };
    let mut timed = Timed { engine, network: &network };
    let mut state = vec![0f32; timed.hidden()];
    let mut logits = vec![0f32; timed.move_count()];
    let mut view = vec![0f32; size * size];
    let mut record = Vec::with_capacity(bundle.manifest.glimpses);
    let walked = walk(
        grid,
        moves,
        &WalkSettings::new(policy, bundle.manifest.glimpses),
        &mut timed,
        &mut camera,
        &mut view,
        &mut state,
        &mut logits,
        |n| rng.random_range(0..n),
        |event| {
            let pose = event.pose;
            let (elevation_deg, azimuth_deg) = grid.angles_deg(pose);
            let glimpse = Glimpse {
                pose: (pose.elevation, pose.azimuth),
                elevation_deg,
                azimuth_deg,
                moved: event.moved.and_then(|k| moves.get(k)).map(|m| (m.d_elevation, m.d_azimuth)),
                capture_ms: ms(capture.get()),
                network_ms: ms(network.get()),
            };
            on_glimpse(&glimpse);
            record.push(glimpse);
        },
    );
    match walked {
        Ok(_) => Ok(Observation { embedding: state, glimpses: record, views: camera.views }),
        Err(WalkError::Camera(e)) => Err(e.into()),
        Err(WalkError::Engine(e @ EngineError::Backend(_))) => match timed.failure() {
            Some(reason) => Err(ObserveError::EngineFailed(format!("{e}: {reason}"))),
            None => Err(e.into()),
        },
        Err(WalkError::Engine(e)) => Err(e.into()),
        Err(e @ (WalkError::Glimpses(_) | WalkError::OffGrid | WalkError::Policy(_))) => {
            Err(ObserveError::Walk(e.to_string()))
        }
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Looks at `object` of `dataset` from `start` ([`observe`] through a [`DatasetSource`]).
#[allow(clippy::too_many_arguments)]
fn look_at(
    bundle: &ModelBundle,
    engine: &mut dyn PerceptionEngine,
    dataset: &std::sync::Arc<ViewGridDataset>,
    object: usize,
    start: Pose,
    policy: MovePolicy,
    rng: &mut ChaCha8Rng,
    on_glimpse: impl FnMut(&Glimpse),
) -> Result<Observation, ObserveError> {
    let mut source = DatasetSource::new(dataset.clone(), object, start);
    observe(bundle, engine, &mut source, policy, rng, on_glimpse)
}

/// The mean of the states a walk ends in, over every support and query object of tasks
/// `0..tasks` of `pool`'s stream `seed` (the walks [`evaluate`] makes of them), and the root mean
/// square length of the states less that mean. The centre of a centred head
/// ([`metaview_core::gallery::Head::centre`]) is this mean over meta-training tasks.
pub fn mean_state(
    bundle: &ModelBundle,
    engine: &mut dyn PerceptionEngine,
    dataset: std::sync::Arc<ViewGridDataset>,
    pool: &TaskPool,
    tasks: u64,
    seed: u64,
    policy: MovePolicy,
) -> Result<(Vec<f32>, f32), ObserveError> {
    let hidden = engine.hidden();
    let (mut sum, mut squares, mut count) = (vec![0f64; hidden], 0f64, 0usize);
    for i in 0..tasks {
        let task = pool.sample(seed, i);
        let mut rng = move_rng(seed, i);
        for item in task.support.iter().chain(&task.query) {
            let seen = look_at(bundle, engine, &dataset, item.object, item.start, policy, &mut rng, |_| {})?;
            for (s, &v) in sum.iter_mut().zip(&seen.embedding) {
                *s += v as f64;
            }
            squares += seen.embedding.iter().map(|&v| v as f64 * v as f64).sum::<f64>();
            count += 1;
        }
    }
    let n = count.max(1) as f64;
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    // E|x - mean|^2 = E|x|^2 - |mean|^2 (at least 0 against rounding).
    let spread = (squares / n - mean.iter().map(|m| m * m).sum::<f64>()).max(0.0).sqrt();
    Ok((mean.iter().map(|&m| m as f32).collect(), spread as f32))
}

/// Accuracy of whole enroll/recognize episodes.
#[derive(Clone, Debug, Serialize)]
pub struct RuntimeEvaluation {
    pub tasks: usize,
    pub accuracy: f64,
    pub ci95: f64,
    #[serde(serialize_with = "serialize_policy")]
    pub policy: MovePolicy,
    /// Mean network time per glimpse, milliseconds.
    pub network_ms_per_glimpse: f64,
}

/// Runs tasks `0..tasks` of `pool`'s stream `seed` through the runtime: every support object is
/// looked at and enrolled under its task label, the gallery adapted, every query recognized.
/// The tasks and start views are the trainer's for the same seed; random moves come from the
/// same per-task stream, drawn object by object.
pub fn evaluate(
    bundle: &ModelBundle,
    engine: &mut dyn PerceptionEngine,
    dataset: std::sync::Arc<ViewGridDataset>,
    pool: &TaskPool,
    tasks: u64,
    seed: u64,
    policy: MovePolicy,
) -> Result<RuntimeEvaluation, ObserveError> {
    evaluate_open_set(bundle, engine, dataset, pool, tasks, seed, policy, 0).map(|(e, _)| e)
}

/// [`evaluate`], and after each task's known queries, the unknown queries of
/// `unknown_classes` further classes ([`TaskPool::sample_unknown`]), whose confidences are
/// collected beside the known queries'. The closed-set accuracy is that of [`evaluate`] on the
/// same tasks, exactly: the unknown queries come after, from streams of their own.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_open_set(
    bundle: &ModelBundle,
    engine: &mut dyn PerceptionEngine,
    dataset: std::sync::Arc<ViewGridDataset>,
    pool: &TaskPool,
    tasks: u64,
    seed: u64,
    policy: MovePolicy,
    unknown_classes: usize,
) -> Result<(RuntimeEvaluation, OpenSetScores), ObserveError> {
    let mut accuracies = Vec::with_capacity(tasks as usize);
    let mut open_set = OpenSetScores::default();
    let mut network = Duration::ZERO;
    let mut glimpses = 0usize;
    let mut gallery = new_gallery(engine.hidden());
    for i in 0..tasks {
        let task = pool.sample(seed, i);
        let unknown = match unknown_classes {
            0 => Vec::new(),
            k => pool.sample_unknown(seed, i, &task, k)?,
        };
        let mut rng = move_rng(seed, i);
        gallery.clear();
        let mut look = |object: usize, start: Pose, rng: &mut ChaCha8Rng| {
            look_at(bundle, engine, &dataset, object, start, policy, rng, |g| {
                network += Duration::from_secs_f64(g.network_ms / 1e3);
                glimpses += 1;
            })
        };
        for item in &task.support {
            let seen = look(item.object, item.start, &mut rng)?;
            gallery.enroll(&format!("label {}", item.label), &seen.embedding)?;
        }
        gallery.adapt(bundle.head())?;
        let mut scores = vec![0f32; gallery.labels().len()];
        let mut correct = 0usize;
        for item in &task.query {
            let seen = look(item.object, item.start, &mut rng)?;
            let decision = gallery.classify(&seen.embedding, UnknownRule::ACCEPT_ALL, &mut scores)?;
            let right = gallery.labels()[decision.class].as_str() == format!("label {}", item.label);
            correct += right as usize;
            open_set.known.push((decision, right));
        }
        for item in &unknown {
            let seen = look(item.object, item.start, &mut rng)?;
            open_set.unknown.push(gallery.classify(&seen.embedding, UnknownRule::ACCEPT_ALL, &mut scores)?);
        }
        accuracies.push(correct as f64 / task.query.len() as f64);
    }
    let (accuracy, ci95) = mean_ci95(&accuracies);
    let evaluation = RuntimeEvaluation {
        tasks: tasks as usize,
        accuracy,
        ci95,
        policy,
        network_ms_per_glimpse: ms(network) / glimpses.max(1) as f64,
    };
    Ok((evaluation, open_set))
}
