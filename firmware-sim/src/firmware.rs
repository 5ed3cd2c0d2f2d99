//! The firmware loop, simulated: enrol and recognise as a two-core device would, on a dataset's
//! tasks.
//!
//! - **Camera core** (a thread): waits the camera's latency (`capture_ms`), takes the view at
//!   the requested pose (the dataset's stored view, as a camera and its preprocessing would hand
//!   it over) and normalizes it into the network's input buffer.
//! - **Inference core** (the calling thread): the device core's glimpse loop
//!   ([`metaview_core::walk`]) on the native engine, the gallery's enrolment,
//!   adaptation and decision.
//!
//! The cores pass two preallocated view buffers back and forth over bounded channels, so once
//! the loop runs nothing is allocated: the binary's counting allocator measures that, and with a
//! heap limit it refuses any allocation past it, as a device's heap would. Tasks are drawn before
//! the loop starts (they stand for what the robot is shown).

use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::time::{Duration, Instant};

use metaview_core::gallery::GalleryError;
use metaview_core::selection::WalkSettings;
use metaview_core::walk::{walk, Camera, WalkError};
use metaview_core::{Move, Pose};
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::data::episode::{mean_ci95, Episode, TaskPool};
use metaview_runtime::engine::{native_engine, PerceptionEngine};
use metaview_runtime::gallery_file::HostGallery;
use metaview_runtime::heap::{CountingAllocator, HeapStats};
use metaview_runtime::model_folder::ModelBundle;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// What to run.
#[derive(Clone, Debug)]
pub struct DeviceOptions {
    /// Simulated camera latency per frame.
    pub capture: Duration,
    /// Cap on heap growth once the loop runs (`None`: no cap).
    pub heap_limit: Option<usize>,
    pub episodes: u64,
    pub seed: u64,
}

/// What the loop measured.
#[derive(Clone, Debug, Serialize)]
pub struct DeviceReport {
    pub episodes: u64,
    pub recognitions: usize,
    pub glimpses: usize,
    pub accuracy: f64,
    pub ci95: f64,
    /// Per recognition, first frame requested to decision.
    pub latency_ms_p50: f64,
    pub latency_ms_p95: f64,
    /// Per recognition, the inference core's busy time (network, selection, decision: the
    /// latency less the time spent waiting for frames).
    pub compute_ms_p50: f64,
    pub compute_ms_p95: f64,
    pub capture_ms: f64,
    /// Heap use of the loop (both cores).
    pub heap_allocations: usize,
    pub heap_allocations_per_glimpse: f64,
    pub heap_bytes_per_glimpse: f64,
    /// Most live heap bytes above the loop's start.
    pub peak_heap_bytes: usize,
    pub heap_limit: Option<usize>,
    pub arena_bytes: usize,
    pub weights_bytes: usize,
    pub kernels: &'static str,
}

/// A request to the camera core: start at a pose of an object, or move.
enum Request {
    Start { object: usize, pose: Pose, buffer: Vec<f32> },
    Move { mv: Move, buffer: Vec<f32> },
    Stop,
}

/// The inference core's end of the camera link.
struct LinkedCamera {
    requests: SyncSender<Request>,
    frames: Receiver<(Pose, Vec<f32>)>,
    /// The buffer this core holds between frames.
    spare: Option<Vec<f32>>,
    /// The object the next `start` looks at.
    object: usize,
    pose: Pose,
    /// Time spent waiting for the camera core.
    waited: Duration,
}

/// The camera link failed (the camera core stopped).
#[derive(Clone, Copy, Debug)]
struct LinkDown;

/// Why the simulated firmware could not run.
#[derive(Debug, thiserror::Error)]
pub enum FirmwareError {
    #[error("{}: its grid and view size are not the model's", .0.display())]
    Mismatch(std::path::PathBuf),
    #[error(transparent)]
    EngineLoad(#[from] metaview_runtime::engine::EngineLoadError),
    #[error("an empty grid")]
    EmptyGrid,
    /// The inference core's loop stopped.
    #[error("{0}")]
    Loop(String),
}

/// Why the inference core's loop stopped. Made without the heap: the loop runs under the heap
/// limit.
#[derive(Debug, thiserror::Error)]
enum LoopError {
    #[error("the camera core stopped")]
    CameraStopped,
    #[error("{0:?}")]
    Walk(WalkError<LinkDown>),
    #[error("{0}")]
    Gallery(GalleryError),
}

impl LinkedCamera {
    fn exchange(&mut self, make: impl FnOnce(Vec<f32>) -> Request, view: &mut [f32]) -> Result<Pose, LinkDown> {
        let buffer = self.spare.take().ok_or(LinkDown)?;
        let clock = Instant::now();
        self.requests.send(make(buffer)).map_err(|_| LinkDown)?;
        let (pose, buffer) = self.frames.recv().map_err(|_| LinkDown)?;
        self.waited += clock.elapsed();
        view.copy_from_slice(&buffer);
        self.spare = Some(buffer);
        Ok(pose)
    }
}

impl Camera for LinkedCamera {
    type Error = LinkDown;

    fn start(&mut self, view: &mut [f32]) -> Result<Pose, LinkDown> {
        let (object, pose) = (self.object, self.pose);
        self.exchange(|buffer| Request::Start { object, pose, buffer }, view)
    }

    fn step(&mut self, mv: Move, view: &mut [f32]) -> Result<Pose, LinkDown> {
        self.exchange(|buffer| Request::Move { mv, buffer }, view)
    }
}

/// The camera core: serves requests until `Stop` or a closed link.
fn camera_core(
    bundle: &ModelBundle,
    dataset: &ViewGridDataset,
    capture: Duration,
    requests: Receiver<Request>,
    frames: SyncSender<(Pose, Vec<f32>)>,
) {
    // Every request names or follows a pose; this one is only where the camera starts.
    let Some(first) = bundle.grid.pose_at(0) else { return };
    let (mut object, mut pose) = (0, first);
    while let Ok(request) = requests.recv() {
        let mut buffer = match request {
            Request::Start { object: o, pose: p, buffer } => {
                (object, pose) = (o, p);
                buffer
            }
            Request::Move { mv, buffer } => {
                pose = bundle.grid.apply(pose, mv);
                buffer
            }
            Request::Stop => return,
        };
        let clock = Instant::now();
        bundle.normalize_into(dataset.view(object, pose), &mut buffer);
        // The camera's latency: whatever of it the preprocessing did not already take.
        if let Some(rest) = capture.checked_sub(clock.elapsed()) {
            std::thread::sleep(rest);
        }
        if frames.send((pose, buffer)).is_err() {
            return;
        }
    }
}

/// The glimpse loop's buffers, and the random moves' generator (a model whose `policy` is
/// random).
struct Buffers {
    view: Vec<f32>,
    state: Vec<f32>,
    logits: Vec<f32>,
    moves: ChaCha8Rng,
}

/// One walk over `object` from `pose`; returns its glimpse count.
fn look(
    bundle: &ModelBundle,
    engine: &mut dyn PerceptionEngine,
    camera: &mut LinkedCamera,
    buffers: &mut Buffers,
    object: usize,
    pose: Pose,
) -> Result<usize, LoopError> {
    camera.object = object;
    camera.pose = pose;
    let walked = walk(
        &bundle.grid,
        &bundle.moves,
        &WalkSettings::new(bundle.manifest.policy, bundle.manifest.glimpses),
        engine,
        camera,
        &mut buffers.view,
        &mut buffers.state,
        &mut buffers.logits,
        |n| buffers.moves.random_range(0..n),
        |_| {},
    );
    match walked {
        Ok(w) => Ok(w.poses.len()),
        Err(WalkError::Camera(LinkDown)) => Err(LoopError::CameraStopped),
        Err(other) => Err(LoopError::Walk(other)),
    }
}

/// A task label as a gallery name, without the heap.
fn label(index: usize) -> heapless::String<16> {
    use core::fmt::Write;
    let mut name = heapless::String::new();
    let _ = write!(name, "label {index}");
    name
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Runs `options.episodes` tasks of `pool` (stream `options.seed`) through the simulated
/// firmware on the model's native engine.
pub fn run_device(
    bundle: &ModelBundle,
    dataset: &ViewGridDataset,
    pool: &TaskPool,
    options: &DeviceOptions,
    heap: &CountingAllocator,
) -> Result<DeviceReport, FirmwareError> {
    if dataset.grid() != &bundle.grid || dataset.image_size() != bundle.manifest.image.size {
        return Err(FirmwareError::Mismatch(dataset.path().to_path_buf()));
    }
    let mut engine = native_engine(bundle, None)?;
    let arch = *engine.model().architecture();
    let kernels = engine.kernels().name();
    let (s, h, m) = (bundle.manifest.image.size, bundle.manifest.hidden, bundle.moves.len());
    let tasks: Vec<Episode> = (0..options.episodes).map(|i| pool.sample(options.seed, i)).collect();
    let recognitions: usize = tasks.iter().map(|t| t.query.len()).sum();

    // Everything the loop uses, allocated up front.
    let mut gallery = Box::new(HostGallery::new(h));
    let mut buffers = Buffers {
        view: vec![0f32; s * s],
        state: vec![0f32; h],
        logits: vec![0f32; m],
        moves: ChaCha8Rng::seed_from_u64(options.seed),
    };
    let mut scores = vec![0f32; pool_way(&tasks)];
    let mut latencies = Vec::with_capacity(recognitions);
    let mut computes = Vec::with_capacity(recognitions);
    let mut accuracies = Vec::with_capacity(tasks.len());
    let (request_tx, request_rx) = sync_channel::<Request>(1);
    let (frame_tx, frame_rx) = sync_channel::<(Pose, Vec<f32>)>(1);
    let mut camera = LinkedCamera {
        requests: request_tx,
        frames: frame_rx,
        spare: Some(vec![0f32; s * s]),
        object: 0,
        pose: bundle.grid.pose_at(0).ok_or(FirmwareError::EmptyGrid)?,
        waited: Duration::ZERO,
    };
    let mut glimpses = 0usize;

    let (start, end, outcome) = std::thread::scope(|scope| {
        let camera_thread = scope.spawn(|| camera_core(bundle, dataset, options.capture, request_rx, frame_tx));
        // Warm-up walks: the channels register their waiting threads (a one-time allocation)
        // before anything is counted.
        let mut outcome: Result<(), LoopError> = Ok(());
        for _ in 0..3 {
            let first = tasks.first().and_then(|t| t.support.first());
            if let Some(item) = first {
                if let Err(e) = look(bundle, &mut engine, &mut camera, &mut buffers, item.object, item.start) {
                    outcome = Err(e);
                }
            }
        }
        let start = heap.stats();
        heap.reset_peak();
        if let Some(limit) = options.heap_limit {
            heap.set_limit(Some(start.live_bytes.saturating_add(limit)));
        }
        'tasks: for task in &tasks {
            if outcome.is_err() {
                break;
            }
            gallery.clear();
            for item in &task.support {
                match look(bundle, &mut engine, &mut camera, &mut buffers, item.object, item.start) {
                    Ok(n) => glimpses += n,
                    Err(e) => {
                        outcome = Err(e);
                        break 'tasks;
                    }
                }
                if let Err(e) = gallery.enroll(&label(item.label), &buffers.state) {
                    outcome = Err(LoopError::Gallery(e));
                    break 'tasks;
                }
            }
            if let Err(e) = gallery.adapt(bundle.head()) {
                outcome = Err(LoopError::Gallery(e));
                break;
            }
            let mut right = 0usize;
            for item in &task.query {
                let clock = Instant::now();
                let waited_before = camera.waited;
                match look(bundle, &mut engine, &mut camera, &mut buffers, item.object, item.start) {
                    Ok(n) => glimpses += n,
                    Err(e) => {
                        outcome = Err(e);
                        break 'tasks;
                    }
                }
                let decision = match gallery.classify(
                    &buffers.state,
                    bundle.manifest.unknown_rule(),
                    &mut scores[..gallery.labels().len()],
                ) {
                    Ok(d) => d,
                    Err(e) => {
                        outcome = Err(LoopError::Gallery(e));
                        break 'tasks;
                    }
                };
                let elapsed = clock.elapsed();
                latencies.push(elapsed.as_secs_f64() * 1e3);
                computes.push(elapsed.saturating_sub(camera.waited - waited_before).as_secs_f64() * 1e3);
                right += usize::from(gallery.labels()[decision.class] == label(item.label));
            }
            accuracies.push(right as f64 / task.query.len() as f64);
        }
        let end = heap.stats();
        heap.set_limit(None);
        let _ = camera.requests.send(Request::Stop);
        let _ = camera_thread.join();
        (start, end, outcome)
    });
    outcome.map_err(|e| FirmwareError::Loop(e.to_string()))?;
    let used: HeapStats = end.since(&start);
    let (accuracy, ci95) = mean_ci95(&accuracies);
    latencies.sort_by(f64::total_cmp);
    computes.sort_by(f64::total_cmp);
    let per_glimpse = |v: usize| v as f64 / glimpses.max(1) as f64;
    Ok(DeviceReport {
        episodes: options.episodes,
        recognitions,
        glimpses,
        accuracy,
        ci95,
        latency_ms_p50: percentile(&latencies, 0.5),
        latency_ms_p95: percentile(&latencies, 0.95),
        compute_ms_p50: percentile(&computes, 0.5),
        compute_ms_p95: percentile(&computes, 0.95),
        capture_ms: options.capture.as_secs_f64() * 1e3,
        heap_allocations: used.allocations,
        heap_allocations_per_glimpse: per_glimpse(used.allocations),
        heap_bytes_per_glimpse: per_glimpse(used.allocated_bytes),
        peak_heap_bytes: end.peak_bytes.saturating_sub(start.live_bytes),
        heap_limit: options.heap_limit,
        arena_bytes: arch.arena_len() * 4,
        weights_bytes: engine.model().bytes(),
        kernels,
    })
}

/// The largest way of the tasks (the decision's score buffer).
fn pool_way(tasks: &[Episode]) -> usize {
    tasks.iter().map(|t| t.way).max().unwrap_or(1)
}
