//! The run folder under misuse: failed starts, resumes of what is not a run, two writers, FIFOs
//! in place of its files, a kill between the checkpoint and `metrics.csv`, an edited
//! configuration, a learning rate that diverges, and flags out of range. Tiny runs (2 to 4 tasks)
//! on the procedural objects.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use metaview_trainer::config::TrainConfig;
use metaview_trainer::run;

/// `metaview-train args`, killed (and the test failed) if it runs past 120 s: a FIFO must be
/// refused, not waited on.
fn train(args: &[&str]) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_metaview-train"))
        .env("RAYON_NUM_THREADS", "1")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("metaview-train runs");
    let deadline = Instant::now() + Duration::from_secs(120);
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            child.kill().unwrap();
            panic!("metaview-train {args:?} hangs");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    child.wait_with_output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Asserts that `o` failed with exit code 2 and a one-line `error:` holding every needle.
fn assert_error(o: &Output, needles: &[&str]) {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    let line = e.lines().find(|l| l.starts_with("error:")).unwrap_or_else(|| panic!("no error line: {e}"));
    for needle in needles {
        assert!(line.contains(needle), "`{needle}` missing from: {e}");
    }
}

fn mkfifo(path: &Path) {
    let _ = std::fs::remove_file(path);
    assert!(Command::new("mkfifo").arg(path).status().unwrap().success());
}

fn tiny_sets(dataset: &Path, extra: &[&str]) -> Vec<String> {
    let mut sets = metaview_tests::tiny_training_sets(dataset);
    sets.extend(extra.iter().map(|s| s.to_string()));
    sets
}

fn tiny_config(dataset: &Path, extra: &[&str]) -> TrainConfig {
    TrainConfig::load(None, &tiny_sets(dataset, extra)).unwrap()
}

/// A finished run of 2 tasks (one validation) in `dir/name`.
fn tiny_run(dir: &Path, dataset: &Path, name: &str) -> PathBuf {
    let run_dir = dir.join(name);
    run::start(tiny_config(dataset, &["optim.tasks=2", "optim.validate_every=2"]), &run_dir, false).unwrap();
    run_dir
}

fn names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    names.sort();
    names
}

#[test]
fn a_failed_start_leaves_no_run_and_a_resume_of_it_says_there_is_no_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = metaview_tests::procedural_dataset(dir.path(), 3);
    let run_dir = dir.path().join("run");
    // 3 objects per class cannot serve 3-shot tasks with queries: the pools fail.
    let e = run::start(tiny_config(&dataset, &["data.task.shot=3"]), &run_dir, false).unwrap_err();
    assert!(e.to_string().contains("meta_train part"), "{e}");
    assert_eq!(names(&run_dir), ["run.lock"], "no config.toml or split.json before the run can begin");
    let e = run::resume(&run_dir, None, false).unwrap_err().to_string();
    assert!(e.contains("no checkpoint") && e.contains("--out"), "{e}");
    // A folder with a config but no checkpoint (a start killed before its first validation).
    std::fs::write(run_dir.join("config.toml"), tiny_config(&dataset, &[]).to_toml()).unwrap();
    assert_error(&train(&["--resume", run_dir.to_str().unwrap()]), &["no checkpoint", "run"]);
    assert_error(&train(&["--resume", dir.path().join("none").to_str().unwrap()]), &["no checkpoint"]);
    // A new start there is welcome.
    run::start(tiny_config(&dataset, &["optim.tasks=2", "optim.validate_every=2"]), &run_dir, false).unwrap();
    assert!(run_dir.join("latest.safetensors").is_file() && run_dir.join("split.json").is_file());
}

#[test]
fn a_second_writer_of_a_run_is_refused_while_the_first_holds_it() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = metaview_tests::procedural_dataset(dir.path(), 4);
    let run_dir = tiny_run(dir.path(), &dataset, "run");
    let latest = std::fs::read(run_dir.join("latest.safetensors")).unwrap();
    let held = run::RunLock::acquire(&run_dir).unwrap();
    let o = train(&["--resume", run_dir.to_str().unwrap(), "--tasks", "4", "--quiet"]);
    assert_error(&o, &["run.lock", "another metaview-train process"]);
    let e = run::resume(&run_dir, Some(4), false).unwrap_err().to_string();
    assert!(e.contains("another metaview-train process"), "{e}");
    let e = run::start(tiny_config(&dataset, &[]), &run_dir, false).unwrap_err().to_string();
    assert!(e.contains("another metaview-train process"), "{e}");
    assert_eq!(std::fs::read(run_dir.join("latest.safetensors")).unwrap(), latest, "nothing written");
    drop(held);
    assert_eq!(run::resume(&run_dir, Some(4), false).unwrap().tasks_done, 4);
}

#[test]
fn a_fifo_in_place_of_a_file_is_an_error_not_a_wait() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = metaview_tests::procedural_dataset(dir.path(), 4);
    let run_dir = tiny_run(dir.path(), &dataset, "run");
    let fifo = dir.path().join("fifo.toml");
    mkfifo(&fifo);
    let out = dir.path().join("new");
    let o = train(&["--config", fifo.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_error(&o, &["fifo.toml", "not a regular file"]);
    assert!(!out.exists());
    let r = run_dir.to_str().unwrap();
    for (file, args) in [
        ("config.toml", vec!["--resume", r, "--quiet"]),
        ("config.toml", vec!["eval", "--checkpoint", r, "--tasks", "2"]),
        ("latest.safetensors", vec!["--resume", r, "--quiet"]),
        ("best.safetensors", vec!["eval", "--checkpoint", r, "--tasks", "2"]),
        ("split.json", vec!["eval", "--checkpoint", r, "--tasks", "2"]),
        ("metrics.csv", vec!["plot", r]),
    ] {
        let kept = run_dir.join(format!("{file}.kept"));
        std::fs::rename(run_dir.join(file), &kept).unwrap();
        mkfifo(&run_dir.join(file));
        if file == "split.json" {
            // The run's split is where its config says: point it at the FIFO.
            let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
            let split = tiny_config(&dataset, &[]).data.split;
            let pointed = config.replace(&split.display().to_string(), &run_dir.join(file).display().to_string());
            assert_ne!(pointed, config);
            std::fs::write(run_dir.join("config.toml"), pointed).unwrap();
            assert_error(&train(&args), &[file, "not a regular file"]);
            std::fs::write(run_dir.join("config.toml"), config).unwrap();
        } else {
            assert_error(&train(&args), &[file, "not a regular file"]);
        }
        std::fs::remove_file(run_dir.join(file)).unwrap();
        std::fs::rename(&kept, run_dir.join(file)).unwrap();
    }
    // All put back, the run resumes.
    assert!(train(&["--resume", r, "--tasks", "4", "--quiet"]).status.success());
}

#[test]
fn a_kill_between_the_checkpoint_and_metrics_csv_loses_no_row() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = metaview_tests::procedural_dataset(dir.path(), 4);
    let run_dir = tiny_run(dir.path(), &dataset, "run");
    let one_row = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
    assert_eq!(one_row.lines().count(), 2);
    run::resume(&run_dir, Some(4), false).unwrap();
    let two_rows = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
    assert_eq!(two_rows.lines().count(), 3);
    // The second checkpoint is in place, the kill came before its metrics.csv row: the resume
    // (with nothing left to train) writes the row back from the checkpoint.
    std::fs::write(run_dir.join("metrics.csv"), &one_row).unwrap();
    assert_eq!(run::resume(&run_dir, None, false).unwrap().tasks_done, 4);
    assert_eq!(std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap(), two_rows);
    // A metrics.csv lost whole comes back too.
    std::fs::remove_file(run_dir.join("metrics.csv")).unwrap();
    run::resume(&run_dir, None, false).unwrap();
    assert_eq!(std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap(), two_rows);
}

#[test]
fn a_resume_with_an_edited_learning_rate_or_seed_is_refused_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = metaview_tests::procedural_dataset(dir.path(), 4);
    let run_dir = tiny_run(dir.path(), &dataset, "run");
    let r = run_dir.to_str().unwrap();
    let config_path = run_dir.join("config.toml");
    let original = std::fs::read_to_string(&config_path).unwrap();
    let latest = std::fs::read(run_dir.join("latest.safetensors")).unwrap();
    for (from, to, field) in [
        ("learning_rate = 0.001\n", "learning_rate = 0.002\n", "optim.learning_rate"),
        ("\nseed = 0\n", "\nseed = 9\n", "optim.seed"),
    ] {
        let edited = original.replacen(from, to, 1);
        assert_ne!(edited, original, "{from}");
        std::fs::write(&config_path, &edited).unwrap();
        let o = train(&["--resume", r, "--tasks", "4", "--quiet"]);
        assert_error(&o, &["config.toml", field, "--allow-changed-config"]);
        assert_eq!(std::fs::read(run_dir.join("latest.safetensors")).unwrap(), latest, "{field}: nothing trained");
        assert_eq!(std::fs::read_to_string(&config_path).unwrap(), edited, "{field}: the config is left as it was");
    }
    // Allowed, the change is said and the run trains on with it.
    std::fs::write(&config_path, original.replacen("learning_rate = 0.001\n", "learning_rate = 0.002\n", 1)).unwrap();
    let o = train(&["--resume", r, "--tasks", "4", "--allow-changed-config", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("optim.learning_rate: 0.001 -> 0.002"), "{}", stderr(&o));
    // The checkpoint now records the new rate: a further resume needs no flag.
    let o = train(&["--resume", r, "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stderr(&o).contains("changed"), "{}", stderr(&o));
}

#[test]
fn a_diverging_run_stops_at_its_first_non_finite_weight_and_saves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = metaview_tests::procedural_dataset(dir.path(), 4);
    let run_dir = dir.path().join("run");
    let mut args: Vec<String> = Vec::new();
    for s in tiny_sets(&dataset, &["optim.tasks=4", "optim.validate_every=2", "optim.learning_rate=1e300"]) {
        args.extend(["--set".to_string(), s]);
    }
    args.extend(["--out".into(), run_dir.display().to_string(), "--quiet".into()]);
    let o = train(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_error(&o, &["training stopped at task 2", "not finite"]);
    for file in ["latest.safetensors", "best.safetensors", "metrics.csv"] {
        assert!(!run_dir.join(file).exists(), "{file} written");
    }
}

#[test]
fn flags_out_of_range_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let absent = dir.path().join("absent");
    let run = absent.to_str().unwrap();
    for (args, flag) in [
        (vec!["eval", "--checkpoint", run, "--glimpses", "0"], "--glimpses"),
        (vec!["eval", "--checkpoint", run, "--glimpses", "100"], "--glimpses"),
        (vec!["eval", "--checkpoint", run, "--glimpses", "1000000000"], "--glimpses"),
        (vec!["eval", "--checkpoint", run, "--largest-move-prior", "NaN"], "--largest-move-prior"),
        (vec!["eval", "--checkpoint", run, "--largest-move-prior", "inf"], "--largest-move-prior"),
        (vec!["eval", "--checkpoint", run, "--largest-move-prior", "1e7"], "--largest-move-prior"),
        (
            vec![
                "eval",
                "--checkpoint",
                run,
                "--walk-ceiling",
                "--walk-chosen-on",
                "meta-val",
                "--choice-tasks",
                "1000000000",
            ],
            "--choice-tasks",
        ),
        (vec!["trajectories", "--checkpoint", run, "--out", "x.png", "--objects", "1000000000"], "--objects"),
        (vec!["trajectories", "--checkpoint", run, "--out", "x.png", "--objects", "0"], "--objects"),
        (vec!["bench", "--tasks", "0"], "--tasks"),
        (vec!["--resume", run, "--tasks", "9223372036854775808"], "--tasks"),
        (vec!["--resume", run, "--tasks", "1000000001"], "--tasks"),
    ] {
        let o = train(&args);
        assert_error(&o, &[flag]);
    }
    // A negative prior within range is a value, not a flag.
    let o = train(&["eval", "--checkpoint", run, "--largest-move-prior", "-2.5"]);
    assert_error(&o, &["absent"]);
    // A configuration out of range creates no run folder.
    let data = format!("data.dataset={}", metaview_tests::procedural_dataset(dir.path(), 3).display());
    for set in ["model.fusion=1000000000", "model.move_embedding=1000000000", "optim.validation_tasks=1000000000"] {
        let field = set.split('=').next().unwrap();
        assert_error(&train(&["--set", &data, "--set", set, "--out", run, "--quiet"]), &[field]);
        assert!(!absent.exists(), "{set}");
    }
}
