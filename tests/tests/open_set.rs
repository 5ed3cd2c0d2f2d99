//! Open set on the shipped model and procedural renders (every clone runs it): the calibrated
//! threshold of either open-set score lands in the manifest, holds its false-accept rate on the
//! calibration tasks, and `recognize` answers "unknown" exactly when a decision's score is below
//! it.

use std::process::Command;
use std::sync::Arc;

use metaview_core::gallery::OpenSetScore;
use metaview_export::{calibrate_unknown, CalibrationOptions};
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::data::episode::{TaskMode, TaskShape};
use metaview_runtime::data::split::{ClassSplit, SplitPart};
use metaview_runtime::model_folder::ModelBundle;

fn copy_of_shipped_model() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(metaview_tests::shipped_model()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
    }
    dir
}

#[test]
fn the_calibrated_confidence_threshold_is_in_the_manifest_and_honoured_by_recognize() {
    calibrated_threshold_is_honoured(OpenSetScore::Confidence, "confidence");
}

#[test]
fn the_calibrated_support_cosine_threshold_is_in_the_manifest_and_honoured_by_recognize() {
    calibrated_threshold_is_honoured(OpenSetScore::SupportCosine, "support_cosine");
}

/// Calibrates a copy of the shipped model by `score` (its `recognize` JSON field `field`) and
/// recognises objects of enrolled and unenrolled classes with it.
fn calibrated_threshold_is_honoured(score: OpenSetScore, field: &str) {
    let data = tempfile::tempdir().unwrap();
    let dataset_path = metaview_tests::procedural_dataset_at(data.path(), 4, 32);
    let dataset = Arc::new(ViewGridDataset::open(&dataset_path).unwrap());
    let names = |n: &[&str]| n.iter().map(|s| s.to_string()).collect();
    // 2-way tasks with one unknown class need three classes in the calibration part.
    let split = ClassSplit {
        meta_train: names(&["bottle"]),
        meta_val: names(&["chair", "lamp", "mug"]),
        meta_test: names(&["table"]),
        seed: None,
    };
    let model = copy_of_shipped_model();
    let options = CalibrationOptions {
        false_accept_rate: 0.2,
        score,
        tasks: 40,
        seed: 7,
        shape: TaskShape { mode: TaskMode::Category, way: 2, shot: 1, query: 2 },
        unknown_classes: 1,
        part: SplitPart::MetaVal,
    };
    let manifest = calibrate_unknown(model.path(), dataset.clone(), &split, &options).unwrap();
    let calibration = manifest.unknown_calibration.clone().expect("the manifest records the calibration");
    let (low, high) = score.range();
    assert!(manifest.unknown_below > low && manifest.unknown_below <= high, "{}", manifest.unknown_below);
    assert_eq!(manifest.unknown_score, score);
    assert!(calibration.false_accept_rate <= 0.2, "{calibration:?}");
    assert_eq!((calibration.tasks, calibration.unknown_classes), (40, 1));
    // The folder loads with it, and that is the threshold the runtime uses.
    let bundle = ModelBundle::load(model.path()).unwrap();
    assert_eq!(bundle.manifest.unknown_rule(), manifest.unknown_rule());
    assert_eq!(bundle.manifest.format_version, metaview_runtime::model_folder::MODEL_FORMAT_VERSION);

    // Enrol a chair and a lamp; recognise objects of all three classes: the answer is a label
    // exactly when the confidence reaches the calibrated threshold, and "unknown" (with the
    // closest label) otherwise.
    let runtime = metaview_tests::workspace_binary("metaview-runtime");
    let object = |class: &str, k: usize| {
        let c = dataset.class_index(class).unwrap();
        format!("dataset:{}#{}", dataset_path.display(), dataset.objects()[dataset.objects_of_class(c)[k]].name)
    };
    let gallery = data.path().join("g.gallery");
    let out = Command::new(&runtime)
        .args(["enroll", "--model"])
        .arg(model.path())
        .arg("--gallery")
        .arg(&gallery)
        .arg("--object")
        .arg(format!("chair={}", object("chair", 0)))
        .arg("--object")
        .arg(format!("lamp={}", object("lamp", 0)))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut answers = (0, 0);
    for (class, k) in [("chair", 1), ("chair", 2), ("lamp", 1), ("lamp", 2), ("mug", 0), ("mug", 1), ("mug", 2)] {
        let out = Command::new(&runtime)
            .args(["recognize", "--model"])
            .arg(model.path())
            .arg("--gallery")
            .arg(&gallery)
            .arg("--source")
            .arg(object(class, k))
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let last: serde_json::Value =
            serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
        let value = last[field].as_f64().unwrap() as f32;
        let known = value >= manifest.unknown_below;
        assert_eq!(last["known"], known, "{class} {k}: {last}");
        assert_eq!(last["label"].is_null(), !known, "{class} {k}: {last}");
        assert!(["chair", "lamp"].contains(&last["closest"].as_str().unwrap()), "{last}");
        if known {
            answers.0 += 1;
        } else {
            answers.1 += 1;
        }
    }
    eprintln!("{field} threshold {:.4}: {} answered, {} unknown", manifest.unknown_below, answers.0, answers.1);
}

/// The shipped model carries a calibrated threshold: `unknown_below` above chance confidence for
/// 5-way tasks, equal to what its `unknown_calibration` section says was measured on 1,000
/// meta-validation tasks, at the false-accept rate it was asked for.
#[test]
fn the_shipped_model_carries_a_calibrated_threshold() {
    let bundle = ModelBundle::load(&metaview_tests::shipped_model()).unwrap();
    let m = &bundle.manifest;
    let calibration = m.unknown_calibration.clone().expect("the shipped model is calibrated");
    assert!(m.unknown_below > 0.2 && m.unknown_below < 1.0, "unknown_below {}", m.unknown_below);
    assert_eq!((calibration.part.as_str(), calibration.tasks), ("meta_val", 1000));
    assert!((calibration.false_accept_rate - calibration.target_false_accept_rate).abs() < 0.01, "{calibration:?}");
    assert!(calibration.known_accuracy < calibration.closed_accuracy, "a threshold that turns nothing away");
}
