//! Few-shot tasks ("episodes"), sampled as a pure function of a seed and a task index.
//!
//! A task is N-way K-shot: N labels; a support set of K items per label and a query set of Q items
//! per label. An item is an object of the dataset plus the grid pose its first glimpse starts
//! from (drawn uniformly). Three modes:
//! - [`TaskMode::Category`]: labels are classes of a pool; support and query objects are
//!   distinct objects of those classes.
//! - [`TaskMode::IntraInstance`]: labels are instances of one class (a pool of one class);
//!   support and query are the same instances from distinct start views.
//! - [`TaskMode::InterInstance`]: each task first picks one class of the pool, then N of its
//!   instances as labels, as above.

use crate::data::dataset::{original_name, ViewGridDataset};
use metaview_core::{GridSpec, Pose};
use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How labels are formed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum TaskMode {
    /// Labels are classes; query objects are new objects of those classes.
    Category,
    /// Labels are instances of a single class; queries are the same instances from other views.
    IntraInstance,
    /// Pick a class per task, then its instances are the labels.
    #[value(alias = "instance")]
    InterInstance,
}

/// The shape of a task.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskShape {
    pub mode: TaskMode,
    /// N: labels per task.
    pub way: usize,
    /// K: support items per label.
    pub shot: usize,
    /// Q: query items per label.
    pub query: usize,
}

impl Default for TaskShape {
    /// The paper's main setting: category level, 5-way 1-shot, 5 queries per class.
    fn default() -> Self {
        TaskShape { mode: TaskMode::Category, way: 5, shot: 1, query: 5 }
    }
}

/// One object of a task, seen from a start pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TaskItem {
    /// Dataset object index.
    pub object: usize,
    /// Task label in `0..way`.
    pub label: usize,
    /// Pose of the first glimpse.
    pub start: Pose,
}

/// A sampled task.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Episode {
    pub way: usize,
    /// `way * shot` items, label-major.
    pub support: Vec<TaskItem>,
    /// `way * query` items, label-major.
    pub query: Vec<TaskItem>,
}

/// A pool that cannot supply the requested tasks.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PoolError {
    #[error("{mode:?} {way}-way {shot}-shot with {query} queries per label needs {need}, but the pool has {have}")]
    TooSmall { mode: TaskMode, way: usize, shot: usize, query: usize, need: String, have: String },
    #[error("way, shot and query must all be at least 1")]
    EmptyShape,
    #[error(
        "{way}-way {shot}-shot with {query} queries per label is above the limit of {MAX_TASK_OBJECTS} looks per task"
    )]
    TooLarge { way: usize, shot: usize, query: usize },
}

/// Most looks (support and query objects together, `way * (shot + query)`) a task may have.
pub const MAX_TASK_OBJECTS: usize = 1 << 16;

/// The classes (each a list of dataset object indices) tasks are drawn from.
#[derive(Clone, Debug)]
pub struct TaskPool {
    shape: TaskShape,
    grid: GridSpec,
    /// Category mode: candidate classes with at least `shot + query` meshes. Instance modes:
    /// candidate classes with at least `way` instances. Each class's objects are grouped by
    /// mesh ([`Groups`]).
    classes: Vec<Groups>,
}

/// A class's objects grouped by mesh: every rendering of one mesh (the original first, then its
/// augmented copies, named with [`crate::data::dataset::AUGMENTED_COPY_MARK`]) is one group, so that a task never
/// holds two renderings of one mesh. Without augmented copies every group is one object, and
/// tasks are drawn exactly as from a plain list of objects.
pub type Groups = Vec<Vec<usize>>;

/// One object of `group`: its only one, or (augmented copies) a random one.
fn pick(group: &[usize], rng: &mut ChaCha8Rng) -> usize {
    match group {
        [only] => *only,
        many => *many.choose(rng).expect("groups are never empty"),
    }
}

impl TaskPool {
    /// The pool of `classes` (dataset class indices) of `dataset`, checked against `shape`:
    /// classes too small for the shape are left out; too few usable classes is an error.
    /// Augmented copies of a mesh ([`crate::data::dataset::AUGMENTED_COPY_MARK`]) are grouped with it ([`Groups`]).
    pub fn new(dataset: &ViewGridDataset, classes: &[usize], shape: TaskShape) -> Result<TaskPool, PoolError> {
        let records = dataset.objects();
        let groups = classes
            .iter()
            .map(|&c| {
                let mut groups: Groups = Vec::new();
                let mut at: std::collections::HashMap<&str, usize> = std::collections::HashMap::new();
                for &object in dataset.objects_of_class(c) {
                    let mesh = original_name(&records[object].name);
                    match at.get(mesh) {
                        Some(&g) => groups[g].push(object),
                        None => {
                            at.insert(mesh, groups.len());
                            groups.push(vec![object]);
                        }
                    }
                }
                groups
            })
            .collect();
        TaskPool::from_groups(*dataset.grid(), groups, shape)
    }

    /// As [`TaskPool::new`], from explicit object lists (every object its own mesh).
    pub fn from_objects(grid: GridSpec, classes: Vec<Vec<usize>>, shape: TaskShape) -> Result<TaskPool, PoolError> {
        let groups = classes.into_iter().map(|objects| objects.into_iter().map(|o| vec![o]).collect()).collect();
        TaskPool::from_groups(grid, groups, shape)
    }

    /// As [`TaskPool::new`], from explicit groups (each group's first object its original; an
    /// empty group is no mesh and is left out).
    pub fn from_groups(grid: GridSpec, classes: Vec<Groups>, shape: TaskShape) -> Result<TaskPool, PoolError> {
        let classes: Vec<Groups> =
            classes.into_iter().map(|groups| groups.into_iter().filter(|g| !g.is_empty()).collect()).collect();
        let TaskShape { mode, way, shot, query } = shape;
        if way == 0 || shot == 0 || query == 0 {
            return Err(PoolError::EmptyShape);
        }
        // Checked first, so that `shot + query` and `way * shot` below cannot overflow.
        if shot.checked_add(query).and_then(|n| n.checked_mul(way)).is_none_or(|n| n > MAX_TASK_OBJECTS) {
            return Err(PoolError::TooLarge { way, shot, query });
        }
        let too_small = |need: String, have: String| PoolError::TooSmall { mode, way, shot, query, need, have };
        let usable: Vec<Groups> = match mode {
            TaskMode::Category => {
                let usable: Vec<Groups> = classes.into_iter().filter(|c| c.len() >= shot + query).collect();
                if usable.len() < way {
                    return Err(too_small(
                        format!("{way} classes with at least {} objects", shot + query),
                        format!("{} such classes", usable.len()),
                    ));
                }
                usable
            }
            TaskMode::IntraInstance | TaskMode::InterInstance => {
                if shot + query > grid.view_count() {
                    return Err(too_small(
                        format!("{} distinct start views per instance", shot + query),
                        format!("{} views per object", grid.view_count()),
                    ));
                }
                let usable: Vec<Groups> = classes.into_iter().filter(|c| c.len() >= way).collect();
                if usable.is_empty() {
                    return Err(too_small(format!("a class with at least {way} instances"), "none".into()));
                }
                if mode == TaskMode::IntraInstance && usable.len() != 1 {
                    return Err(too_small("exactly one class".into(), format!("{} classes", usable.len())));
                }
                usable
            }
        };
        Ok(TaskPool { shape, grid, classes: usable })
    }

    pub fn shape(&self) -> TaskShape {
        self.shape
    }

    /// Task number `index` of the stream `seed`: the same `(seed, index)` always gives the same
    /// task, independent of any other task drawn.
    pub fn sample(&self, seed: u64, index: u64) -> Episode {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(index);
        let TaskShape { mode, way, shot, query } = self.shape;
        let mut support = Vec::with_capacity(way * shot);
        let mut queries = Vec::with_capacity(way * query);
        let views = self.grid.view_count();
        let pose = |i: usize| self.grid.pose_at(i).expect("index below view_count");
        match mode {
            TaskMode::Category => {
                let picked: Vec<&Groups> = self.classes.choose_multiple(&mut rng, way).collect();
                for (label, groups) in picked.into_iter().enumerate() {
                    let chosen: Vec<&Vec<usize>> = groups.choose_multiple(&mut rng, shot + query).collect();
                    for (k, group) in chosen.into_iter().enumerate() {
                        let object = pick(group, &mut rng);
                        let item = TaskItem { object, label, start: pose(rng.random_range(0..views)) };
                        if k < shot {
                            support.push(item);
                        } else {
                            queries.push(item);
                        }
                    }
                }
            }
            TaskMode::IntraInstance | TaskMode::InterInstance => {
                let class = self.classes.choose(&mut rng).expect("pool is never empty");
                // An instance is a mesh as it is: augmented copies are not instances of their own.
                let instances: Vec<usize> = class.choose_multiple(&mut rng, way).map(|g| g[0]).collect();
                for (label, &object) in instances.iter().enumerate() {
                    let mut starts: Vec<usize> = (0..views).collect();
                    starts.shuffle(&mut rng);
                    for (k, &start) in starts[..shot + query].iter().enumerate() {
                        let item = TaskItem { object, label, start: pose(start) };
                        if k < shot {
                            support.push(item);
                        } else {
                            queries.push(item);
                        }
                    }
                }
            }
        }
        Episode { way, support, query: queries }
    }
}

impl TaskPool {
    /// The unknown queries of task `index` of stream `seed` in an open-set evaluation: `query`
    /// objects (from random start views) of each of `classes` further classes of the pool, none
    /// of which has an object in `task` (category mode), so none is in the task's gallery. Drawn
    /// from a stream of their own, so that the task itself is the closed-set one, item for item.
    /// Their `label` is `task.way` (no label of the task).
    pub fn sample_unknown(
        &self,
        seed: u64,
        index: u64,
        task: &Episode,
        classes: usize,
    ) -> Result<Vec<TaskItem>, PoolError> {
        let TaskShape { mode, way, shot, query } = self.shape;
        if mode != TaskMode::Category {
            return Err(PoolError::TooSmall {
                mode,
                way,
                shot,
                query,
                need: "category mode for unknown classes".into(),
                have: format!("{mode:?}"),
            });
        }
        let used =
            |c: &&Groups| task.support.iter().chain(&task.query).any(|item| c.iter().any(|g| g.contains(&item.object)));
        let others: Vec<&Groups> = self.classes.iter().filter(|c| !used(c)).collect();
        if others.len() < classes {
            return Err(PoolError::TooSmall {
                mode,
                way,
                shot,
                query,
                need: format!("{classes} classes beyond the task's {way} for unknown queries"),
                have: format!("{} classes in all", self.classes.len()),
            });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ UNKNOWN_STREAM);
        rng.set_stream(index);
        let views = self.grid.view_count();
        let mut items = Vec::with_capacity(classes * query);
        for groups in others.choose_multiple(&mut rng, classes) {
            let chosen: Vec<&Vec<usize>> = groups.choose_multiple(&mut rng, query).collect();
            for group in chosen {
                let object = pick(group, &mut rng);
                let start = self.grid.pose_at(rng.random_range(0..views)).expect("index below view_count");
                items.push(TaskItem { object, label: way, start });
            }
        }
        Ok(items)
    }
}

/// Seed offset of the unknown queries' stream.
const UNKNOWN_STREAM: u64 = 0x756e_6b6e_6f77_6e21;

/// The random stream for the moves of task `index` of a run seeded `seed`, independent of tasks'
/// contents.
pub fn move_rng(seed: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d6f_7665_7321);
    rng.set_stream(index);
    rng
}

/// Mean and 95% confidence half-width (normal approximation) of per-task accuracies.
pub fn mean_ci95(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = values.iter().sum::<f64>() / n;
    if values.len() < 2 {
        return (mean, f64::NAN);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, 1.96 * (var / n).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Fuzz regressions (fuzz/regressions/split_json-task-shape-*-overflow.bin): a shape whose
    /// `shot + query` or `way * (shot + query)` overflows, or is merely huge, is refused by size.
    #[test]
    fn huge_task_shapes_are_refused_before_any_arithmetic_overflows() {
        for mode in [TaskMode::Category, TaskMode::IntraInstance, TaskMode::InterInstance] {
            for (way, shot, query) in [(1, usize::MAX, 1), (usize::MAX, 1, 1), (2, 1 << 16, 1)] {
                let shape = TaskShape { mode, way, shot, query };
                let e = TaskPool::from_objects(GridSpec::PAPER, classes(), shape).unwrap_err();
                assert!(matches!(e, PoolError::TooLarge { .. }), "{mode:?} {way} {shot} {query}: {e}");
            }
        }
    }

    /// 8 classes; class c has 3 + c objects, numbered consecutively.
    fn classes() -> Vec<Vec<usize>> {
        let mut next = 0;
        (0..8)
            .map(|c| {
                let v: Vec<usize> = (next..next + 3 + c).collect();
                next += 3 + c;
                v
            })
            .collect()
    }

    fn class_of(object: usize) -> usize {
        classes().iter().position(|c| c.contains(&object)).unwrap()
    }

    fn shape(mode: TaskMode, way: usize, shot: usize, query: usize) -> TaskShape {
        TaskShape { mode, way, shot, query }
    }

    #[test]
    fn too_small_pools_are_refused() {
        let g = GridSpec::PAPER;
        // Only classes 4..8 have at least 7 objects: 4 classes, not 5.
        let e = TaskPool::from_objects(g, classes(), shape(TaskMode::Category, 5, 2, 5)).unwrap_err();
        assert!(e.to_string().contains("4 such classes"), "{e}");
        assert!(TaskPool::from_objects(g, classes(), shape(TaskMode::InterInstance, 11, 1, 1)).is_err());
        assert!(
            TaskPool::from_objects(GridSpec::TURNTABLE, classes(), shape(TaskMode::InterInstance, 2, 6, 7)).is_err()
        );
        assert!(
            TaskPool::from_objects(g, classes(), shape(TaskMode::IntraInstance, 3, 1, 1)).is_err(),
            "one class only"
        );
        assert!(TaskPool::from_objects(g, classes(), shape(TaskMode::Category, 0, 1, 1)).is_err());
    }

    proptest! {
        #[test]
        fn category_tasks_keep_their_invariants(seed in any::<u64>(), index in 0u64..1000, way in 1usize..=5, shot in 1usize..=2, query in 1usize..=3) {
            let pool = TaskPool::from_objects(GridSpec::PAPER, classes(), shape(TaskMode::Category, way, shot, query)).unwrap();
            let t = pool.sample(seed, index);
            prop_assert_eq!(&t, &pool.sample(seed, index));
            prop_assert_eq!(t.support.len(), way * shot);
            prop_assert_eq!(t.query.len(), way * query);
            // Each label is one class, different labels different classes, no object twice.
            let mut objects: Vec<usize> = t.support.iter().chain(&t.query).map(|i| i.object).collect();
            for label in 0..way {
                let items: Vec<&TaskItem> = t.support.iter().chain(&t.query).filter(|i| i.label == label).collect();
                prop_assert_eq!(items.len(), shot + query);
                let c = class_of(items[0].object);
                prop_assert!(items.iter().all(|i| class_of(i.object) == c));
                let others = t.support.iter().chain(&t.query).filter(|i| i.label != label);
                for o in others {
                    prop_assert_ne!(class_of(o.object), c);
                }
            }
            let n = objects.len();
            objects.sort();
            objects.dedup();
            prop_assert_eq!(objects.len(), n);
            prop_assert!(t.support.iter().chain(&t.query).all(|i| GridSpec::PAPER.contains(i.start)));
        }

        #[test]
        fn instance_tasks_reuse_objects_from_new_views(seed in any::<u64>(), index in 0u64..1000, way in 2usize..=3, shot in 1usize..=3, query in 1usize..=4) {
            let pool = TaskPool::from_objects(GridSpec::PAPER, classes(), shape(TaskMode::InterInstance, way, shot, query)).unwrap();
            let t = pool.sample(seed, index);
            let c = class_of(t.support[0].object);
            for label in 0..way {
                let s: Vec<&TaskItem> = t.support.iter().filter(|i| i.label == label).collect();
                let q: Vec<&TaskItem> = t.query.iter().filter(|i| i.label == label).collect();
                prop_assert_eq!((s.len(), q.len()), (shot, query));
                let object = s[0].object;
                prop_assert_eq!(class_of(object), c, "all instances from one class");
                prop_assert!(s.iter().chain(&q).all(|i| i.object == object));
                let mut starts: Vec<Pose> = s.iter().chain(&q).map(|i| i.start).collect();
                starts.sort();
                starts.dedup();
                prop_assert_eq!(starts.len(), shot + query, "start views are distinct");
            }
            let mut labels_objects: Vec<usize> = (0..way).map(|l| t.support.iter().find(|i| i.label == l).unwrap().object).collect();
            labels_objects.dedup();
            prop_assert_eq!(labels_objects.len(), way);
        }
    }

    #[test]
    fn different_indices_give_different_tasks() {
        let pool = TaskPool::from_objects(GridSpec::PAPER, classes(), shape(TaskMode::Category, 3, 1, 2)).unwrap();
        let tasks: Vec<Episode> = (0..20).map(|i| pool.sample(5, i)).collect();
        let distinct = tasks.iter().filter(|t| **t != tasks[0]).count();
        assert!(distinct >= 18, "{distinct}");
        // Every usable class shows up over many tasks.
        let mut seen = [false; 8];
        for i in 0..200 {
            for item in pool.sample(5, i).support {
                seen[class_of(item.object)] = true;
            }
        }
        assert!(seen.iter().all(|&s| s));
    }
}
