//! Helpers for MetaView's end-to-end tests (in `tests/`), which run across crates on real data.

use std::path::PathBuf;

/// The environment variable that lets a clone without `../shared/data` skip the tests that need
/// it (set it to `1`). Without it, such a test fails and says where the data should be.
pub const SKIP_REAL_DATA: &str = "METAVIEW_SKIP_REAL_DATA";

/// `../shared/data` beside the workspace, where the real data sets live.
///
/// When it is absent, a test that needs it fails with a message saying what to do, unless
/// [`SKIP_REAL_DATA`] is `1`: then this returns `None`, says on stderr that the test is
/// skipped, and the test returns. CI never sets it.
pub fn shared_data() -> Option<PathBuf> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data");
    if path.join("README.md").is_file() {
        return Some(path);
    }
    if std::env::var(SKIP_REAL_DATA).is_ok_and(|v| v == "1") {
        eprintln!("skipping ({SKIP_REAL_DATA}=1): no real data at {}", path.display());
        return None;
    }
    panic!(
        "this test needs the real data at {}: put the data set there (see its README), or set \
         {SKIP_REAL_DATA}=1 to skip the tests that need it",
        path.display()
    );
}

/// Renders the procedural set (5 classes x `instances`) at 16 x 16 on the paper's grid into
/// `dir/procedural.safetensors`: a small real dataset for tests that train.
pub fn procedural_dataset(dir: &std::path::Path, instances: u32) -> PathBuf {
    render_procedural(&dir.join("procedural.safetensors"), instances, None, options())
}

/// The procedural set rendered at `size` pixels (supersampled 2x) on the paper's grid into
/// `dir/procedural-<size>.safetensors`: views the shipped model (32 px) can look at, on any clone.
pub fn procedural_dataset_at(dir: &std::path::Path, instances: u32, size: u32) -> PathBuf {
    let options = metaview_firmware_sim::render::RenderOptions { size, supersample: 2, ..Default::default() };
    render_procedural(&dir.join(format!("procedural-{size}.safetensors")), instances, None, options)
}

/// A split of the five procedural classes that serves 2-way tasks in training and validation
/// (meta-train bottle and chair, meta-validation lamp and mug, meta-test table), written as
/// `procedural-split.json` beside `dataset` once.
pub fn procedural_split(dataset: &std::path::Path) -> PathBuf {
    let path = dataset.with_file_name("procedural-split.json");
    if !path.exists() {
        let names = |n: &[&str]| n.iter().map(|s| s.to_string()).collect();
        let split = metaview_runtime::data::split::ClassSplit {
            meta_train: names(&["bottle", "chair"]),
            meta_val: names(&["lamp", "mug"]),
            meta_test: names(&["table"]),
            seed: None,
        };
        split.save(&path).expect("the test folder is writable");
    }
    path
}

/// A binary of this workspace, built beside the test binary (`target/<profile>/`).
pub fn workspace_binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().and_then(std::path::Path::parent).unwrap();
    let path = dir.join(name);
    if !path.exists() {
        let package = if name == "metaview-sim" { "metaview-firmware-sim" } else { "metaview-runtime" };
        let status = std::process::Command::new(env!("CARGO"))
            .args(["build", "-p", package, "--bin", name])
            .status()
            .expect("cargo runs");
        assert!(status.success(), "building {name}");
    }
    path
}

/// The tiny training configuration of the trainer's tests, as `--set` overrides, on the
/// procedural `dataset` and its [`procedural_split`]: 2-way tasks, 4 filters, hidden size 8.
pub fn tiny_training_sets(dataset: &std::path::Path) -> Vec<String> {
    vec![
        format!("data.dataset={}", dataset.display()),
        format!("data.split={}", procedural_split(dataset).display()),
        "data.task.way=2".into(),
        "data.task.query=2".into(),
        "model.filters=4".into(),
        "model.hidden=8".into(),
        "model.move_embedding=4".into(),
        "model.fusion=8".into(),
        "optim.validation_tasks=4".into(),
    ]
}

/// The shipped model folder.
pub fn shipped_model() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/default")
}

/// The same set with a default board beside every object (seed 1), into
/// `dir/procedural-board.safetensors`: it records how much of each object every view shows.
pub fn procedural_board_dataset(dir: &std::path::Path, instances: u32) -> PathBuf {
    use metaview_firmware_sim::occluder::{Occluder, OccluderLayout};
    let layout = OccluderLayout::for_grid(Occluder::default(), 1, 1, &metaview_core::GridSpec::PAPER, &options())
        .expect("the default board fits the paper's grid");
    render_procedural(&dir.join("procedural-board.safetensors"), instances, Some(layout), options())
}

fn options() -> metaview_firmware_sim::render::RenderOptions {
    metaview_firmware_sim::render::RenderOptions { size: 16, supersample: 2, ..Default::default() }
}

fn render_procedural(
    path: &std::path::Path,
    instances: u32,
    occluder: Option<metaview_firmware_sim::occluder::OccluderLayout>,
    options: metaview_firmware_sim::render::RenderOptions,
) -> PathBuf {
    use metaview_firmware_sim::catalog::{render_catalog, BulkRender, Catalog};
    let settings = BulkRender {
        grid: metaview_core::GridSpec::PAPER,
        options,
        alignment: metaview_firmware_sim::mesh::Alignment::None,
        skip_invalid: false,
        occluder,
        augment: None,
    };
    let rendered =
        render_catalog(&Catalog::procedural(instances), &settings, &|| {}).expect("procedural meshes render");
    rendered.dataset.write(path).expect("the test folder is writable");
    path.to_path_buf()
}

/// The meta-train, meta-validation and meta-test classes of [`infomr_slice`].
pub const SLICE_TRAIN: [&str; 8] = ["Bird", "Bottle", "Cup", "Door", "Knife", "Mug", "Spoon", "Sword"];
pub const SLICE_VAL: [&str; 3] = ["Glasses", "Guitar", "Bicycle"];
pub const SLICE_TEST: [&str; 3] = ["Hat", "Fish", "Chess"];

/// Renders a 14-class slice of the real INFOMR meshes under `data` (16 x 16, PCA-aligned, the
/// paper's grid) into `dir/slice.safetensors` and writes its class split as `dir/split.json`.
/// Returns both paths.
pub fn infomr_slice(data: &std::path::Path, dir: &std::path::Path) -> (PathBuf, PathBuf) {
    use metaview_firmware_sim::catalog::{render_catalog, BulkRender, Catalog};
    let mut catalog = Catalog::scan(&data.join("infomr")).expect("the INFOMR meshes scan");
    let names = |n: &[&str]| n.iter().map(|s| s.to_string()).collect::<Vec<String>>();
    let keep: Vec<String> = [names(&SLICE_TRAIN), names(&SLICE_VAL), names(&SLICE_TEST)].concat();
    catalog.retain_classes(&keep);
    let settings = BulkRender {
        grid: metaview_core::GridSpec::PAPER,
        options: metaview_firmware_sim::render::RenderOptions { size: 16, supersample: 2, ..Default::default() },
        alignment: metaview_firmware_sim::mesh::Alignment::Pca,
        skip_invalid: false,
        occluder: None,
        augment: None,
    };
    let dataset = dir.join("slice.safetensors");
    render_catalog(&catalog, &settings, &|| {}).expect("the slice renders").dataset.write(&dataset).expect("writable");
    let split = metaview_runtime::data::split::ClassSplit {
        meta_train: names(&SLICE_TRAIN),
        meta_val: names(&SLICE_VAL),
        meta_test: names(&SLICE_TEST),
        seed: None,
    };
    let split_path = dir.join("split.json");
    split.save(&split_path).expect("writable");
    (dataset, split_path)
}
