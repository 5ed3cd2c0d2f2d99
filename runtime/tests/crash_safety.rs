//! Gallery state under `kill -9` and concurrent writers, with real processes: `enroll --add` and
//! `gallery remove` killed at random moments leave the gallery byte-equal to the old one or the
//! new one, and overlapping writers are serialised, never lost.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};

mod common;
use common::{enroll, grid_folder, runtime, shipped_model};

fn remove(gallery: &Path, name: &str) -> Command {
    let mut c = runtime();
    c.args(["gallery", "remove", "--model"]).arg(shipped_model()).arg("--gallery").arg(gallery).arg(name);
    c
}

fn run_ok(mut c: Command) {
    let out = c.output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

/// Runs `c` and sends it SIGKILL after `delay` (if it is still running then).
fn kill_after(mut c: Command, delay: Duration) {
    let mut child = c.stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    std::thread::sleep(delay);
    let _ = child.kill();
    child.wait().unwrap();
}

fn temporaries(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.ends_with(".tmp"))
        .collect()
}

fn labels(gallery: &Path) -> Vec<String> {
    let out =
        runtime().args(["gallery", "list", "--model"]).arg(shipped_model()).arg("--gallery").arg(gallery).output();
    let out = out.unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).lines().map(|l| l.split('\t').next().unwrap().to_string()).collect()
}

/// The gallery goes back and forth between two states, `old` (two objects) and `new` (a third
/// added), by `enroll --add` and `gallery remove`, each killed at a random moment of its run.
/// After every kill the gallery is byte-equal to `old` or `new` (enrolment is deterministic and
/// the file canonical, so each state has exactly one byte form), and the next writer clears any
/// temporary file the killed one left.
#[test]
fn killed_writers_leave_the_old_gallery_or_the_new_one() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (grid_folder(dir.path(), "a", 1), grid_folder(dir.path(), "b", 2), grid_folder(dir.path(), "c", 3));
    let gallery = dir.path().join("g.gallery");
    run_ok(enroll(&gallery, false, &[("apple", &a), ("box", &b)]));
    let old = std::fs::read(&gallery).unwrap();
    let started = Instant::now();
    run_ok(enroll(&gallery, true, &[("cup", &c)]));
    let full_run = started.elapsed();
    let new = std::fs::read(&gallery).unwrap();
    assert_ne!(old, new);
    run_ok(remove(&gallery, "cup"));
    assert_eq!(std::fs::read(&gallery).unwrap(), old, "removing what was added gives back the same bytes");

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
    let (mut kills, mut committed, mut torn) = (0, 0, 0);
    for _ in 0..120 {
        let before = std::fs::read(&gallery).unwrap();
        let adding = before == old;
        let command = if adding { enroll(&gallery, true, &[("cup", &c)]) } else { remove(&gallery, "cup") };
        // Uniform over twice the measured run, so every phase (start, model load, walk, write,
        // rename) gets hit, and kills land after the commit even when a loaded machine makes
        // the runs slower than the one timed.
        let delay = full_run.mul_f64(rng.random_range(0.0..2.0));
        kill_after(command, delay);
        kills += 1;
        let after = std::fs::read(&gallery).unwrap();
        assert!(
            after == old || after == new,
            "after a kill at {delay:?} the gallery is neither the old nor the new one"
        );
        if after != before {
            committed += 1;
        }
        if !temporaries(dir.path()).is_empty() {
            torn += 1;
        }
    }
    eprintln!("{kills} kills over a {full_run:?} run: {committed} had committed, {torn} left a temporary file");
    assert!(committed > 0 && committed < kills, "the kills should land both before and after the commit");
    // The next writer clears whatever temporary files killed writers left, and still works.
    let state = std::fs::read(&gallery).unwrap();
    if state == old {
        run_ok(enroll(&gallery, true, &[("cup", &c)]));
        assert_eq!(labels(&gallery), ["apple", "box", "cup"]);
    } else {
        run_ok(remove(&gallery, "cup"));
        assert_eq!(labels(&gallery), ["apple", "box"]);
    }
    assert_eq!(temporaries(dir.path()), Vec::<String>::new());
}

/// Overlapping `enroll --add` runs on one gallery take turns on its lock: both succeed and both
/// labels are kept.
#[test]
fn overlapping_writers_are_serialised_not_lost() {
    let dir = tempfile::tempdir().unwrap();
    let sources: Vec<String> = (0..4).map(|i| grid_folder(dir.path(), &format!("o{i}"), i + 1)).collect();
    let gallery = dir.path().join("g.gallery");
    for trial in 0..5 {
        run_ok(enroll(&gallery, false, &[("base", &sources[0])]));
        let spawn = |name: &str, source: &str| {
            enroll(&gallery, true, &[(name, source)]).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap()
        };
        let first = spawn("left", &sources[1]);
        let second = spawn("right", &sources[2]);
        for child in [first, second] {
            let out = child.wait_with_output().unwrap();
            assert!(out.status.success(), "trial {trial}: {}", String::from_utf8_lossy(&out.stderr));
        }
        let mut got = labels(&gallery);
        got.sort();
        assert_eq!(got, ["base", "left", "right"], "trial {trial}: a concurrent writer's object was lost");
    }
}
