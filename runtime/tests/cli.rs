//! `metaview-runtime` on bad input: clear errors naming the file, exit code 2, nothing damaged.

use std::process::Command;

fn runtime() -> Command {
    Command::new(env!("CARGO_BIN_EXE_metaview-runtime"))
}

fn shipped_model() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/default")
}

/// A copy of the shipped model in a temporary folder, to damage.
fn model_copy() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(shipped_model()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
    }
    dir
}

fn fails_with(cmd: &mut Command, needle: &str) {
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains(needle), "expected `{needle}` in: {stderr}");
}

#[test]
fn damaged_models_are_refused_by_name() {
    let model = model_copy();
    let gallery = model.path().join("g.safetensors");
    let recognize = |model: &std::path::Path| {
        let mut c = runtime();
        c.args(["recognize", "--source", "-", "--model"]).arg(model).arg("--gallery").arg(&gallery);
        c
    };
    fails_with(&mut recognize(&model.path().join("missing")), "manifest.json");

    let onnx = model.path().join("perception.onnx");
    let mut bytes = std::fs::read(&onnx).unwrap();
    bytes[1000] ^= 1;
    std::fs::write(&onnx, &bytes).unwrap();
    fails_with(&mut recognize(model.path()), "perception.onnx: checksum mismatch");

    let model = model_copy();
    let manifest = model.path().join("manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(&manifest, text.replacen("\"format_version\": 1", "\"format_version\": 9", 1)).unwrap();
    fails_with(&mut recognize(model.path()), "format version 9");
    std::fs::write(&manifest, text.replacen("\"hidden\": ", "\"hidden\": 1", 1)).unwrap();
    fails_with(runtime().arg("demo").arg("--model").arg(model.path()), "does not fit the manifest's shapes");
}

#[test]
fn bad_sources_and_galleries_are_clear_errors() {
    let model = shipped_model();
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g.safetensors");
    let enroll = |object: &str| {
        let mut c = runtime();
        c.args(["enroll", "--model"]).arg(&model).arg("--gallery").arg(&gallery).arg("--object").arg(object);
        c
    };
    fails_with(&mut enroll("mug"), "expected NAME=SOURCE");
    fails_with(&mut enroll("mug=grid:/nonexistent"), "not a folder");
    fails_with(&mut enroll("mug=dataset:/nonexistent.safetensors#0"), "nonexistent.safetensors");
    fails_with(&mut enroll("mug=rig:exit 3"), "exited before its greeting");
    fails_with(&mut enroll("mug=camera"), "unknown source");
    assert!(!gallery.exists(), "failed enrollments write no gallery");

    // A grid folder lacking a view names the missing file.
    let views = dir.path().join("views");
    std::fs::create_dir(&views).unwrap();
    image::GrayImage::new(40, 30).save(views.join("e2_a0.png")).unwrap();
    fails_with(&mut enroll(&format!("mug=grid:{}", views.display())), "no image e");

    // stdin: a frame that cannot be decoded is named by its number.
    let mut c = enroll("mug=-");
    c.stdin(std::process::Stdio::piped()).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped());
    let mut child = c.spawn().unwrap();
    let mut png = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageLuma8(image::GrayImage::new(50, 50)).write_to(&mut png, image::ImageFormat::Png).unwrap();
    {
        use std::io::Write;
        let mut stdin = child.stdin.take().unwrap();
        stdin.write_all(png.get_ref()).unwrap();
        stdin.write_all(b"not an image").unwrap();
    }
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("stdin frame 1"), "{stderr}");

    std::fs::write(&gallery, b"garbage").unwrap();
    let mut c = runtime();
    c.args(["gallery", "list", "--model"]).arg(&model).arg("--gallery").arg(&gallery);
    fails_with(&mut c, "g.safetensors: not a readable gallery");
}

#[test]
fn enrolls_from_a_grid_folder_and_a_frame_stream() {
    let model = shipped_model();
    let dir = tempfile::tempdir().unwrap();
    // Two "objects" photographed on the whole grid: a bright disc and a dark square, 48 x 64 px.
    let grid = metaview_runtime::GridSpec::PAPER;
    for (name, disc) in [("disc", true), ("square", false)] {
        let folder = dir.path().join(name);
        std::fs::create_dir(&folder).unwrap();
        for pose in grid.poses() {
            let shift = pose.azimuth as i32 * 2;
            let img = image::RgbImage::from_fn(64, 48, |x, y| {
                let (dx, dy) = (x as i32 - 32 - shift, y as i32 - 24);
                let inside = if disc { dx * dx + dy * dy < 150 } else { dx.abs() < 10 && dy.abs() < 10 };
                if inside {
                    image::Rgb([230, 200, 180])
                } else {
                    image::Rgb([20, 20, 20])
                }
            });
            let stem = metaview_runtime::source::grid_file_stem(pose);
            img.save(folder.join(format!("{stem}.png"))).unwrap();
        }
    }
    let gallery = dir.path().join("g.safetensors");
    let out = runtime()
        .args(["enroll", "--model"])
        .arg(&model)
        .arg("--gallery")
        .arg(&gallery)
        .arg("--object")
        .arg(format!("disc=grid:{}", dir.path().join("disc").display()))
        .arg("--object")
        .arg(format!("square=grid:{}", dir.path().join("square").display()))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // The disc again, as a camera feed on stdin: the moves go to stderr, the frames follow them.
    let first = image::open(dir.path().join("disc").join("e2_a0.png")).unwrap();
    let mut child = runtime()
        .args(["recognize", "--model"])
        .arg(&model)
        .arg("--gallery")
        .arg(&gallery)
        .args(["--source", "-"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    {
        use std::io::Write;
        let mut stdin = child.stdin.take().unwrap();
        for _ in 0..3 {
            let mut jpeg = std::io::Cursor::new(Vec::new());
            first.write_to(&mut jpeg, image::ImageFormat::Jpeg).unwrap();
            stdin.write_all(jpeg.get_ref()).unwrap();
        }
    }
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert_eq!(stderr.matches("move the camera by").count(), 2, "{stderr}");
    let decision: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    assert!(["disc", "square"].contains(&decision["closest"].as_str().unwrap()));

    // The disc from the grid folder again: the same walk as its enrollment, so the same label.
    let out = runtime()
        .args(["recognize", "--pretty", "--model"])
        .arg(&model)
        .arg("--gallery")
        .arg(&gallery)
        .arg("--source")
        .arg(format!("grid:{}", dir.path().join("disc").display()))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stdout).contains("=> disc"), "{}", String::from_utf8_lossy(&out.stdout));

    // Remove one label; the list shows what is left.
    let out = runtime()
        .args(["gallery", "remove", "square", "--model"])
        .arg(&model)
        .arg("--gallery")
        .arg(&gallery)
        .output()
        .unwrap();
    assert!(out.status.success());
    let out =
        runtime().args(["gallery", "list", "--model"]).arg(&model).arg("--gallery").arg(&gallery).output().unwrap();
    assert_eq!(String::from_utf8_lossy(&out.stdout), "disc\t1\n");
}
