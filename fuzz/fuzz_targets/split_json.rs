//! Split and task files: `split::ClassSplit::load` (the class-split JSON), the task shape
//! (`episode::TaskShape`, the `[data.task]` table of a training config and the shape `eval`
//! samples) deserialised from JSON and turned into tasks, and `ClassSplit::seeded`.
//!
//! Input: `[mode] ...`, `mode % 3`:
//! - 0: the rest is a split file: `ClassSplit::load`; a split that loads must validate, save,
//!   and load back equal.
//! - 1: `[n] json[n] pool...`: `n` bytes of JSON for a `TaskShape`; the rest is `arbitrary` data
//!   for a pool (grid, class sizes) and seeds. A shape that parses goes to
//!   `TaskPool::from_objects`, and a pool that builds samples two tasks, whose sizes, labels,
//!   objects and start poses are checked.
//! - 2: the rest is `arbitrary` data for `ClassSplit::seeded(classes, train, val, test, seed)`
//!   (the counts are `metaview-sim split --train/--val/--test`, any `usize`); a split that is
//!   made must validate and have the requested sizes.
#![no_main]

mod common;

use arbitrary::{Arbitrary, Unstructured};
use libfuzzer_sys::fuzz_target;
use metaview_runtime::data::episode::{TaskMode, TaskPool, TaskShape};
use metaview_runtime::data::split::{ClassSplit, SplitPart};
use metaview_core::GridSpec;

#[derive(Arbitrary, Debug)]
struct Pool {
    elevations: u8,
    azimuths: u8,
    class_sizes: Vec<u8>,
    seed: u64,
    index: u64,
}

#[derive(Arbitrary, Debug)]
struct Seeded {
    classes: Vec<String>,
    train: usize,
    val: usize,
    test: usize,
    seed: u64,
}

fn split_file(bytes: &[u8]) {
    let path = common::write_scratch("split.json", bytes);
    let Ok(split) = ClassSplit::load(&path) else { return };
    split.validate().expect("load validates");
    for part in SplitPart::ALL {
        assert!(!split.part(part).is_empty());
    }
    let again = common::scratch().join("split-again.json");
    split.save(&again).expect("a loaded split saves");
    assert_eq!(ClassSplit::load(&again).expect("a saved split loads"), split);
}

fn task_shape(json: &[u8], rest: &[u8]) {
    let Ok(shape) = serde_json::from_slice::<TaskShape>(json) else { return };
    let Ok(pool) = Pool::arbitrary(&mut Unstructured::new(rest)) else { return };
    let Ok(grid) = GridSpec::uniform(1 + pool.elevations as usize % 16, 1 + pool.azimuths as usize % 64) else {
        return;
    };
    // Classes of consecutive object numbers.
    let mut next = 0;
    let classes: Vec<Vec<usize>> = pool
        .class_sizes
        .iter()
        .take(24)
        .map(|&n| {
            let c: Vec<usize> = (next..next + n as usize).collect();
            next += n as usize;
            c
        })
        .collect();
    let Ok(tasks) = TaskPool::from_objects(grid, classes.clone(), shape) else { return };
    assert_eq!(tasks.shape(), shape);
    for index in [pool.index, pool.index.wrapping_add(1)] {
        let episode = tasks.sample(pool.seed, index);
        assert_eq!(episode.way, shape.way);
        assert_eq!(episode.support.len(), shape.way * shape.shot);
        assert_eq!(episode.query.len(), shape.way * shape.query);
        for item in episode.support.iter().chain(&episode.query) {
            assert!(item.label < shape.way);
            assert!(item.object < next, "object {} is not in the pool", item.object);
            assert!(grid.contains(item.start));
        }
        if shape.mode == TaskMode::Category {
            // Support and query objects of a label are distinct objects.
            for label in 0..shape.way {
                let mut objects: Vec<usize> = episode
                    .support
                    .iter()
                    .chain(&episode.query)
                    .filter(|i| i.label == label)
                    .map(|i| i.object)
                    .collect();
                let n = objects.len();
                objects.sort();
                objects.dedup();
                assert_eq!(objects.len(), n, "label {label} repeats an object");
            }
        }
    }
}

fn seeded(rest: &[u8]) {
    let Ok(s) = Seeded::arbitrary(&mut Unstructured::new(rest)) else { return };
    let classes: Vec<String> = s.classes.into_iter().take(64).collect();
    let Ok(split) = ClassSplit::seeded(&classes, s.train, s.val, s.test, s.seed) else { return };
    split.validate().expect("a seeded split is valid");
    assert_eq!((split.meta_train.len(), split.meta_val.len(), split.meta_test.len()), (s.train, s.val, s.test));
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    match mode % 3 {
        0 => split_file(rest),
        1 => {
            let Some((&n, rest)) = rest.split_first() else { return };
            let n = (n as usize).min(rest.len());
            task_shape(&rest[..n], &rest[n..]);
        }
        _ => seeded(rest),
    }
});
