//! Helpers shared by the runtime's binary tests (`mod common;` in each).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn runtime() -> Command {
    Command::new(env!("CARGO_BIN_EXE_metaview-runtime"))
}

pub fn shipped_model() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/default")
}

/// A view grid folder of one synthetic object (a bright blob whose place depends on `seed` and
/// the pose), 32 x 32 gray PNGs.
pub fn grid_folder(dir: &Path, name: &str, seed: u32) -> String {
    let folder = dir.join(name);
    std::fs::create_dir_all(&folder).unwrap();
    for pose in metaview_core::GridSpec::PAPER.poses() {
        let (cx, cy) = ((seed * 7 + pose.azimuth as u32 * 3) % 20 + 6, (seed * 5 + pose.elevation as u32 * 4) % 20 + 6);
        let img = image::GrayImage::from_fn(32, 32, |x, y| {
            let d = (x as i32 - cx as i32).pow(2) + (y as i32 - cy as i32).pow(2);
            image::Luma([if d < 30 + seed as i32 * 4 { 220 } else { 15 }])
        });
        img.save(folder.join(format!("{}.png", metaview_runtime::source::grid_file_stem(pose)))).unwrap();
    }
    format!("grid:{}", folder.display())
}

pub fn enroll(gallery: &Path, add: bool, objects: &[(&str, &str)]) -> Command {
    let mut c = runtime();
    c.arg("enroll");
    if add {
        c.arg("--add");
    }
    c.arg("--model").arg(shipped_model()).arg("--gallery").arg(gallery);
    for (name, source) in objects {
        c.arg("--object").arg(format!("{name}={source}"));
    }
    c
}
