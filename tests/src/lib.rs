//! Helpers for MetaView's end-to-end tests (in `tests/`), which run across crates on real data.

use std::path::PathBuf;

/// `../shared/data` beside the workspace, where the real data sets live.
///
/// `None` when it is absent (a user's fresh clone): tests that need it then say so and pass
/// vacuously, except under CI (`CI` set), where missing data is a failure.
pub fn shared_data() -> Option<PathBuf> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data");
    if path.join("README.md").is_file() {
        return Some(path);
    }
    assert!(std::env::var_os("CI").is_none(), "CI must have the real data at {}", path.display());
    eprintln!("skipping: no real data at {}", path.display());
    None
}

/// Renders the procedural set (5 classes x `instances`) at 16 x 16 on the paper's grid into
/// `dir/procedural.safetensors`: a small real dataset for tests that train.
pub fn procedural_dataset(dir: &std::path::Path, instances: u32) -> PathBuf {
    use metaview_firmware_sim::catalog::{render_catalog, BulkRender, Catalog};
    let path = dir.join("procedural.safetensors");
    let settings = BulkRender {
        grid: metaview_runtime::GridSpec::PAPER,
        options: metaview_firmware_sim::render::RenderOptions { size: 16, supersample: 2, ..Default::default() },
        alignment: metaview_firmware_sim::mesh::Alignment::None,
        skip_invalid: false,
    };
    let rendered =
        render_catalog(&Catalog::procedural(instances), &settings, &|| {}).expect("procedural meshes render");
    rendered.dataset.write(&path).expect("the test folder is writable");
    path
}
