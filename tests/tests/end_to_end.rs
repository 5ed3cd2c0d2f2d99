//! The whole product on real meshes: train a tiny model, export and verify it, enroll through the
//! simulated rig (`metaview-sim rig`, a child process), recognize; and the runtime's accuracy on
//! the same tasks as the trainer's evaluation.

use std::path::PathBuf;
use std::process::Command;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use metaview_core::selection::{MovePolicy, WalkSettings};
use metaview_export::{export_run, ExportOptions};
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::data::episode::TaskPool;
use metaview_runtime::data::split::{ClassSplit, SplitPart};
use metaview_runtime::engine::TractEngine;
use metaview_runtime::gallery_file::{load_gallery, save_gallery, HostGallery};
use metaview_runtime::model_folder::ModelBundle;
use metaview_runtime::recognizer::{evaluate as runtime_evaluate, observe};
use metaview_runtime::source::{DatasetSource, RigSource};
use metaview_trainer::config::{Objective, TrainConfig};
use metaview_trainer::learner::HeadRule;
use metaview_trainer::run::{self, evaluate as trainer_evaluate, TaskData, TrainedRun};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

struct Fixture {
    _dir: tempfile::TempDir,
    dataset: PathBuf,
    split: PathBuf,
    run: PathBuf,
    model: PathBuf,
}

/// Renders the INFOMR slice, trains a tiny model on it (seconds) and exports it; once per test
/// binary. `None` without the real data (only under the opt-out, see `shared_data`).
fn fixture() -> Option<&'static Fixture> {
    static FIXTURE: OnceLock<Option<Fixture>> = OnceLock::new();
    FIXTURE
        .get_or_init(|| {
            let data = metaview_tests::shared_data()?;
            let dir = tempfile::tempdir().unwrap();
            let (dataset, split) = metaview_tests::infomr_slice(&data, dir.path());
            Some(train_and_export(dir, dataset, split, 3, &[]))
        })
        .as_ref()
}

/// The same on the procedural objects, which every clone renders: 2 meta-train, 2
/// meta-validation and 1 meta-test class, 6 instances each, 2-way tasks.
fn procedural_fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| procedural_model(&[]))
}

/// The procedural fixture's training with the normalised head.
fn normalised_fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| procedural_model(&["adaptation.embedding=\"normalised\""]))
}

fn procedural_model(extra: &[&str]) -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let dataset = metaview_tests::procedural_dataset(dir.path(), 6);
    let split_path = metaview_tests::procedural_split(&dataset);
    train_and_export(dir, dataset, split_path, 2, extra)
}

/// Trains a tiny `way`-way model on `dataset` (seconds; `extra` config settings) into `dir/run`
/// and exports it, verified, into `dir/model`.
fn train_and_export(dir: tempfile::TempDir, dataset: PathBuf, split: PathBuf, way: usize, extra: &[&str]) -> Fixture {
    let mut sets: Vec<String> = [
        format!("data.dataset={}", dataset.display()),
        format!("data.split={}", split.display()),
        format!("data.task.way={way}"),
        "data.task.query=3".into(),
        "model.filters=8".into(),
        "model.hidden=32".into(),
        "model.move_embedding=4".into(),
        "model.fusion=16".into(),
        "optim.tasks=120".into(),
        "optim.validate_every=60".into(),
        "optim.validation_tasks=8".into(),
        "optim.learning_rate=0.003".into(),
    ]
    .into();
    sets.extend(extra.iter().map(|s| s.to_string()));
    let config = TrainConfig::load(None, &sets).unwrap();
    let run = dir.path().join("run");
    run::start(config, &run, false).unwrap();
    let model = dir.path().join("model");
    let options = ExportOptions {
        run: run.clone(),
        out: model.clone(),
        dataset: None,
        samples: 64,
        native_samples: 256,
        tolerance: 1e-4,
        unknown_below: 0.0,
        command: "end-to-end test".into(),
    };
    let (manifest, _) = export_run(&options).unwrap();
    assert!(manifest.verification.max_abs_diff_tract <= 1e-4);
    assert!(manifest.verification.max_abs_diff_candle_onnx <= 1e-4);
    Fixture { _dir: dir, dataset, split, run, model }
}

/// An encoder of another depth than Conv4 (the capacity study's row E has five blocks; the
/// procedural 16 px views take at most four, so three here): the trainer builds it, the export
/// verifies candle against tract and candle-onnx and the native engine against tract
/// (`train_and_export` asserts all three at 1e-4), and the native engine runs the blocks the
/// weights file declares.
#[test]
fn an_encoder_of_another_depth_trains_exports_and_runs_natively() {
    let f = procedural_model(&["model.blocks=3"]);
    let bundle = ModelBundle::load(&f.model).unwrap();
    let engine = metaview_runtime::engine::native_engine(&bundle, None).unwrap();
    assert_eq!(engine.model().architecture().blocks, 3);
    let config = std::fs::read_to_string(f.run.join("config.toml")).unwrap();
    assert!(config.contains("blocks = 3"), "a non-Conv4 run records its blocks: {config}");
}

#[test]
fn enroll_and_recognize_through_the_simulated_rig() {
    let Some(f) = fixture() else { return };
    let bundle = ModelBundle::load(&f.model).unwrap();
    let mut engine = TractEngine::new(&bundle).unwrap();
    let dataset = Arc::new(ViewGridDataset::open(&f.dataset).unwrap());
    let sim = metaview_tests::workspace_binary("metaview-sim");
    let split = ClassSplit::load(&f.split).unwrap();
    let test_classes = split.class_indices(&dataset, SplitPart::MetaTest).unwrap();
    let grid = bundle.grid;
    let start = grid.pose(1, 3).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let rig_for = |object: usize| {
        let command = format!(
            "'{}' rig --dataset '{}#{}' --start 1,3",
            sim.display(),
            f.dataset.display(),
            dataset.objects()[object].name
        );
        RigSource::spawn(&command, grid, Duration::from_secs(20)).unwrap()
    };

    let mut gallery = Box::new(HostGallery::new(bundle.manifest.hidden));
    for &class in &test_classes {
        let object = dataset.objects_of_class(class)[0];
        let mut rig = rig_for(object);
        let through_rig = observe(&bundle, &mut engine, &mut rig, MovePolicy::Greedy, &mut rng, |_| {}).unwrap();
        // The rig's PNG frames are the dataset's views: the same walk and the same embedding.
        let mut direct = DatasetSource::new(dataset.clone(), object, start);
        let reference = observe(&bundle, &mut engine, &mut direct, MovePolicy::Greedy, &mut rng, |_| {}).unwrap();
        assert_eq!(through_rig.embedding, reference.embedding);
        assert_eq!(through_rig.glimpses.len(), bundle.manifest.glimpses);
        let mut poses: Vec<_> = through_rig.glimpses.iter().map(|g| g.pose).collect();
        assert_eq!(poses[0], (1, 3), "the rig reports its start pose");
        poses.dedup();
        assert_eq!(poses.len(), bundle.manifest.glimpses, "greedy moves never revisit a view");
        gallery.enroll(&dataset.classes()[class], &through_rig.embedding).unwrap();
    }
    gallery.adapt(bundle.head()).unwrap();

    // The gallery survives the file round trip, and refuses another model.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("gallery.safetensors");
    save_gallery(&gallery, &bundle.id, &path).unwrap();
    let loaded = load_gallery(&path, &bundle.id, bundle.manifest.hidden, bundle.head()).unwrap();
    assert_eq!(loaded.labels(), gallery.labels());
    assert!(load_gallery(&path, "another model", bundle.manifest.hidden, bundle.head()).is_err());

    // Recognize other objects of the enrolled classes through the rig.
    let mut scores = vec![0f32; gallery.labels().len()];
    for &class in &test_classes {
        let object = dataset.objects_of_class(class)[1];
        let mut rig = rig_for(object);
        let seen = observe(&bundle, &mut engine, &mut rig, MovePolicy::Greedy, &mut rng, |_| {}).unwrap();
        let d = loaded.classify(&seen.embedding, metaview_core::gallery::UnknownRule::ACCEPT_ALL, &mut scores).unwrap();
        assert!(d.class < test_classes.len() && (0.0..=1.0).contains(&d.confidence));
        assert!((scores.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    }
}

#[test]
fn the_runtime_binary_enrolls_and_recognizes_through_the_rig() {
    let Some(f) = fixture() else { return };
    let runtime = metaview_tests::workspace_binary("metaview-runtime");
    let sim = metaview_tests::workspace_binary("metaview-sim");
    let dataset = ViewGridDataset::open(&f.dataset).unwrap();
    let object = |class: &str, k: usize| {
        let c = dataset.class_index(class).unwrap();
        dataset.objects()[dataset.objects_of_class(c)[k]].name.clone()
    };
    let rig = |name: &str| format!("rig:'{}' rig --dataset '{}#{name}'", sim.display(), f.dataset.display());
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("gallery.safetensors");
    let mut enroll = Command::new(&runtime);
    enroll.args(["enroll", "--model"]).arg(&f.model).arg("--gallery").arg(&gallery);
    for class in ["Hat", "Fish"] {
        enroll.arg("--object").arg(format!("{class}={}", rig(&object(class, 0))));
    }
    let out = enroll.output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.iter().filter(|l| l["event"] == "glimpse").count(), 6, "3 glimpses per object");
    assert_eq!(lines.last().unwrap()["labels"], serde_json::json!(["Hat", "Fish"]));

    let before = std::fs::read(&gallery).unwrap();
    let add = Command::new(&runtime)
        .args(["enroll", "--add", "--model"])
        .arg(&f.model)
        .arg("--gallery")
        .arg(&gallery)
        .arg("--object")
        .arg("Chess=rig:sh -c 'echo METAVIEW-RIG 1 5x6; read line; echo garbage'")
        .output()
        .unwrap();
    assert_eq!(add.status.code(), Some(2), "a rig sending garbage is an error");
    assert!(String::from_utf8_lossy(&add.stderr).contains("garbage"));
    assert_eq!(std::fs::read(&gallery).unwrap(), before, "a failed enrollment leaves the gallery alone");

    let trace = dir.path().join("trace.png");
    let out = Command::new(&runtime)
        .args(["recognize", "--model"])
        .arg(&f.model)
        .arg("--gallery")
        .arg(&gallery)
        .arg("--source")
        .arg(rig(&object("Fish", 1)))
        .arg("--trace")
        .arg(&trace)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let last: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    assert_eq!(last["event"], "decision");
    assert!(["Hat", "Fish"].contains(&last["closest"].as_str().unwrap()));
    assert!(image::open(&trace).is_ok(), "the trace is a picture");

    // Truncated gallery: a clear error, exit 2.
    std::fs::write(&gallery, &before[..before.len() / 2]).unwrap();
    let out = Command::new(&runtime)
        .args(["gallery", "list", "--model"])
        .arg(&f.model)
        .arg("--gallery")
        .arg(&gallery)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("gallery.safetensors"));
}

/// The runtime (exported ONNX, tract) and the trainer (candle) score the same `part` tasks alike.
fn runtime_agrees_with_the_trainer(f: &Fixture, part: SplitPart) {
    runtime_agrees_with_the_trainer_on(f, part, MovePolicy::Greedy)
}

fn runtime_agrees_with_the_trainer_on(f: &Fixture, part: SplitPart, policy: MovePolicy) {
    let config = TrainConfig::load(Some(&f.run.join("config.toml")), &[]).unwrap();
    let data = TaskData::open(&config).unwrap();
    let mut trained = TrainedRun::load(&f.run, &data.dataset).unwrap();
    // The runtime's head is the prototype head whatever the objective (a many-shot run's
    // evaluation in the trainer fine-tunes a layer instead).
    trained.learner.head_rule = HeadRule::MetaLearned;
    let pool: TaskPool = data.pool(part, config.data.task).unwrap();
    let (tasks, seed) = (200, 11);
    let glimpses = config.model.glimpses;
    let on =
        run::EvalTasks { dataset: &data.dataset, pool: &pool, tasks, seed, walk: WalkSettings::new(policy, glimpses) };
    let reference = trainer_evaluate(&trained.learner, &on).unwrap();
    let bundle = ModelBundle::load(&f.model).unwrap();
    let mut engine = TractEngine::new(&bundle).unwrap();
    let dataset = Arc::new(ViewGridDataset::open(&f.dataset).unwrap());
    let runtime = runtime_evaluate(&bundle, &mut engine, dataset, &pool, tasks, seed, policy).unwrap();
    assert_eq!(runtime.tasks as u64, tasks);
    eprintln!("runtime {:.4} vs trainer {:.4} over {tasks} tasks", runtime.accuracy, reference.accuracy);
    assert!(
        (runtime.accuracy - reference.accuracy).abs() <= 0.01,
        "runtime {:.4} vs trainer {:.4} over {tasks} tasks",
        runtime.accuracy,
        reference.accuracy
    );
}

#[test]
fn runtime_accuracy_equals_the_trainers_on_the_same_tasks() {
    let Some(f) = fixture() else { return };
    runtime_agrees_with_the_trainer(f, SplitPart::MetaTest);
}

/// The same agreement on procedural objects, so that a clone without the real data checks it too.
#[test]
fn runtime_accuracy_equals_the_trainers_on_procedural_objects() {
    runtime_agrees_with_the_trainer(procedural_fixture(), SplitPart::MetaVal);
}

/// A contrastive run (random walks, its policy head never trained) exports a model whose manifest
/// says `policy = random`: the runtime walks it randomly unless told otherwise, refuses the
/// learned policy with one error line, and scores the trainer's tasks as the trainer does. A
/// meta run's model keeps the learned policy, and its manifest has no `policy` field.
#[test]
fn a_contrastive_run_exports_a_model_that_walks_randomly() {
    let f = procedural_model(&["optim.objective=contrastive", "optim.policy=random"]);
    let bundle = ModelBundle::load(&f.model).unwrap();
    assert_eq!(bundle.manifest.policy, MovePolicy::Random);
    assert_eq!(bundle.manifest.walk_policy(None).unwrap(), MovePolicy::Random);
    assert_eq!(bundle.manifest.walk_policy(Some(MovePolicy::Largest)).unwrap(), MovePolicy::Largest);
    let e = bundle.manifest.walk_policy(Some(MovePolicy::Greedy)).unwrap_err();
    assert!(e.to_string().contains("never trained"), "{e}");
    runtime_agrees_with_the_trainer_on(&f, SplitPart::MetaVal, MovePolicy::Random);

    let runtime = metaview_tests::workspace_binary("metaview-runtime");
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("gallery.safetensors");
    let object = |k: usize| format!("dataset:{}#{k}", f.dataset.display());
    let out = Command::new(&runtime)
        .args(["enroll", "--model"])
        .arg(&f.model)
        .arg("--gallery")
        .arg(&gallery)
        .args(["--object", &format!("a={}", object(0)), "--object", &format!("b={}", object(1))])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let recognize = |policy: Option<&str>| {
        let mut c = Command::new(&runtime);
        c.args(["recognize", "--model"]).arg(&f.model).arg("--gallery").arg(&gallery);
        c.args(["--source", &object(2)]);
        if let Some(p) = policy {
            c.args(["--policy", p]);
        }
        c.output().unwrap()
    };
    let out = recognize(None);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let refused = recognize(Some("metaview"));
    assert_eq!(refused.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        stderr.starts_with("error:") && stderr.contains("never trained") && stderr.lines().count() == 1,
        "{stderr}"
    );

    let meta = ModelBundle::load(&procedural_fixture().model).unwrap();
    assert_eq!(meta.manifest.policy, MovePolicy::Greedy);
    let text = std::fs::read_to_string(procedural_fixture().model.join("manifest.json")).unwrap();
    assert!(!text.contains("\"policy\""), "a learned policy is the manifest's default, not written");
}

/// A many-shot run (the fine-tuned baseline's network, trained with a classifier over every
/// training label) exports its network under the prototype head: the classifier stays out of the
/// folder, the learned policy walks, and the runtime scores the trainer's tasks as the trainer's
/// prototype head does.
#[test]
fn a_many_shot_run_exports_its_network_under_the_prototype_head() {
    let f = procedural_model(&["optim.objective=\"many-shot\"", "optim.policy=sample"]);
    let config = TrainConfig::load(Some(&f.run.join("config.toml")), &[]).unwrap();
    assert_eq!(config.optim.objective, Objective::ManyShot);
    let bundle = ModelBundle::load(&f.model).unwrap();
    assert_eq!(bundle.manifest.policy, MovePolicy::Greedy);
    let graph = std::fs::read(f.model.join("perception.onnx")).unwrap();
    assert!(!graph.windows(b"classifier".len()).any(|w| w == b"classifier"), "no training classifier in the graph");
    runtime_agrees_with_the_trainer_on(&f, SplitPart::MetaVal, MovePolicy::Greedy);
}

/// A residual run (the capacity screen's row F: two convolutions a block with a skip) exports
/// verified three ways, and its native weights file says its form: the native engine (16
/// filters, so the AVX2 kernels run it where the CPU has them) follows tract within the
/// tolerance on real glimpses, and the runtime scores the trainer's tasks as the trainer does.
#[test]
fn a_residual_run_exports_and_runs_natively_as_tract_does() {
    use metaview_core::native::{BlockForm, NativeModel};
    let f = procedural_model(&["model.form=\"residual\"", "model.filters=16"]);
    let bundle = ModelBundle::load(&f.model).unwrap();
    let native = bundle.manifest.native.as_ref().expect("a native weights file");
    assert!(native.samples >= 256 && native.max_abs_diff_tract <= 1e-4, "{native:?}");
    let bytes = std::fs::read(f.model.join(&native.file)).unwrap();
    let words = metaview_core::native::format::words_from_le_bytes(&bytes)
        .map(<[f32]>::to_vec)
        .unwrap_or_else(|_| bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect());
    let model = NativeModel::new(words.as_slice()).unwrap();
    assert_eq!(model.architecture().form, BlockForm::Residual);
    let graph = std::fs::read(f.model.join("perception.onnx")).unwrap();
    assert!(graph.windows(b"encoder.3.conv2.weight".len()).any(|w| w == b"encoder.3.conv2.weight"));
    runtime_agrees_with_the_trainer_on(&f, SplitPart::MetaVal, bundle.manifest.policy);
}

/// And with the normalised head: the exported folder carries its rule and learned scale, and the
/// runtime's gallery applies them as the trainer's head does.
#[test]
fn runtime_accuracy_equals_the_trainers_with_a_normalised_head() {
    let f = normalised_fixture();
    let bundle = ModelBundle::load(&f.model).unwrap();
    assert_eq!(bundle.manifest.adaptation.embedding, "normalised");
    let config = TrainConfig::load(Some(&f.run.join("config.toml")), &[]).unwrap();
    let data = TaskData::open(&config).unwrap();
    let trained = TrainedRun::load(&f.run, &data.dataset).unwrap();
    let learned = trained.learner.head_input.embedding().unwrap();
    assert_eq!(bundle.adaptation.embedding, learned);
    assert!(learned != metaview_core::gallery::Embedding::Normalised { scale: 3.0 }, "the scale was trained");
    runtime_agrees_with_the_trainer(f, SplitPart::MetaVal);
}

/// `metaview-export --centre` (`centre_head`): the folder's head is centred on exactly the mean
/// state of its walks over meta-training tasks, normalised to their spread, in format version 8;
/// centring again changes nothing; the centred model evaluates through the runtime; and a model
/// whose threshold is of the confidence, which centring would change, is refused.
#[test]
fn a_centred_head_is_centred_on_the_mean_meta_training_state() {
    use metaview_core::gallery::Embedding;
    use metaview_export::{centre_head, CentreOptions, ExportError};
    use metaview_runtime::data::episode::TaskShape;
    use metaview_runtime::engine::native_engine;
    use metaview_runtime::recognizer::mean_state;

    let f = procedural_fixture();
    let copy = |to: &std::path::Path| {
        for entry in std::fs::read_dir(&f.model).unwrap() {
            let entry = entry.unwrap();
            std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
        }
    };
    let dir = tempfile::tempdir().unwrap();
    copy(dir.path());
    let dataset = Arc::new(ViewGridDataset::open(&f.dataset).unwrap());
    let split = ClassSplit::load(&f.split).unwrap();
    let shape = TaskShape { way: 2, shot: 1, query: 3, ..TaskShape::default() };
    let options = CentreOptions { tasks: 6, seed: 13, shape, part: SplitPart::MetaTrain };

    // The mean state, computed on the uncentred folder as the export computes it.
    let plain = ModelBundle::load(dir.path()).unwrap();
    assert_eq!(plain.adaptation.embedding, Embedding::State);
    let classes = split.class_indices(&dataset, SplitPart::MetaTrain).unwrap();
    let pool = TaskPool::new(&dataset, &classes, shape).unwrap();
    let mut engine = native_engine(&plain, None).unwrap();
    let (mean, spread) = mean_state(&plain, &mut engine, dataset.clone(), &pool, 6, 13, plain.manifest.policy).unwrap();

    let (manifest, reported) = centre_head(dir.path(), dataset.clone(), &split, &options).unwrap();
    assert_eq!((manifest.format_version, manifest.adaptation.centred), (8, true));
    assert_eq!(manifest.adaptation.embedding, "normalised");
    let centred = ModelBundle::load(dir.path()).unwrap();
    assert_eq!(centred.adaptation.centre, mean);
    assert_eq!(centred.adaptation.centre.len(), centred.manifest.hidden);
    assert_eq!((reported, centred.adaptation.embedding), (spread, Embedding::Normalised { scale: spread }));
    assert!(spread > 0.0 && spread.is_finite());
    assert_eq!(centred.adaptation.step_sizes, plain.adaptation.step_sizes);
    assert_eq!(centred.head().centre, &mean[..]);

    // Idempotent: the walks do not depend on the head, so the same centre and scale come back.
    let before = std::fs::read(dir.path().join("adaptation.safetensors")).unwrap();
    centre_head(dir.path(), dataset.clone(), &split, &options).unwrap();
    assert_eq!(std::fs::read(dir.path().join("adaptation.safetensors")).unwrap(), before);

    // The centred model runs whole tasks through the runtime.
    let mut engine = native_engine(&centred, None).unwrap();
    let val_pool = TaskPool::new(&dataset, &split.class_indices(&dataset, SplitPart::MetaVal).unwrap(), shape).unwrap();
    let report =
        runtime_evaluate(&centred, &mut engine, dataset.clone(), &val_pool, 20, 11, MovePolicy::Greedy).unwrap();
    assert!((0.0..=1.0).contains(&report.accuracy), "{report:?}");

    // A confidence threshold is refused, and the folder is left as it was.
    let other = tempfile::tempdir().unwrap();
    copy(other.path());
    let path = other.path().join("manifest.json");
    let mut value: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert!(value.get("unknown_score").is_none(), "the confidence, which the manifest leaves unsaid");
    value["unknown_below"] = 0.5.into();
    let text = serde_json::to_string_pretty(&value).unwrap();
    std::fs::write(&path, &text).unwrap();
    let error = centre_head(other.path(), dataset, &split, &options).unwrap_err();
    assert!(matches!(error, ExportError::ConfidenceThreshold(_)), "{error}");
    assert_eq!(std::fs::read_to_string(&path).unwrap(), text);
}
