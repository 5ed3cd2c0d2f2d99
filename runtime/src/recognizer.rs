//! Looking at an object: T glimpses through a source, steered by a move policy, into an
//! embedding; and whole enroll/recognize episodes over a dataset's tasks ([`evaluate`]).

use std::time::{Duration, Instant};

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::dataset::ViewGridDataset;
use crate::engine::{EngineError, PerceptionEngine};
use crate::episode::{mean_ci95, move_rng, TaskPool};
use crate::gallery::GalleryError;
use crate::gallery_file::HostGallery;
use crate::geometry::{Move, Pose, ViewSet};
use crate::model::ModelBundle;
use crate::selection::greedy_move;
use crate::source::{DatasetSource, SourceError, ViewSource};
use crate::view::to_view;

/// How the next view is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RuntimePolicy {
    /// The learned policy, greedy, never revisiting while an unseen view is reachable.
    Metaview,
    /// A uniformly random move to an unseen view (RandomMultiView).
    Random,
    /// The largest move every time (LargestMultiView).
    Largest,
    /// A single glimpse (RandomOneView).
    OneView,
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
    #[error(transparent)]
    Gallery(#[from] GalleryError),
}

/// Looks at the object in front of `source` for the model's T glimpses (one for
/// [`RuntimePolicy::OneView`]), choosing moves by `policy` (`rng` for the random one). `on_glimpse`
/// is called after each glimpse, before the next move.
pub fn observe(
    bundle: &ModelBundle,
    engine: &mut dyn PerceptionEngine,
    source: &mut dyn ViewSource,
    policy: RuntimePolicy,
    rng: &mut ChaCha8Rng,
    mut on_glimpse: impl FnMut(&Glimpse),
) -> Result<Observation, ObserveError> {
    let (grid, moves) = (&bundle.grid, &bundle.moves);
    let glimpses = if policy == RuntimePolicy::OneView { 1 } else { bundle.manifest.glimpses };
    let size = bundle.manifest.image.size as u32;
    let mut state = vec![0f32; engine.hidden()];
    let mut logits = vec![0f32; engine.move_count()];
    let mut previous = moves.null_index();
    let mut seen = ViewSet::new();
    let mut record = Vec::with_capacity(glimpses);
    let mut moved: Option<Move> = None;
    let mut views = Vec::with_capacity(glimpses);
    for t in 0..glimpses {
        let clock = Instant::now();
        let (pose, frame) = match moved {
            None => source.start()?,
            Some(mv) => source.step(mv)?,
        };
        let view = to_view(&frame, size);
        let input = bundle.normalize(&view);
        views.push(view);
        let capture = clock.elapsed();
        let clock = Instant::now();
        engine.step(&input, previous, &mut state, &mut logits)?;
        let network = clock.elapsed();
        seen.insert(grid.view_index(pose));
        let (elevation_deg, azimuth_deg) = grid.angles_deg(pose);
        let glimpse = Glimpse {
            pose: (pose.elevation, pose.azimuth),
            elevation_deg,
            azimuth_deg,
            moved: moved.map(|m| (m.d_elevation, m.d_azimuth)),
            capture_ms: ms(capture),
            network_ms: ms(network),
        };
        on_glimpse(&glimpse);
        record.push(glimpse);
        if t + 1 < glimpses {
            let k = next_move(bundle, policy, pose, &seen, &logits, rng);
            moved = Some(moves.get(k).expect("index from the move set"));
            previous = k;
        }
    }
    Ok(Observation { embedding: state, glimpses: record, views })
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn next_move(
    bundle: &ModelBundle,
    policy: RuntimePolicy,
    pose: Pose,
    seen: &ViewSet,
    logits: &[f32],
    rng: &mut ChaCha8Rng,
) -> usize {
    let (grid, moves) = (&bundle.grid, &bundle.moves);
    match policy {
        RuntimePolicy::Metaview | RuntimePolicy::OneView => greedy_move(grid, moves, pose, seen, logits),
        RuntimePolicy::Largest => moves.index(moves.largest()).expect("the largest move is in the set"),
        RuntimePolicy::Random => {
            let unseen: Vec<usize> = (0..moves.len())
                .filter(|&k| !seen.contains(grid.view_index(grid.apply(pose, moves.get(k).expect("k < len")))))
                .collect();
            let pool: Vec<usize> = if unseen.is_empty() { (0..moves.len()).collect() } else { unseen };
            pool[rng.random_range(0..pool.len())]
        }
    }
}

/// Accuracy of whole enroll/recognize episodes.
#[derive(Clone, Debug, Serialize)]
pub struct RuntimeEvaluation {
    pub tasks: usize,
    pub accuracy: f64,
    pub ci95: f64,
    pub policy: RuntimePolicy,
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
    policy: RuntimePolicy,
) -> Result<RuntimeEvaluation, ObserveError> {
    let mut accuracies = Vec::with_capacity(tasks as usize);
    let mut network = Duration::ZERO;
    let mut glimpses = 0usize;
    let mut gallery = Box::new(HostGallery::new(engine.hidden()));
    for i in 0..tasks {
        let task = pool.sample(seed, i);
        let mut rng = move_rng(seed, i);
        *gallery = HostGallery::new(engine.hidden());
        let mut look = |object: usize, start: Pose, rng: &mut ChaCha8Rng| {
            let mut source = DatasetSource::new(dataset.clone(), object, start);
            observe(bundle, engine, &mut source, policy, rng, |g| {
                network += Duration::from_secs_f64(g.network_ms / 1e3);
                glimpses += 1;
            })
        };
        for item in &task.support {
            let seen = look(item.object, item.start, &mut rng)?;
            gallery.enroll(&format!("label {}", item.label), &seen.embedding)?;
        }
        gallery.adapt(&bundle.step_sizes)?;
        let mut scores = vec![0f32; gallery.labels().len()];
        let mut correct = 0usize;
        for item in &task.query {
            let seen = look(item.object, item.start, &mut rng)?;
            let decision = gallery.classify(&seen.embedding, 0.0, &mut scores)?;
            if gallery.labels()[decision.class].as_str() == format!("label {}", item.label) {
                correct += 1;
            }
        }
        accuracies.push(correct as f64 / task.query.len() as f64);
    }
    let (accuracy, ci95) = mean_ci95(&accuracies);
    Ok(RuntimeEvaluation {
        tasks: tasks as usize,
        accuracy,
        ci95,
        policy,
        network_ms_per_glimpse: ms(network) / glimpses.max(1) as f64,
    })
}
