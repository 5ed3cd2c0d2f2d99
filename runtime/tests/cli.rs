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
    let mut value: serde_json::Value = serde_json::from_str(&text).unwrap();
    value["format_version"] = 9.into();
    std::fs::write(&manifest, serde_json::to_string_pretty(&value).unwrap()).unwrap();
    fails_with(&mut recognize(model.path()), "format version 9");
    // A state size the files do not have: the centre is the first file of that size read.
    std::fs::write(&manifest, text.replacen("\"hidden\": 256", "\"hidden\": 128", 1)).unwrap();
    fails_with(
        runtime().arg("demo").arg("--model").arg(model.path()),
        "adaptation.safetensors: not a readable adaptation file: `adapt.embedding_centre` must be F32 [128]",
    );
    // A view size the weights do not have.
    std::fs::write(&manifest, text.replacen("\"size\": 32", "\"size\": 48", 1)).unwrap();
    fails_with(runtime().arg("demo").arg("--model").arg(model.path()), "perception.weights: not a usable weights file");

    // A corrupt weights file (its checksum patched to match) is named by its own CRC-32.
    let model = model_copy();
    let weights = model.path().join("perception.weights");
    let mut bytes = std::fs::read(&weights).unwrap();
    bytes[5000] ^= 1;
    std::fs::write(&weights, &bytes).unwrap();
    let manifest = model.path().join("manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let old =
        metaview_runtime::model_folder::sha256_hex(&std::fs::read(shipped_model().join("perception.weights")).unwrap());
    std::fs::write(&manifest, text.replace(&old, &metaview_runtime::model_folder::sha256_hex(&bytes))).unwrap();
    fails_with(&mut recognize(model.path()), "perception.weights: not a usable weights file: checksum mismatch");
}

/// The shipped model as a version 1 folder: no weights files, no `native`, `int8` or
/// `unknown_calibration` section (the threshold itself is version 1's), and its head on the state
/// itself (no scale, no centre: version 1 had neither).
fn version_1_copy() -> tempfile::TempDir {
    use metaview_core::gallery::Embedding;
    use metaview_runtime::model_folder::{adaptation_file, sha256_hex, Adaptation, ModelBundle};
    let model = model_copy();
    let manifest = model.path().join("manifest.json");
    let mut value: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
    value["format_version"] = 1.into();
    value.as_object_mut().unwrap().remove("unknown_calibration");
    let steps = ModelBundle::load(&shipped_model()).unwrap().adaptation.step_sizes;
    let adaptation = adaptation_file(&Adaptation::new(&steps, Embedding::State));
    std::fs::write(model.path().join("adaptation.safetensors"), &adaptation).unwrap();
    value["files"]["adaptation.safetensors"] = sha256_hex(&adaptation).into();
    value["adaptation"]["embedding"] = "state".into();
    value["adaptation"].as_object_mut().unwrap().remove("centred");
    for (section, file) in [("native", "perception.weights"), ("int8", "perception.int8.weights")] {
        value.as_object_mut().unwrap().remove(section);
        value["files"].as_object_mut().unwrap().remove(file);
        std::fs::remove_file(model.path().join(file)).unwrap();
    }
    std::fs::write(&manifest, serde_json::to_string_pretty(&value).unwrap()).unwrap();
    model
}

#[test]
fn version_1_folders_are_served_by_tract_and_native_needs_weights() {
    let model = version_1_copy();
    let dataset_free = |engine: Option<&str>| {
        let mut c = runtime();
        c.args(["bench", "--repeat", "2", "--json", "--model"]).arg(model.path());
        if let Some(e) = engine {
            c.args(["--engine", e]);
        }
        c.output().unwrap()
    };
    let out = dataset_free(None);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("the tract engine runs it"));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["engine"], "tract");
    assert!(report.get("native_glimpse_us").is_none());
    let out = dataset_free(Some("native"));
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no native weights file"));
    let out = dataset_free(Some("native-int8"));
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no int8 weights file"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn raw_gray_frames_on_stdin_are_recognized_like_encoded_ones() {
    let model = shipped_model();
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g.safetensors");
    let shape = |disc: bool| {
        image::GrayImage::from_fn(64, 48, move |x, y| {
            let (dx, dy) = (x as i32 - 32, y as i32 - 24);
            let inside = if disc { dx * dx + dy * dy < 150 } else { dx.abs() < 10 && dy.abs() < 10 };
            image::Luma([if inside { 220 } else { 15 }])
        })
    };
    let frame = shape(true);
    let run = |args: &[&str], stdin: Vec<u8>| {
        use std::io::Write;
        let mut child = runtime()
            .args(args)
            .arg("--model")
            .arg(&model)
            .arg("--gallery")
            .arg(&gallery)
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        child.stdin.take().unwrap().write_all(&stdin).unwrap();
        child.wait_with_output().unwrap()
    };
    let raw: Vec<u8> = std::iter::repeat_n(frame.as_raw().clone(), 3).flatten().collect();
    let square: Vec<u8> = std::iter::repeat_n(shape(false).into_raw(), 3).flatten().collect();
    let out =
        run(&["enroll", "--object", "disc=raw:64x48", "--object", "square=raw:64x48"], [raw.clone(), square].concat());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut pgm = Vec::new();
    for _ in 0..3 {
        let mut one = std::io::Cursor::new(Vec::new());
        image::DynamicImage::ImageLuma8(frame.clone()).write_to(&mut one, image::ImageFormat::Pnm).unwrap();
        pgm.extend(one.into_inner());
    }
    let scores = |out: std::process::Output| -> serde_json::Value {
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        let last: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
        assert_eq!(last["closest"], "disc");
        last["scores"].clone()
    };
    // Both feeds give the same views, so the same scores to the last bit.
    let a = run(&["recognize", "--source", "raw:64x48"], raw.clone());
    let b = run(&["recognize", "--source", "-"], pgm);
    assert_eq!(scores(a), scores(b));
    // A short raw stream names the frame and how much of it came.
    let out = run(&["recognize", "--source", "raw:64x48"], raw[..64 * 48 + 10].to_vec());
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("stdin frame 1: the stream ended after 10 of 3072 bytes"));
    let out = run(&["recognize", "--source", "raw:0x48"], vec![]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("has no pixels"));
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

    // A FIFO (or any file that is not a regular one) given as a gallery is refused at once
    // instead of blocking on open.
    let fifo = dir.path().join("fifo.gallery");
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let mut c = runtime();
    c.args(["gallery", "list", "--model"]).arg(&model).arg("--gallery").arg(&fifo);
    fails_with(&mut c, "fifo.gallery: not a regular file");
}

#[test]
fn enrolls_from_a_grid_folder_and_a_frame_stream() {
    let model = shipped_model();
    let dir = tempfile::tempdir().unwrap();
    // Two "objects" photographed on the whole grid: a bright disc and a dark square, 48 x 64 px.
    let grid = metaview_core::GridSpec::PAPER;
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

#[test]
fn numbers_out_of_range_are_refused_by_name_not_panics() {
    let model = shipped_model();
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g.safetensors");
    for timeout in ["NaN", "inf", "-1", "0", "1e9"] {
        let mut c = runtime();
        c.args(["enroll", "--object", "mug=rig:true", "--model"]).arg(&model).arg("--gallery").arg(&gallery);
        c.arg(format!("--rig-timeout={timeout}"));
        fails_with(&mut c, "--rig-timeout");
    }
    for (flag, value) in [
        ("--tasks", "0"),
        ("--tasks", "18446744073709551615"),
        ("--shot", "18446744073709551615"),
        ("--query", "0"),
        ("--way", "1"),
    ] {
        let mut c = runtime();
        c.args(["eval", "--dataset", "/nonexistent", "--model"]).arg(&model).arg(format!("{flag}={value}"));
        fails_with(&mut c, flag);
    }
    assert!(!gallery.exists());

    // A dataset of views of another size than the model's is refused, not resampled.
    let dataset = dir.path().join("small.safetensors");
    let mut builder =
        metaview_runtime::data::dataset::DatasetBuilder::new(metaview_core::GridSpec::PAPER, 16, vec!["a".into()]);
    let record = metaview_runtime::data::dataset::ObjectRecord { name: "a/0".into(), class: 0, source: "test".into() };
    builder.push(record, &vec![0u8; 30 * 16 * 16]).unwrap();
    builder.write(&dataset).unwrap();
    let mut c = runtime();
    c.args(["eval", "--tasks", "1", "--model"]).arg(&model).arg("--dataset").arg(&dataset);
    fails_with(&mut c, "its views are 16 x 16 pixels, the model's are 32 x 32");
}

/// The hidden instruction-count mode runs the glimpses on the kernels it is asked for and says
/// which (bench/aarch64-counts.sh relies on both), and refuses the flag without the mode.
#[test]
fn glimpses_only_runs_the_portable_kernels_when_asked() {
    for (extra, engine) in [(&[][..], "Native"), (&["--engine", "native-int8"][..], "NativeInt8")] {
        let out = runtime()
            .args(["bench", "--glimpses-only", "2", "--portable-kernels", "--model"])
            .arg(shipped_model())
            .args(extra)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.starts_with(&format!("2 glimpses ({engine} engine, portable kernels)")), "{text}");
    }
    let out = runtime().args(["bench", "--portable-kernels", "--model"]).arg(shipped_model()).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
}
