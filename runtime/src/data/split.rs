//! Splits for meta-learning.
//!
//! - [`ClassSplit`]: disjoint meta-train / meta-validation / meta-test class lists, either loaded
//!   from a file (e.g. the canonical `infomr-split.json`) or drawn from a seed, and written down as
//!   JSON so that every experiment names the exact split it used.
//! - [`InstanceSplit`]: within one class, which instances are seen and which are held out.

use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::atomic::write_atomically;
use crate::data::dataset::ViewGridDataset;
use crate::limits::{read_limited, MAX_SPLIT_BYTES};

/// Which part of a [`ClassSplit`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SplitPart {
    MetaTrain,
    MetaVal,
    MetaTest,
}

/// A name that is not a split part's.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("expected meta-train, meta-val or meta-test")]
pub struct UnknownPart;

impl SplitPart {
    pub const ALL: [SplitPart; 3] = [SplitPart::MetaTrain, SplitPart::MetaVal, SplitPart::MetaTest];

    /// The part written as on the command line: `meta-train`, `meta-val` or `meta-test`.
    pub fn parse(text: &str) -> Result<SplitPart, UnknownPart> {
        SplitPart::ALL.into_iter().find(|p| p.key().replace('_', "-") == text).ok_or(UnknownPart)
    }

    /// The JSON key of this part.
    pub fn key(self) -> &'static str {
        match self {
            SplitPart::MetaTrain => "meta_train",
            SplitPart::MetaVal => "meta_val",
            SplitPart::MetaTest => "meta_test",
        }
    }
}

/// A split that is malformed or does not fit a dataset.
#[derive(Debug, thiserror::Error)]
pub enum SplitError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: not a class split: {source}", path.display())]
    Json { path: PathBuf, source: serde_json::Error },
    #[error("class `{class}` is in both {first} and {second}")]
    Overlap { class: String, first: &'static str, second: &'static str },
    #[error("{part} is empty")]
    EmptyPart { part: &'static str },
    #[error("class `{class}` of {part} is not in dataset {}", dataset.display())]
    UnknownClass { class: String, part: &'static str, dataset: PathBuf },
    #[error("cannot split {classes} classes into {train} + {val} + {test}")]
    NotEnoughClasses { classes: usize, train: usize, val: usize, test: usize },
    /// A split file whose content is refused: the file, then why.
    #[error("{}: {problem}", path.display())]
    Content { path: PathBuf, problem: Box<SplitError> },
}

/// Disjoint class lists for meta-training, meta-validation and meta-testing.
///
/// JSON form: `{"meta_train": [...], "meta_val": [...], "meta_test": [...], "seed": 7}` (`seed`
/// only for seeded splits).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassSplit {
    pub meta_train: Vec<String>,
    pub meta_val: Vec<String>,
    pub meta_test: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

impl ClassSplit {
    /// Shuffles the sorted `classes` with ChaCha8 seeded by `seed` and cuts them into `train`,
    /// `val` and `test` classes (the rest unused). The same inputs always give the same split.
    pub fn seeded(
        classes: &[String],
        train: usize,
        val: usize,
        test: usize,
        seed: u64,
    ) -> Result<ClassSplit, SplitError> {
        let wanted = train.checked_add(val).and_then(|n| n.checked_add(test));
        if wanted.is_none_or(|n| n > classes.len()) || train == 0 || val == 0 || test == 0 {
            return Err(SplitError::NotEnoughClasses { classes: classes.len(), train, val, test });
        }
        let mut order: Vec<String> = classes.to_vec();
        order.sort();
        order.dedup();
        if order.len() < train + val + test {
            return Err(SplitError::NotEnoughClasses { classes: order.len(), train, val, test });
        }
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        let mut part = |n: usize| {
            let mut p: Vec<String> = order.drain(..n).collect();
            p.sort();
            p
        };
        let split =
            ClassSplit { meta_train: part(train), meta_val: part(val), meta_test: part(test), seed: Some(seed) };
        Ok(split)
    }

    /// Reads and validates a split file.
    pub fn load(path: &Path) -> Result<ClassSplit, SplitError> {
        let text =
            read_limited(path, MAX_SPLIT_BYTES).map_err(|e| SplitError::Io { path: path.into(), source: e.into() })?;
        let split: ClassSplit =
            serde_json::from_slice(&text).map_err(|source| SplitError::Json { path: path.into(), source })?;
        split.validate().map_err(|e| SplitError::Content { path: path.into(), problem: Box::new(e) })?;
        Ok(split)
    }

    /// Writes the split as pretty JSON, atomically.
    pub fn save(&self, path: &Path) -> Result<(), SplitError> {
        let mut text = serde_json::to_string_pretty(self).expect("a split always encodes as JSON");
        text.push('\n');
        write_atomically(path, text.as_bytes()).map_err(|source| SplitError::Io { path: path.into(), source })
    }

    pub fn part(&self, part: SplitPart) -> &[String] {
        match part {
            SplitPart::MetaTrain => &self.meta_train,
            SplitPart::MetaVal => &self.meta_val,
            SplitPart::MetaTest => &self.meta_test,
        }
    }

    /// Checks that no part is empty and no class is in two parts (or twice in one).
    pub fn validate(&self) -> Result<(), SplitError> {
        let mut seen: std::collections::HashMap<&str, &'static str> = std::collections::HashMap::new();
        for part in SplitPart::ALL {
            if self.part(part).is_empty() {
                return Err(SplitError::EmptyPart { part: part.key() });
            }
            for class in self.part(part) {
                if let Some(first) = seen.insert(class, part.key()) {
                    return Err(SplitError::Overlap { class: class.clone(), first, second: part.key() });
                }
            }
        }
        Ok(())
    }

    /// Dataset class indices of `part`, in the split's order; every class must be in the dataset.
    pub fn class_indices(&self, dataset: &ViewGridDataset, part: SplitPart) -> Result<Vec<usize>, SplitError> {
        self.part(part)
            .iter()
            .map(|class| {
                dataset.class_index(class).ok_or_else(|| SplitError::UnknownClass {
                    class: class.clone(),
                    part: part.key(),
                    dataset: dataset.path().to_path_buf(),
                })
            })
            .collect()
    }
}

/// The instances of one class cut into a seen part and a held-out part.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct InstanceSplit {
    pub seen: Vec<usize>,
    pub held_out: Vec<usize>,
}

impl InstanceSplit {
    /// Holds out `round(objects.len() * held_out_fraction)` of `objects` (at least one and at most
    /// all but one when there are two or more), drawn with ChaCha8 seeded by `seed`; both parts
    /// keep the input order.
    pub fn seeded(objects: &[usize], held_out_fraction: f64, seed: u64) -> InstanceSplit {
        let n = objects.len();
        let mut k = (n as f64 * held_out_fraction.clamp(0.0, 1.0)).round() as usize;
        if n >= 2 {
            k = k.clamp(1, n - 1);
        }
        let mut order: Vec<usize> = (0..n).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        let mut held = vec![false; n];
        for &i in &order[..k] {
            held[i] = true;
        }
        let (held_out, seen): (Vec<(usize, bool)>, Vec<(usize, bool)>) =
            objects.iter().copied().zip(held).partition(|&(_, h)| h);
        InstanceSplit {
            seen: seen.into_iter().map(|p| p.0).collect(),
            held_out: held_out.into_iter().map(|p| p.0).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("class{i:02}")).collect()
    }

    /// Fuzz regression (fuzz/regressions/split_json-seeded-count-overflow.bin): counts whose sum
    /// overflows are refused, not added.
    #[test]
    fn counts_that_overflow_are_refused() {
        let e = ClassSplit::seeded(&names(5), usize::MAX, usize::MAX, 2, 0).unwrap_err();
        assert!(matches!(e, SplitError::NotEnoughClasses { .. }), "{e}");
    }

    #[test]
    fn seeded_split_is_deterministic_and_disjoint() {
        let a = ClassSplit::seeded(&names(20), 12, 3, 5, 7).unwrap();
        let b = ClassSplit::seeded(&names(20), 12, 3, 5, 7).unwrap();
        let c = ClassSplit::seeded(&names(20), 12, 3, 5, 8).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        a.validate().unwrap();
        assert_eq!((a.meta_train.len(), a.meta_val.len(), a.meta_test.len()), (12, 3, 5));
        let mut shuffled = names(20);
        shuffled.reverse();
        assert_eq!(ClassSplit::seeded(&shuffled, 12, 3, 5, 7).unwrap(), a, "input order must not matter");
        assert!(ClassSplit::seeded(&names(5), 3, 2, 1, 0).is_err());
    }

    #[test]
    fn save_load_round_trip_and_validation() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("split.json");
        let a = ClassSplit::seeded(&names(10), 6, 2, 2, 1).unwrap();
        a.save(&path).unwrap();
        assert_eq!(ClassSplit::load(&path).unwrap(), a);
        std::fs::write(&path, r#"{"meta_train":["a","b"],"meta_val":["c"],"meta_test":["a"]}"#).unwrap();
        let e = ClassSplit::load(&path).unwrap_err();
        assert!(matches!(&e, SplitError::Content { problem, .. } if matches!(**problem, SplitError::Overlap { .. })));
        assert!(e.to_string().starts_with(&format!("{}: class `", path.display())), "{e}");
        std::fs::write(&path, r#"{"meta_train":["a"],"meta_val":["c"],"meta_tset":["d"]}"#).unwrap();
        let e = ClassSplit::load(&path).unwrap_err();
        assert!(e.to_string().contains("split.json"), "{e}");
    }

    #[test]
    fn instance_split_partitions_the_objects() {
        let objects: Vec<usize> = (100..110).collect();
        let s = InstanceSplit::seeded(&objects, 0.3, 4);
        assert_eq!(s.held_out.len(), 3);
        assert_eq!(s.seen.len(), 7);
        let mut all = [s.seen.clone(), s.held_out.clone()].concat();
        all.sort();
        assert_eq!(all, objects);
        assert_eq!(s, InstanceSplit::seeded(&objects, 0.3, 4));
        assert_eq!(InstanceSplit::seeded(&[1, 2], 0.0, 0).held_out.len(), 1);
    }
}
