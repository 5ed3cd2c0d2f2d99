//! The `metaview-train` binary on bad input: a clear error naming the field or file, exit code 2.

use std::path::Path;
use std::process::{Command, Output};

fn train(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_metaview-train")).args(args).output().expect("metaview-train runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn dataset(dir: &Path) -> String {
    metaview_tests::procedural_dataset(dir, 3).display().to_string()
}

#[test]
fn bad_configurations_name_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let data = format!("data.dataset={}", dataset(dir.path()));
    let out = dir.path().join("run");
    let out = out.to_str().unwrap();
    for (set, needle) in [
        ("optim.tasks=0", "optim.tasks"),
        ("model.hiden=3", "hiden"),
        ("loss.entropy=-1", "loss.entropy"),
        ("data.task.way=1", "data.task.way"),
    ] {
        let o = train(&["--set", &data, "--set", set, "--out", out, "--quiet"]);
        assert_eq!(o.status.code(), Some(2), "{set}: {}", stderr(&o));
        assert!(stderr(&o).contains(needle), "{set}: {}", stderr(&o));
    }
    // Too few classes for the requested tasks: 5 procedural classes, 3 objects each.
    let o = train(&["--set", &data, "--set", "data.task.shot=3", "--out", out, "--quiet"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("needs"), "{}", stderr(&o));
    let o = train(&["--set", "data.dataset=/nonexistent.safetensors", "--out", out, "--quiet"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/nonexistent.safetensors"), "{}", stderr(&o));
}

#[test]
fn a_corrupt_checkpoint_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let data = format!("data.dataset={}", dataset(dir.path()));
    let run = dir.path().join("run");
    let o = train(&[
        "--set",
        &data,
        "--set",
        "data.task.mode=\"inter-instance\"",
        "--set",
        "data.task.way=2",
        "--set",
        "data.task.query=1",
        "--set",
        "model.filters=4",
        "--set",
        "model.hidden=8",
        "--set",
        "optim.tasks=2",
        "--set",
        "optim.validation_tasks=2",
        "--out",
        run.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let best = run.join("best.safetensors");
    let bytes = std::fs::read(&best).unwrap();
    std::fs::write(&best, &bytes[..bytes.len() / 3]).unwrap();
    let o = train(&["eval", "--checkpoint", run.to_str().unwrap(), "--tasks", "2"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("best.safetensors"), "{}", stderr(&o));
}
