//! A training run killed with SIGKILL at random moments, and resumed each time, ends with the
//! same weights, bit for bit, as a run that was never interrupted (real processes, a tiny
//! config on the procedural objects).

use std::collections::HashMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};

fn train() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_metaview-train"));
    // One task thread: the two cores are shared with the test harness.
    c.env("RAYON_NUM_THREADS", "1").arg("--quiet").stdout(Stdio::null()).stderr(Stdio::piped());
    c
}

fn tensors(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

fn assert_same_tensors(a: &Path, b: &Path) {
    let (a, b) = (tensors(a), tensors(b));
    assert_eq!(a.len(), b.len());
    for (name, t) in &a {
        let (x, y) = (t.to_dtype(DType::F64).unwrap(), b[name].to_dtype(DType::F64).unwrap());
        let same =
            x.flatten_all().unwrap().to_vec1::<f64>().unwrap() == y.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert!(same, "tensor {name} differs from the uninterrupted run's");
    }
}

#[test]
fn a_run_killed_at_random_moments_resumes_to_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = metaview_tests::procedural_dataset(dir.path(), 4);
    let mut sets = metaview_tests::tiny_training_sets(&dataset);
    sets.extend(["optim.tasks=160".to_string(), "optim.validate_every=4".to_string()]);
    let start = |out: &Path| {
        let mut c = train();
        c.arg("--out").arg(out);
        for s in &sets {
            c.arg("--set").arg(s);
        }
        c
    };

    let straight = dir.path().join("straight");
    let began = Instant::now();
    let out = start(&straight).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let full_run = began.elapsed();

    // Kill, then resume (or start again, if the kill came before the run's first checkpoint),
    // until one attempt finishes by itself; in fresh folders until 8 kills have landed in all
    // (how many land in one folder depends on the machine's speed).
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut kills = 0;
    for round in 0..4 {
        let killed = dir.path().join(format!("killed-{round}"));
        let mut finished = false;
        for _ in 0..40 {
            let mut c = if killed.join("latest.safetensors").exists() {
                let mut c = train();
                c.arg("--resume").arg(&killed);
                c
            } else {
                start(&killed)
            };
            let mut child = c.spawn().unwrap();
            // Within the first 30 % of a whole run's time, so that most attempts are cut short.
            let delay = full_run.mul_f64(rng.random_range(0.0..0.3));
            let deadline = Instant::now() + delay;
            while Instant::now() < deadline && child.try_wait().unwrap().is_none() {
                std::thread::sleep(Duration::from_millis(5));
            }
            if let Some(status) = child.try_wait().unwrap() {
                let out = child.wait_with_output().unwrap();
                assert!(status.success(), "an attempt failed: {}", String::from_utf8_lossy(&out.stderr));
                finished = true;
                break;
            }
            child.kill().unwrap();
            child.wait().unwrap();
            kills += 1;
        }
        if !finished {
            // The kills kept landing too early; let the last resume run to its end.
            let out = train().arg("--resume").arg(&killed).output().unwrap();
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        }
        for file in ["latest.safetensors", "best.safetensors"] {
            assert_same_tensors(&straight.join(file), &killed.join(file));
        }
        if kills >= 8 {
            break;
        }
    }
    eprintln!("{kills} kills over a {full_run:?} run");
    assert!(kills >= 8, "only {kills} kills landed in 4 runs");
}
