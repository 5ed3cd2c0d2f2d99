//! Hostile rig drivers against the `metaview-runtime` binary: each gives one clear `error:` line
//! and exit code 2 within the `--rig-timeout`, with no hang, the gallery untouched and no
//! process of the driver left alive.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn runtime() -> Command {
    Command::new(env!("CARGO_BIN_EXE_metaview-runtime"))
}

fn shipped_model() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/default")
}

/// A 32 x 32 black PGM frame as a rig sends it: its `FRAME` line's byte count is 1,037.
const PGM: &str = "printf 'P5 32 32 255\\n'; head -c 1024 /dev/zero";

/// Whether a process whose command line contains `pattern` is alive (pgrep must be there: a
/// missing pgrep would make every process look dead).
fn alive(pattern: &str) -> bool {
    let out = Command::new("pgrep").args(["-f", pattern]).output().expect("pgrep (procps) runs");
    match out.status.code() {
        Some(0) => true,
        Some(1) => false,
        other => panic!("pgrep -f {pattern}: exit {other:?}"),
    }
}

/// A gallery of one object, enrolled from a grid folder of blank frames.
fn gallery(dir: &Path) -> PathBuf {
    let folder = dir.join("blank");
    std::fs::create_dir(&folder).unwrap();
    for pose in metaview_core::GridSpec::PAPER.poses() {
        let stem = metaview_runtime::source::grid_file_stem(pose);
        image::GrayImage::from_pixel(32, 32, image::Luma([pose.azimuth as u8 * 30]))
            .save(folder.join(format!("{stem}.png")))
            .unwrap();
    }
    let path = dir.join("g.gallery");
    let out = runtime()
        .args(["enroll", "--model"])
        .arg(shipped_model())
        .arg("--gallery")
        .arg(&path)
        .arg("--object")
        .arg(format!("blank=grid:{}", folder.display()))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    path
}

#[test]
fn hostile_drivers_are_one_clear_error_within_the_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let gallery = gallery(dir.path());
    let before = std::fs::read(&gallery).unwrap();
    let timeout = 2.0;
    let greet = "echo 'METAVIEW-RIG 1 5x6'";
    // (what the driver does, its script, what the error says, a pattern of its processes).
    let drivers = [
        ("never greets", "sleep 311.1".to_string(), "no greeting within", "sleep 311.1"),
        ("greets and dies", greet.to_string(), "frame 0", "METAVIEW-RIG 1 5x6"),
        (
            "greets with another grid",
            "echo 'METAVIEW-RIG 1 3x4'; sleep 311.3".into(),
            "greeted `METAVIEW-RIG 1 3x4`",
            "sleep 311.3",
        ),
        (
            "claims a 1 TB frame",
            format!("{greet}; read l; echo 'FRAME 2 0 1099511627776'; sleep 311.4"),
            "a frame of 1099511627776 bytes",
            "sleep 311.4",
        ),
        (
            "writes bytes with no newline, forever",
            format!("{greet}; read l; cat /dev/zero; sleep 311.5"),
            "a line longer than",
            "sleep 311.5",
        ),
        ("never ends its greeting", "cat /dev/zero; sleep 311.6".into(), "a line longer than", "sleep 311.6"),
        (
            "floods garbage",
            format!("{greet}; read l; yes garbage; sleep 311.7"),
            "garbage from the driver: `garbage`",
            "sleep 311.7",
        ),
        (
            "sends a pose off the grid",
            format!("{greet}; read l; echo 'FRAME 9 0 1037'; {PGM}; sleep 311.8"),
            "reported pose (9, 0)",
            "sleep 311.8",
        ),
        (
            "answers slower than the timeout",
            format!("{greet}; read l; sleep 311.9; echo 'FRAME 2 0 1037'; {PGM}"),
            "no answer within",
            "sleep 311.9",
        ),
        (
            "closes its output but stays alive",
            format!("{greet}; exec >&-; sleep 312.1"),
            "closed its output",
            "sleep 312.1",
        ),
        (
            "closes its input after greeting but stays alive",
            format!("{greet}; exec <&-; sleep 312.3"),
            "closed its input (stdin) without answering",
            "sleep 312.3",
        ),
        (
            "reads a request, then closes its input and stays alive",
            format!("{greet}; read l; exec <&-; sleep 312.4"),
            "closed its input (stdin) without answering",
            "sleep 312.4",
        ),
        (
            "reports the same pose after every move",
            format!("{greet}; while read l; do echo 'FRAME 2 0 1037'; {PGM}; done; sleep 312.2"),
            "after MOVE",
            "sleep 312.2",
        ),
        (
            "stops inside a frame",
            format!("{greet}; read l; echo 'FRAME 2 0 1037'; head -c 10 /dev/zero"),
            "stopped inside a frame",
            "METAVIEW-RIG",
        ),
    ];
    for (what, script, needle, pattern) in drivers {
        let started = Instant::now();
        let out = runtime()
            .args(["enroll", "--add", "--model"])
            .arg(shipped_model())
            .arg("--gallery")
            .arg(&gallery)
            .arg("--object")
            .arg(format!("hostile=rig:{script}"))
            .args(["--rig-timeout", &timeout.to_string()])
            .output()
            .unwrap();
        let took = started.elapsed();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "a driver that {what}: {stderr}");
        let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
        assert_eq!(errors.len(), 1, "a driver that {what}: one error line, got: {stderr}");
        assert!(errors[0].contains(needle), "a driver that {what}: expected `{needle}` in: {}", errors[0]);
        // The timeout, plus start-up and the model load of a debug build on a loaded machine.
        assert!(took < Duration::from_secs_f64(timeout + 8.0), "a driver that {what} took {took:?}");
        assert_eq!(std::fs::read(&gallery).unwrap(), before, "a driver that {what} changed the gallery");
        std::thread::sleep(Duration::from_millis(50));
        for leftover in [pattern, "cat /dev/zero", "yes garbage"] {
            assert!(!alive(leftover), "a driver that {what} left `{leftover}` running");
        }
    }
    let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.iter().all(|n| !n.to_string_lossy().ends_with(".tmp")), "temporary files left: {left:?}");
}
