//! `metaview-runtime bench`: the runtime's parts timed side by side in one run on this machine.
//! Medians of repetitions, with the 10th and 90th percentiles as the spread; allocations are
//! counted by the binary's global allocator.

use std::time::Instant;

use anyhow::{Context, Result};
use metaview_core::gallery::UnknownRule;
use metaview_core::native::Kernels;
use metaview_core::native::Precision;
use metaview_core::selection::{MovePolicy, WalkSettings};
use metaview_core::walk::{walk, Camera};
use metaview_core::{Move, Pose};
#[cfg(feature = "tract")]
use metaview_runtime::engine::TractEngine;
use metaview_runtime::engine::{
    host_kernels, load_engine, native_engine, native_engine_of, EngineKind, PerceptionEngine,
};
use metaview_runtime::gallery_file::HostGallery;
use metaview_runtime::heap::CountingAllocator;
use metaview_runtime::model_folder::ModelBundle;
use metaview_runtime::view::{decode_to_view, frame_to_view, Frame};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Map, Value};

/// Median and spread of repeated timings, microseconds.
#[derive(Clone, Copy, Debug)]
pub struct Timing {
    pub median: f64,
    pub p10: f64,
    pub p90: f64,
}

/// Times `f` over `repeat` runs (after one warm-up run).
pub fn time_us(repeat: usize, mut f: impl FnMut() -> Result<()>) -> Result<Timing> {
    f()?;
    let mut times = Vec::with_capacity(repeat.max(1));
    for _ in 0..repeat.max(1) {
        let clock = Instant::now();
        f()?;
        times.push(clock.elapsed().as_secs_f64() * 1e6);
    }
    times.sort_by(f64::total_cmp);
    let at = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
    Ok(Timing { median: at(0.5), p10: at(0.1), p90: at(0.9) })
}

/// A camera over views held in memory: every pose shows view `pose index % views.len()`.
struct MemoryCamera<'a> {
    grid: metaview_core::GridSpec,
    pose: Pose,
    views: &'a [Vec<f32>],
}

impl Camera for MemoryCamera<'_> {
    type Error = std::convert::Infallible;

    fn start(&mut self, view: &mut [f32]) -> Result<Pose, Self::Error> {
        view.copy_from_slice(&self.views[self.grid.view_index(self.pose) % self.views.len()]);
        Ok(self.pose)
    }

    fn step(&mut self, mv: Move, view: &mut [f32]) -> Result<Pose, Self::Error> {
        self.pose = self.grid.apply(self.pose, mv);
        self.start(view)
    }
}

/// Looks at one in-memory object with `engine` (T glimpses, greedy) and returns the embedding
/// in `state`: the compute of one enrolment or recognition, without the camera.
fn look(
    bundle: &ModelBundle,
    engine: &mut dyn PerceptionEngine,
    views: &[Vec<f32>],
    start: Pose,
    scratch: &mut Scratch,
) -> Result<()> {
    let mut camera = MemoryCamera { grid: bundle.grid, pose: start, views };
    walk(
        &bundle.grid,
        &bundle.moves,
        &WalkSettings::new(MovePolicy::Greedy, bundle.manifest.glimpses),
        engine,
        &mut camera,
        &mut scratch.view,
        &mut scratch.state,
        &mut scratch.logits,
        |_| 0,
        |_| {},
    )
    .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(())
}

struct Scratch {
    view: Vec<f32>,
    state: Vec<f32>,
    logits: Vec<f32>,
}

impl Scratch {
    fn new(bundle: &ModelBundle) -> Scratch {
        let s = bundle.manifest.image.size;
        Scratch {
            view: vec![0.0; s * s],
            state: vec![0.0; bundle.manifest.hidden],
            logits: vec![0.0; bundle.moves.len()],
        }
    }
}

/// A 640 x 480 colour test frame: smooth shading, edges and a little sensor noise.
fn test_frame() -> image::RgbImage {
    let mut noise = 12345u32;
    image::RgbImage::from_fn(640, 480, |x, y| {
        noise = noise.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        let n = (noise >> 28) as i32 - 8;
        let disc = ((x as i32 - 320).pow(2) + (y as i32 - 240).pow(2) < 150 * 150) as i32 * 90;
        let shade = |v: i32| (v + n + disc).clamp(0, 255) as u8;
        image::Rgb([shade((x / 3) as i32), shade((y / 2) as i32), shade(((x + y) / 5) as i32)])
    })
}

/// The benchmark's 640 x 480 test frame, encoded as `format` (the image crate's encoder at its
/// defaults: JPEG quality 75, about 33 KB).
pub fn encoded_test_frame(format: image::ImageFormat) -> Result<Vec<u8>> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(test_frame()).write_to(&mut bytes, format)?;
    Ok(bytes.into_inner())
}

fn allocations_per_call(heap: &CountingAllocator, calls: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let before = heap.stats();
    for _ in 0..calls {
        f()?;
    }
    Ok(heap.stats().since(&before).allocations as f64 / calls as f64)
}

/// Runs the benchmark and returns its JSON object (and the rows of its table).
pub fn run(
    bundle: &ModelBundle,
    repeat: usize,
    kind: Option<EngineKind>,
    with_tract: bool,
    heap: &CountingAllocator,
) -> Result<Value> {
    let (h, s) = (bundle.manifest.hidden, bundle.manifest.image.size);
    let mut out = Map::new();
    let mut put = |key: &str, value: Value| {
        out.insert(key.to_string(), value);
    };
    put("model", json!(bundle.dir.display().to_string()));
    put("repeat", json!(repeat));
    put("kernels", json!(host_kernels().name()));
    put("threads_available", json!(std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)));
    let timed = |key: &str, t: Timing, put: &mut dyn FnMut(&str, Value)| {
        put(key, json!(round(t.median)));
        put(&format!("{key}_p10"), json!(round(t.p10)));
        put(&format!("{key}_p90"), json!(round(t.p90)));
    };

    // Frames to views.
    let (png, jpeg) = (encoded_test_frame(image::ImageFormat::Png)?, encoded_test_frame(image::ImageFormat::Jpeg)?);
    let raw = Frame::Gray {
        width: 640,
        height: 480,
        pixels: image::DynamicImage::ImageRgb8(test_frame()).to_luma8().into_raw(),
    };
    let size = s as u32;
    let t = time_us(repeat, || {
        std::hint::black_box(decode_to_view(&jpeg, size)?);
        Ok(())
    })?;
    timed("jpeg_640x480_to_view_us", t, &mut put);
    let t = time_us(repeat, || {
        let image = image::load_from_memory(&jpeg)?;
        std::hint::black_box(metaview_runtime::view::to_view(&image, size));
        Ok(())
    })?;
    timed("jpeg_640x480_full_decode_to_view_us", t, &mut put);
    let t = time_us(repeat, || {
        std::hint::black_box(decode_to_view(&png, size)?);
        Ok(())
    })?;
    timed("png_640x480_to_view_us", t, &mut put);
    let t = time_us(repeat, || {
        std::hint::black_box(frame_to_view(&raw, size)?);
        Ok(())
    })?;
    timed("raw_640x480_to_view_us", t, &mut put);

    // One glimpse, every engine, the same inputs.
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let view: Vec<f32> = (0..s * s).map(|_| rng.random_range(0.0..1.0)).collect();
    let init: Vec<f32> = (0..h).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut engines: Vec<(&str, Box<dyn PerceptionEngine>)> = Vec::new();
    if bundle.weights.is_some() {
        let native = native_engine(bundle, None)?;
        let arch = native.model().architecture();
        put("flops_per_glimpse", json!(2 * arch.macs()));
        // The floors' inputs (bench/floors.sh): what the engine multiplies, and what the dense
        // layers stream.
        put("executed_flops_per_glimpse", json!(2 * arch.executed_macs()));
        put("dense_f32_weight_bytes_per_glimpse", json!(4 * arch.dense_macs()));
        put("dense_int8_weight_bytes_per_glimpse", json!(arch.dense_macs()));
        engines.push(("native", Box::new(native)));
        engines.push(("native_portable", Box::new(native_engine(bundle, Some(Kernels::PORTABLE))?)));
    }
    if bundle.int8_weights.is_some() {
        engines.push(("native_int8", Box::new(native_engine_of(bundle, Precision::Int8Dense, None)?)));
        let portable = native_engine_of(bundle, Precision::Int8Dense, Some(Kernels::PORTABLE))?;
        engines.push(("native_int8_portable", Box::new(portable)));
    }
    // tract only where asked, or where it is the engine that runs the model.
    let chosen = kind.unwrap_or(if bundle.weights.is_some() { EngineKind::Native } else { EngineKind::Tract });
    if with_tract || chosen == EngineKind::Tract {
        #[cfg(feature = "tract")]
        engines.push(("tract", Box::new(TractEngine::new(bundle)?)));
        #[cfg(not(feature = "tract"))]
        anyhow::bail!(
            "{}: the model has no native weights file, and this build has no tract engine",
            bundle.dir.display()
        );
    }
    let mut glimpse = std::collections::HashMap::new();
    for (name, engine) in engines.iter_mut() {
        let mut state = init.clone();
        let mut logits = vec![0f32; bundle.moves.len()];
        let mut step = || -> Result<()> {
            state.copy_from_slice(&init);
            Ok(engine.step(&view, 3, &mut state, &mut logits)?)
        };
        let t = time_us(repeat * 5, &mut step)?;
        let allocs = allocations_per_call(heap, 100, &mut step)?;
        timed(&format!("{name}_glimpse_us"), t, &mut put);
        put(&format!("{name}_allocs_per_glimpse"), json!(allocs));
        glimpse.insert(*name, t.median);
    }
    if let (Some(n), Some(t)) = (glimpse.get("native"), glimpse.get("tract")) {
        put("tract_over_native", json!(round(t / n)));
    }
    if let (Some(n), Some(q)) = (glimpse.get("native"), glimpse.get("native_int8")) {
        put("native_over_native_int8", json!(round(n / q)));
    }
    if let Some(native) = &bundle.manifest.native {
        put("arena_bytes", json!(native.arena_bytes));
        put("weights_bytes", json!(native.weights_bytes));
    }
    if let Some(int8) = &bundle.manifest.int8 {
        put("int8_weights_bytes", json!(int8.weights_bytes));
    }

    // Enrolment and recognition compute (views in memory), with the chosen engine.
    let kind = chosen;
    put("engine", json!(kind));
    let make = |kind: EngineKind| -> Result<Box<dyn PerceptionEngine>> { Ok(load_engine(bundle, Some(kind))?.0) };
    let mut engine = make(kind)?;
    let objects: Vec<Vec<Vec<f32>>> = (0..64)
        .map(|_| {
            (0..bundle.grid.view_count()).map(|_| (0..s * s).map(|_| rng.random_range(0.0..1.0)).collect()).collect()
        })
        .collect();
    let mut scratch = Scratch::new(bundle);
    let start = bundle.grid.pose_at(7).context("a grid of at least 8 views")?;
    let mut gallery = Box::new(HostGallery::new(h));
    for (key, way, shot) in [("enroll_5w1s_us", 5, 1), ("enroll_5w5s_us", 5, 5), ("enroll_64_objects_us", 64, 1)] {
        let t = time_us(repeat.div_ceil(4).max(5), || {
            *gallery = HostGallery::new(h);
            for i in 0..way * shot {
                look(bundle, engine.as_mut(), &objects[i % 64], start, &mut scratch)?;
                gallery.enroll(&format!("class {}", i % way), &scratch.state)?;
            }
            Ok(gallery.adapt(bundle.head())?)
        })?;
        timed(key, t, &mut put);
    }
    *gallery = HostGallery::new(h);
    for (i, object) in objects.iter().take(5).enumerate() {
        look(bundle, engine.as_mut(), object, start, &mut scratch)?;
        gallery.enroll(&format!("class {i}"), &scratch.state)?;
    }
    gallery.adapt(bundle.head())?;
    let mut scores = vec![0f32; 5];
    let t = time_us(repeat, || {
        look(bundle, engine.as_mut(), &objects[9], start, &mut scratch)?;
        gallery.classify(&scratch.state, bundle.manifest.unknown_rule(), &mut scores)?;
        Ok(())
    })?;
    timed("recognize_t3_compute_us", t, &mut put);
    for (way, shot) in [(5, 1), (5, 5), (20, 5)] {
        let mut g = Box::new(HostGallery::new(h));
        for i in 0..way * shot {
            let e: Vec<f32> = (0..h).map(|_| rng.random_range(-1.0..1.0)).collect();
            g.enroll(&format!("class {}", i % way), &e)?;
        }
        timed(&format!("adapt_{way}w{shot}s_us"), time_us(repeat, || Ok(g.adapt(bundle.head())?))?, &mut put);
    }

    // Recognitions per second on one and on two threads, each with its own engine.
    let recognitions = (repeat * 2 / 3).max(200);
    let gallery = &*gallery;
    let make = &make;
    let throughput = |threads: usize| -> Result<f64> {
        // Each thread builds its engine first; the clock runs from a common start to the last
        // thread's end.
        let barrier = std::sync::Barrier::new(threads);
        let elapsed = std::thread::scope(|scope| -> Result<f64> {
            let workers: Vec<_> = (0..threads)
                .map(|w| {
                    let (objects, barrier) = (&objects, &barrier);
                    scope.spawn(move || -> Result<f64> {
                        let mut engine = make(kind)?;
                        let mut scratch = Scratch::new(bundle);
                        let mut scores = vec![0f32; 5];
                        barrier.wait();
                        let clock = Instant::now();
                        for i in 0..recognitions {
                            look(bundle, engine.as_mut(), &objects[(i + w) % 64], start, &mut scratch)?;
                            gallery.classify(&scratch.state, UnknownRule::ACCEPT_ALL, &mut scores)?;
                        }
                        Ok(clock.elapsed().as_secs_f64())
                    })
                })
                .collect();
            let mut longest = 0f64;
            for w in workers {
                longest = longest.max(w.join().map_err(|_| anyhow::anyhow!("a benchmark thread panicked"))??);
            }
            Ok(longest)
        })?;
        Ok((threads * recognitions) as f64 / elapsed)
    };
    // Alternated three times (the machine drifts); the medians.
    let (mut ones, mut twos) = (Vec::new(), Vec::new());
    for _ in 0..3 {
        ones.push(throughput(1)?);
        twos.push(throughput(2)?);
    }
    ones.sort_by(f64::total_cmp);
    twos.sort_by(f64::total_cmp);
    let (one, two) = (ones[1], twos[1]);
    put("one_core_recognitions_per_s", json!(round(one)));
    put("two_core_recognitions_per_s", json!(round(two)));
    put("two_over_one_core", json!(round(two / one)));
    Ok(Value::Object(out))
}

fn round(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}
