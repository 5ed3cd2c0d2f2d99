//! The native engine of the device core against tract, the reference, on the shipped model:
//! every output of every glimpse, and whole evaluations through the runtime, on procedural renders
//! (so every clone runs them; the export checked the shipped model's INFOMR views the same way,
//! `native.max_abs_diff_tract` in its manifest).

use std::sync::Arc;

use metaview_core::native::{Kernels, Precision};
use metaview_core::selection::MovePolicy;
use metaview_export::{add_int8, verify_native, Int8Options};
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::data::episode::{TaskMode, TaskPool, TaskShape};
use metaview_runtime::data::split::{ClassSplit, SplitPart};
use metaview_runtime::engine::{native_engine, native_engine_of, PerceptionEngine, TractEngine};
use metaview_runtime::model_folder::ModelBundle;
use metaview_runtime::recognizer::evaluate;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The tolerance the export enforces (max abs difference of any output value).
const TOLERANCE: f32 = 1e-4;

#[test]
fn native_matches_tract_on_1024_real_glimpses_with_random_states_and_moves() {
    let bundle = ModelBundle::load(&metaview_tests::shipped_model()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let procedural = ViewGridDataset::open(&metaview_tests::procedural_dataset_at(dir.path(), 4, 32)).unwrap();
    // The export's own check (the detected kernels), on views it never saw.
    let worst = verify_native(&procedural, &bundle, 1024, 7).unwrap();
    assert!(worst <= TOLERANCE, "native vs tract: {worst:e}");

    // Both kernel sets, step by step, with states carried over as in a walk.
    let mut tract = TractEngine::new(&bundle).unwrap();
    let mut engines = [Kernels::PORTABLE, Kernels::detect()].map(|k| native_engine(&bundle, Some(k)).unwrap());
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (h, m) = (bundle.manifest.hidden, bundle.moves.len());
    let mut worst = 0f32;
    for walk in 0..64 {
        let object = rng.random_range(0..procedural.len());
        let mut states: Vec<Vec<f32>> =
            vec![(0..h).map(|_| rng.random_range(-1.0f32..1.0)).collect(); engines.len() + 1];
        for _ in 0..4 {
            let pose = procedural.grid().pose_at(rng.random_range(0..procedural.grid().view_count())).unwrap();
            let view = bundle.normalize(procedural.view(object, pose));
            let previous = rng.random_range(0..m);
            let mut logits = vec![vec![0f32; m]; engines.len() + 1];
            tract.step(&view, previous, &mut states[0], &mut logits[0]).unwrap();
            for (i, engine) in engines.iter_mut().enumerate() {
                engine.step(&view, previous, &mut states[i + 1], &mut logits[i + 1]).unwrap();
            }
            for i in 1..states.len() {
                for (a, b) in states[i].iter().zip(&states[0]).chain(logits[i].iter().zip(&logits[0])) {
                    worst = worst.max((a - b).abs());
                }
                // Each engine goes on from the reference state, so errors do not compound.
                let reference = states[0].clone();
                states[i].copy_from_slice(&reference);
            }
        }
        assert!(worst <= TOLERANCE, "walk {walk}: native vs tract {worst:e}");
    }
}

#[test]
fn eval_gives_the_same_accuracy_on_both_engines_over_1000_tasks() {
    let bundle = ModelBundle::load(&metaview_tests::shipped_model()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let dataset = Arc::new(ViewGridDataset::open(&metaview_tests::procedural_dataset_at(dir.path(), 8, 32)).unwrap());
    let classes: Vec<usize> = (0..dataset.classes().len()).collect();
    let shape = TaskShape { mode: TaskMode::Category, way: 5, shot: 1, query: 2 };
    let pool = TaskPool::new(&dataset, &classes, shape).unwrap();
    let mut native = native_engine(&bundle, None).unwrap();
    let mut tract = TractEngine::new(&bundle).unwrap();
    let a = evaluate(&bundle, &mut native, dataset.clone(), &pool, 1000, 2024, MovePolicy::Greedy).unwrap();
    let b = evaluate(&bundle, &mut tract, dataset, &pool, 1000, 2024, MovePolicy::Greedy).unwrap();
    assert_eq!((a.tasks, b.tasks), (1000, 1000));
    assert!(a.accuracy > 0.3, "well above chance on the procedural classes: {}", a.accuracy);
    assert!((a.accuracy - b.accuracy).abs() <= 0.001, "native {} vs tract {}", a.accuracy, b.accuracy);
}

#[test]
fn int8_export_is_calibrated_checked_and_close_to_f32() {
    int8_export_check(false);
}

/// The same for the int8 convolutions (weights element type 2): on x86 they run the portable
/// kernel, whose results every kernel set repeats bit for bit (the core's tests, under qemu too).
#[test]
fn int8_convolutions_export_is_calibrated_checked_and_close_to_f32() {
    int8_export_check(true);
}

fn int8_export_check(convolutions: bool) {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    std::fs::create_dir(&model).unwrap();
    for entry in std::fs::read_dir(metaview_tests::shipped_model()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), model.join(entry.file_name())).unwrap();
    }
    let path = metaview_tests::procedural_dataset_at(dir.path(), 8, 32);
    let dataset = Arc::new(ViewGridDataset::open(&path).unwrap());
    let split = ClassSplit::load(&metaview_tests::procedural_split(&path)).unwrap();
    // The export's default tolerances (`metaview-export --int8-tolerance`).
    let tolerance = if convolutions { 0.3 } else { 0.05 };
    let options =
        Int8Options { part: SplitPart::MetaTrain, views: 600, seed: 3, samples: 256, tolerance, convolutions };
    let manifest = add_int8(&model, &dataset, &split, &options).unwrap();
    let q = manifest.int8.as_ref().expect("an int8 section");
    assert_eq!((q.calibration_views, q.samples, q.calibration_part.as_str()), (600, 256, "meta_train"));
    assert!(q.max_abs_diff_f32 > 0.0 && q.max_abs_diff_f32 <= tolerance, "{}", q.max_abs_diff_f32);
    assert!(q.calibration_ranges.iter().all(|&r| r > 0.0), "{:?}", q.calibration_ranges);
    assert!(q.weights_bytes * 2 < manifest.native.as_ref().unwrap().weights_bytes, "int8 is under half the f32 file");
    // One int8 scale per block, each its calibrated range's 127th.
    let blocks = if convolutions { 4 } else { 0 };
    assert_eq!((q.conv_activation_scales.len(), q.conv_calibration_ranges.len()), (blocks, blocks));
    for (s, r) in q.conv_activation_scales.iter().zip(&q.conv_calibration_ranges) {
        assert!(*r > 0.0 && (s * 127.0 - r).abs() <= 1e-6 * r, "{s} {r}");
    }

    // Loaded as the runtime loads it; the same tasks through both precisions.
    let bundle = ModelBundle::load(&model).unwrap();
    let classes: Vec<usize> = (0..dataset.classes().len()).collect();
    let shape = TaskShape { mode: TaskMode::Category, way: 5, shot: 1, query: 2 };
    let pool = TaskPool::new(&dataset, &classes, shape).unwrap();
    let mut f32_engine = native_engine(&bundle, None).unwrap();
    let mut int8_engine = native_engine_of(&bundle, Precision::Int8Dense, None).unwrap();
    let want = if convolutions { Precision::Int8Conv } else { Precision::Int8Dense };
    assert_eq!(int8_engine.model().precision(), want);
    let a = evaluate(&bundle, &mut f32_engine, dataset.clone(), &pool, 300, 2024, MovePolicy::Greedy).unwrap();
    let b = evaluate(&bundle, &mut int8_engine, dataset, &pool, 300, 2024, MovePolicy::Greedy).unwrap();
    assert!(a.accuracy > 0.3, "{}", a.accuracy);
    assert!((a.accuracy - b.accuracy).abs() <= 0.02, "f32 {} vs int8 {}", a.accuracy, b.accuracy);

    // A flipped byte of the int8 file is refused by its checksum, naming the file.
    let file = model.join(&q.file);
    let mut bytes = std::fs::read(&file).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 1;
    std::fs::write(&file, &bytes).unwrap();
    let message = ModelBundle::load(&model).err().expect("a corrupt int8 file is refused").to_string();
    assert!(message.contains("perception.int8.weights"), "{message}");
}

/// The fixture of tract's outputs that the core's tests check the native engine against on every
/// CPU (`runtime/core/tests/tract_fixture.rs`, run under qemu by `tools/aarch64.sh`). Its format
/// is written down there.
const FIXTURE: &str = "runtime/core/tests/fixtures/tract-glimpses.bin";

fn fixture_path() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(FIXTURE)
}

/// The committed fixture is what tract gives today for the shipped model (so the core's test
/// against it checks the native engine against tract): every output within the export's
/// tolerance of a replay. Tract chooses its kernels by CPU, so a replay on another x86 is not
/// bit-identical: a fixture written on an Intel Xeon replays within 1.5e-5 on an AMD EPYC.
#[test]
fn the_committed_tract_fixture_replays_on_tract() {
    let bytes = std::fs::read(fixture_path()).expect("the committed fixture");
    let bundle = ModelBundle::load(&metaview_tests::shipped_model()).unwrap();
    let mut tract = TractEngine::new(&bundle).unwrap();
    let word = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap());
    assert_eq!(&bytes[..4], b"MVTG");
    let weights = std::fs::read(metaview_tests::shipped_model().join("perception.weights")).unwrap();
    let words: Vec<f32> = weights.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    assert_eq!(
        word(8),
        metaview_core::native::format::crc32_words(&words),
        "the fixture is for another shipped model: rewrite it (cargo run -p metaview-tests --example write_tract_fixture)"
    );
    let (walks, steps, side, h, m) =
        (word(12) as usize, word(16) as usize, word(20) as usize, word(24) as usize, word(28) as usize);
    let mut at = 40;
    let mut worst = 0f32;
    let floats = |at: &mut usize, n: usize| -> Vec<f32> {
        let v = (0..n).map(|i| f32::from_bits(word(*at + 4 * i))).collect();
        *at += 4 * n;
        v
    };
    for _ in 0..walks {
        let mut state = floats(&mut at, h);
        for _ in 0..steps {
            let pixels = bytes[at..at + side * side].to_vec();
            at += side * side;
            let previous = word(at) as usize;
            at += 4;
            let (want_state, want_logits) = (floats(&mut at, h), floats(&mut at, m));
            let mut logits = vec![0f32; m];
            tract.step(&bundle.normalize(&pixels), previous, &mut state, &mut logits).unwrap();
            for (a, b) in state.iter().zip(&want_state).chain(logits.iter().zip(&want_logits)) {
                worst = worst.max((a - b).abs());
            }
            state = want_state;
        }
    }
    assert_eq!(at, bytes.len(), "the fixture's length");
    assert!(worst <= TOLERANCE, "tract today vs the fixture: {worst:e}");
}
