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
