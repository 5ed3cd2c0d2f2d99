//! The `metaview-sim` binary: what a user sees, exit codes included.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use metaview_runtime::data::dataset::ViewGridDataset;

fn sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_metaview-sim")).args(args).output().expect("metaview-sim runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

const TRIANGLE_PAIR_OFF: &str = "OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n";

/// A small mesh tree: two classes, OBJ + OFF + STL, and one optional bad file.
fn mesh_tree(dir: &Path, bad: Option<&str>) -> PathBuf {
    let root = dir.join("meshes");
    write(&root.join("Alpha/a1.off"), TRIANGLE_PAIR_OFF);
    write(&root.join("Alpha/a2.obj"), "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 2 3 4\n");
    write(&root.join("Alpha/notes.txt"), "ignored");
    let tri = stl_mesh();
    std::fs::create_dir_all(root.join("Beta")).unwrap();
    let mut stl = std::fs::File::create(root.join("Beta/b1.stl")).unwrap();
    stl_io::write_stl(&mut stl, tri.iter()).unwrap();
    if let Some(text) = bad {
        write(&root.join("Beta/broken.off"), text);
    }
    root
}

fn stl_mesh() -> Vec<stl_io::Triangle> {
    let v = |x: f32, y: f32, z: f32| stl_io::Vertex::new([x, y, z]);
    let n = stl_io::Normal::new([0.0, 0.0, 1.0]);
    vec![
        stl_io::Triangle { normal: n, vertices: [v(0.0, 0.0, 0.0), v(1.0, 0.0, 0.0), v(0.0, 1.0, 0.0)] },
        stl_io::Triangle { normal: n, vertices: [v(0.0, 0.0, 0.0), v(0.0, 1.0, 0.0), v(0.0, 0.0, 1.0)] },
    ]
}

#[test]
fn renders_a_mixed_tree_and_draws_a_sheet() {
    let dir = tempfile::tempdir().unwrap();
    let root = mesh_tree(dir.path(), None);
    let out = dir.path().join("set.safetensors");
    let o = sim(&[
        "render",
        "--meshes",
        root.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--grid",
        "3x4",
        "--size",
        "16",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let d = ViewGridDataset::open(&out).unwrap();
    assert_eq!(d.classes(), &["Alpha".to_string(), "Beta".to_string()]);
    assert_eq!(d.len(), 3);
    assert_eq!(d.objects()[2].name, "Beta/b1");
    assert_eq!((d.grid().elevation_count(), d.grid().azimuth_count(), d.image_size()), (3, 4, 16));
    assert!(d.provenance()["command"].contains("render"));

    let png = dir.path().join("sheet.png");
    let o = sim(&[
        "sheet",
        "--dataset",
        out.to_str().unwrap(),
        "--object",
        "0",
        "--object",
        "Beta/b1",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let sheet = image::open(&png).unwrap();
    // 4 columns of 16 px x 4 scale plus gaps; 2 objects of 3 rows.
    assert_eq!(sheet.width(), 4 * (64 + 2) + 2);
    assert_eq!(sheet.height(), 2 * (3 * (64 + 2) + 8) + 2);

    let o = sim(&["sheet", "--dataset", out.to_str().unwrap(), "--object", "Gamma/x", "--out", png.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("no object `Gamma/x`"), "{}", stderr(&o));
}

#[test]
fn a_bad_mesh_stops_the_render_with_its_name_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let root = mesh_tree(dir.path(), Some("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n"));
    let out = dir.path().join("set.safetensors");
    let o = sim(&["render", "--meshes", root.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("broken.off:6:") && e.contains("refers to vertex 5"), "{e}");
    assert!(!out.exists(), "no dataset may be written after a failure");

    let o = sim(&["render", "--meshes", root.to_str().unwrap(), "--out", out.to_str().unwrap(), "--skip-invalid"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("skipped: ") && stderr(&o).contains("broken.off"), "{}", stderr(&o));
    assert_eq!(ViewGridDataset::open(&out).unwrap().len(), 3);
}

#[test]
fn bad_inputs_exit_2_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let nan_obj = dir.path().join("nan/Cls/m.obj");
    write(&nan_obj, "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n");
    let bad_index_obj = dir.path().join("idx/Cls/m.obj");
    write(&bad_index_obj, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n");
    let no_faces = dir.path().join("empty/Cls/m.off");
    write(&no_faces, "OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n");
    let out = dir.path().join("x.safetensors");
    for (root, needle) in [("nan", "non-finite"), ("idx", "m.obj"), ("empty", "no faces")] {
        let o = sim(&["render", "--meshes", dir.path().join(root).to_str().unwrap(), "--out", out.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(2), "{root}: {}", stderr(&o));
        assert!(stderr(&o).contains(needle) && stderr(&o).contains("m."), "{root}: {}", stderr(&o));
    }
    // A truncated dataset.
    let o = sim(&["render", "--procedural", "--instances", "1", "--out", out.to_str().unwrap(), "--size", "8"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&out).unwrap();
    std::fs::write(&out, &bytes[..bytes.len() / 2]).unwrap();
    let o = sim(&["info", "--dataset", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("x.safetensors") && stderr(&o).contains("truncated"), "{}", stderr(&o));
    // An unreadable photo folder and a bad grid.
    let o = sim(&["import-images", "--layout", "coil", "--dir", "/nonexistent-photos", "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/nonexistent-photos"), "{}", stderr(&o));
    let o = sim(&["render", "--procedural", "--out", out.to_str().unwrap(), "--grid", "5by6"]);
    assert_eq!(o.status.code(), Some(2));
    // No boards at all, asked for as a board count.
    let o = sim(&[
        "render",
        "--procedural",
        "--out",
        out.to_str().unwrap(),
        "--occluder-seed",
        "1",
        "--occluder-count",
        "0",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--occluder-count") && stderr(&o).contains("0 is not in 1..=8"), "{}", stderr(&o));
}

#[test]
fn split_is_written_down_and_reproducible() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("p.safetensors");
    assert!(sim(&["render", "--procedural", "--instances", "2", "--size", "8", "--out", data.to_str().unwrap()])
        .status
        .success());
    let (a, b) = (dir.path().join("a.json"), dir.path().join("b.json"));
    for out in [&a, &b] {
        let o = sim(&[
            "split",
            "--dataset",
            data.to_str().unwrap(),
            "--train",
            "3",
            "--val",
            "1",
            "--test",
            "1",
            "--seed",
            "9",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let split = metaview_runtime::data::split::ClassSplit::load(&a).unwrap();
    assert_eq!(split.seed, Some(9));
    let o = sim(&[
        "split",
        "--dataset",
        data.to_str().unwrap(),
        "--train",
        "5",
        "--val",
        "1",
        "--test",
        "1",
        "--out",
        a.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn the_firmware_loop_runs_the_shipped_model_without_a_heap() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("procedural.safetensors");
    let out = sim(&["render", "--procedural", "--instances", "4", "--out", dataset.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default");
    let device = |extra: &[&str]| {
        let mut args = vec!["device", "--model", model.to_str().unwrap(), "--dataset", dataset.to_str().unwrap()];
        args.extend_from_slice(&["--episodes", "6", "--query", "2", "--json"]);
        args.extend_from_slice(extra);
        sim(&args)
    };
    // No heap at all once the loop runs: any allocation would abort the process.
    let out = device(&["--heap-limit", "0", "--capture-ms", "1"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["heap_allocations"], 0);
    assert_eq!(report["peak_heap_bytes"], 0);
    assert_eq!((report["episodes"].as_u64(), report["recognitions"].as_u64()), (Some(6), Some(60)));
    assert_eq!(report["glimpses"].as_u64(), Some(6 * 15 * 3));
    assert_eq!(report["arena_bytes"], 57344);
    let latency = report["latency_ms_p50"].as_f64().unwrap();
    assert!(latency >= 3.0, "three frames of 1 ms capture each: {latency} ms");
    assert!(report["compute_ms_p50"].as_f64().unwrap() < latency);
    let accuracy = report["accuracy"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&accuracy));
    // Bad numbers are refused by name.
    let out = device(&["--capture-ms=-1"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--capture-ms"), "{}", stderr(&out));
}

#[test]
fn a_huge_thread_count_a_closed_stdout_and_a_non_utf8_path_are_handled() {
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    // RAYON_NUM_THREADS far above what can start: one error line, exit 2, nothing written.
    let data = dir.path().join("p.safetensors");
    let render = |out: &std::ffi::OsStr| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_metaview-sim"));
        c.args(["render", "--procedural", "--instances", "1", "--size", "8", "--out"]).arg(out);
        c
    };
    let o = render(data.as_os_str()).env("RAYON_NUM_THREADS", "100000").output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert_eq!(stderr(&o).lines().count(), 1, "{}", stderr(&o));
    assert!(stderr(&o).starts_with("error: RAYON_NUM_THREADS=\"100000\""), "{}", stderr(&o));
    assert!(!data.exists());
    // A non-UTF-8 output path works.
    let odd = dir.path().join(std::ffi::OsStr::from_bytes(b"p\xff.safetensors"));
    let o = render(odd.as_os_str()).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(ViewGridDataset::open(&odd).is_ok());
    // `info` into a closed pipe: exit 0, no panic.
    let mut c = Command::new(env!("CARGO_BIN_EXE_metaview-sim"));
    c.arg("info").arg("--dataset").arg(&odd).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped());
    let mut child = c.spawn().unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
}
