//! Meta-training end to end with tiny models: the gradient of the whole loss, exact resume, and a
//! short run on real meshes that beats chance.

use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use metaview_core::selection::{MovePolicy, WalkSettings};
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::data::split::SplitPart;
use metaview_trainer::analysis;
use metaview_trainer::config::TrainConfig;
use metaview_trainer::episode::move_rng;
use metaview_trainer::learner::Learner;
use metaview_trainer::learner::{best_moves, LookaheadFit, LookaheadHorizon, LossWeights};
use metaview_trainer::run::{self, evaluate, EvalTasks, TaskData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A walk under `policy` with no revisits and no prior, `glimpses` glimpses.
fn walk(policy: MovePolicy, glimpses: usize) -> WalkSettings {
    WalkSettings { policy, no_revisit: true, largest_move_prior: 0.0, glimpses }
}

/// The procedural set at 16 px: 5 classes x `instances`.
fn procedural(dir: &Path, instances: u32) -> PathBuf {
    metaview_tests::procedural_dataset(dir, instances)
}

fn tiny_config(dataset: &Path, extra: &[&str]) -> TrainConfig {
    let mut sets = metaview_tests::tiny_training_sets(dataset);
    sets.extend(extra.iter().map(|s| s.to_string()));
    TrainConfig::load(None, &sets).unwrap()
}

/// The tiny configuration on the procedural set (4 instances per class), its data, its
/// meta-training pool and an F64 learner (seed 5) for gradient-level checks.
fn tiny_f64_learner(dir: &Path, extra: &[&str]) -> (TaskData, metaview_runtime::data::episode::TaskPool, Learner) {
    tiny_f64_learner_on(&procedural(dir, 4), extra)
}

/// [`tiny_f64_learner`] on the dataset at `dataset`. With the all-parameter variant, its N-way
/// head starts random (a zero head passes no gradient to the network).
fn tiny_f64_learner_on(
    dataset: &Path,
    extra: &[&str],
) -> (TaskData, metaview_runtime::data::episode::TaskPool, Learner) {
    let config = tiny_config(dataset, extra);
    let data = TaskData::open(&config).unwrap();
    let pool = data.pool(SplitPart::MetaTrain, config.data.task).unwrap();
    let d = &data.dataset;
    let moves = metaview_core::MoveSet::for_grid(d.grid());
    let mut learner =
        Learner::with_dtype(config.model, config.adaptation, *d.grid(), moves, d.image_size(), 5, DType::F64).unwrap();
    if config.adaptation.variant == metaview_trainer::learner::Variant::AllParameters {
        learner.use_all_parameter_step(config.data.task.way, &config.adaptation, config.loss).unwrap();
        let head = learner.named_vars().into_iter().find(|(n, _)| n == "maml_head.weight").unwrap().1;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let values: Vec<f64> = (0..head.elem_count()).map(|_| rng.random_range(-1.0..1.0)).collect();
        head.set(&Tensor::from_vec(values, head.dims(), head.device()).unwrap()).unwrap();
    }
    (data, pool, learner)
}

/// Six tasks of `pool` (seed 7), three glimpses walked by the largest move.
fn six_largest_move_tasks<'a>(
    dataset: &'a ViewGridDataset,
    pool: &'a metaview_runtime::data::episode::TaskPool,
) -> EvalTasks<'a> {
    EvalTasks { dataset, pool, tasks: 6, seed: 7, walk: walk(MovePolicy::Largest, 3) }
}

/// A pool of every class of the procedural set (its meta-training part has two, too few for
/// unknown objects of a further class beside 2-way tasks).
fn every_class_pool(dataset: &ViewGridDataset) -> metaview_runtime::data::episode::TaskPool {
    let classes: Vec<usize> = (0..dataset.classes().len()).collect();
    let shape = metaview_runtime::data::episode::TaskShape { way: 2, query: 2, ..Default::default() };
    metaview_runtime::data::episode::TaskPool::new(dataset, &classes, shape).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).unwrap().abs().unwrap().max_all().unwrap().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

/// The views of `grid` that a walk through `poses` has seen.
fn views_seen(grid: &metaview_core::GridSpec, poses: &[metaview_core::Pose]) -> metaview_core::ViewSet {
    let mut seen = metaview_core::ViewSet::new();
    for &p in poses {
        seen.insert(grid.view_index(p));
    }
    seen
}

/// Saves `learner`'s BatchNorm running statistics; calling the result puts them back, so that
/// every loss evaluation starts from the same ones (training updates them, the teacher reads them).
fn running_statistics_restorer(learner: &Learner) -> impl Fn() {
    let running: Vec<_> = learner.named_vars().into_iter().filter(|(n, _)| n.contains("running_")).collect();
    let saved: Vec<Tensor> = running.iter().map(|(_, v)| v.as_tensor().copy().unwrap()).collect();
    move || {
        for ((_, v), s) in running.iter().zip(&saved) {
            v.set(s).unwrap();
        }
    }
}

/// Autograd's directional derivative of the whole per-task loss (CE + REINFORCE surrogate +
/// entropy + look-ahead imitation + the unknown-object term, through two adaptation steps, three glimpses of GRU and encoder with BatchNorm in
/// training mode) equals central finite differences, in F64 along fixed random directions.
#[test]
fn whole_loss_gradient_matches_finite_differences() {
    whole_loss_gradient_check(&["adaptation.steps=2"], None, STEP);
}

/// The same with the normalised head, along every variable and along its scale alone.
#[test]
fn normalised_head_gradient_matches_finite_differences() {
    let sets = ["adaptation.steps=2", "adaptation.embedding=\"normalised\"", "adaptation.initial_embedding_scale=2.0"];
    whole_loss_gradient_check(&sets, None, STEP);
    whole_loss_gradient_check(&sets, Some("adapt.embedding_scale"), STEP);
}

/// The residual encoder form (the capacity screen's row F): its second convolution and batch
/// norm exist under their own names and carry gradient, and the whole loss's gradient through
/// both convolutions and the skip equals central finite differences, along every variable and
/// along the second convolution alone.
#[test]
fn residual_form_gradient_matches_finite_differences() {
    let sets = ["adaptation.steps=2", "model.form=\"residual\""];
    let dir = tempfile::tempdir().unwrap();
    let (_, _, learner) = tiny_f64_learner(dir.path(), &sets);
    let names: Vec<String> = learner.named_vars().into_iter().map(|(n, _)| n).collect();
    for name in ["encoder.0.conv2.weight", "encoder.0.bn2.weight", "encoder.0.bn2.running_var"] {
        assert!(names.iter().any(|n| n == name), "{name} missing from {names:?}");
    }
    // Two ReLUs a block put kinks closer: at the common step one direction crosses one (1.7e-3
    // off, where steps of 1e-7 and 1e-8 agree with autograd to 1e-8).
    whole_loss_gradient_check(&sets, None, STEP / 10.0);
    whole_loss_gradient_check(&sets, Some("encoder.0.conv2.weight"), STEP / 10.0);
}

/// The paper's all-parameter variant in its second-order form (`adaptation.first_order =
/// false`): the outer gradient, through the inner step's own gradient, equals central finite
/// differences of the whole loss with the inner step inside (F64, fixed random directions). The
/// first-order gradient of the same loss does not, so the check tells the two apart.
#[test]
fn second_order_all_parameter_gradient_matches_finite_differences() {
    // candle reads the switch once per thread: on a fresh thread.
    metaview_trainer::learner::keep_gradient_graphs();
    std::thread::spawn(|| {
        let dir = tempfile::tempdir().unwrap();
        let sets =
            ["adaptation.variant=\"all-parameters\"", "adaptation.inner_rate=0.5", "adaptation.first_order=false"];
        let (data, pool, learner) = tiny_f64_learner(dir.path(), &sets);
        let weights = LossWeights { reinforce: 1.0, entropy: 0.5, ..LossWeights::default() };
        let second = directional_derivatives(&learner, &data.dataset, &pool, weights, false, None, STEP);
        for (task, &(analytic, numeric)) in second.iter().enumerate() {
            assert!(close(analytic, numeric), "task {task}: second-order {analytic} vs finite differences {numeric}");
            assert!(analytic.abs() > 1e-3, "a vanishing gradient proves nothing");
        }
        let mut first_order = learner.clone();
        first_order.all_parameters.as_mut().unwrap().first_order = true;
        let first = directional_derivatives(&first_order, &data.dataset, &pool, weights, false, None, STEP);
        assert!(
            first.iter().any(|&(analytic, numeric)| !close(analytic, numeric)),
            "the first-order gradient also matched: the check cannot see the second-order term ({first:?})"
        );
    })
    .join()
    .unwrap();
}

/// The central finite differences' step along a direction of unit-bounded entries. The loss is
/// sharply curved (BatchNorm over six objects): larger steps see the curvature.
const STEP: f64 = 1e-6;

/// Whether a directional derivative by autograd and by finite differences agree (relative 1e-3).
fn close(analytic: f64, numeric: f64) -> bool {
    (analytic - numeric).abs() < 1e-3 * analytic.abs().max(numeric.abs()) + 1e-6
}

/// [`whole_loss_gradient_matches_finite_differences`] for the config `sets`, along random
/// directions of every variable, or of the variable named `only`.
fn whole_loss_gradient_check(sets: &[&str], only: Option<&str>, step: f64) {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, learner) = tiny_f64_learner(dir.path(), sets);
    let weights = LossWeights {
        reinforce: 1.0,
        entropy: 0.5,
        reward: metaview_trainer::learner::Reward::Correct,
        lookahead: 0.7,
        lookahead_temperature: 0.0,
        lookahead_fit: LookaheadFit::Imitate,
        lookahead_horizon: LookaheadHorizon::NextGlimpse,
        lookahead_shapes_state: true,
        lookahead_objects: 3,
        unknown: 0.4,
        unknown_classes: 1,
        contrastive: 0.3,
        contrastive_temperature: 0.5,
        distill: 0.0,
        distill_temperature: 4.0,
    };
    for (task, (analytic, numeric)) in
        directional_derivatives(&learner, &data.dataset, &pool, weights, true, only, step).into_iter().enumerate()
    {
        assert!(close(analytic, numeric), "{only:?} task {task}: autograd {analytic} vs finite differences {numeric}");
        assert!(analytic.abs() > 1e-3, "a vanishing gradient proves nothing");
    }
}

/// Per task of three of `pool`, the directional derivative of `learner`'s whole task loss (moves
/// sampled, with unknown objects of a further class when `with_unknown`) along a random
/// direction of every variable, or of the variable named `only`: by autograd, and by central
/// finite differences.
fn directional_derivatives(
    learner: &Learner,
    d: &ViewGridDataset,
    pool: &metaview_runtime::data::episode::TaskPool,
    weights: LossWeights,
    with_unknown: bool,
    only: Option<&str>,
    step: f64,
) -> Vec<(f64, f64)> {
    let vars: Vec<_> = learner
        .named_vars()
        .into_iter()
        .filter(|(n, _)| !n.ends_with("running_mean") && !n.ends_with("running_var"))
        .filter(|(n, _)| only.is_none_or(|o| o == n))
        .collect();
    assert!(!vars.is_empty(), "no variable {only:?}");
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut out = Vec::new();
    for task_index in 0..3 {
        let task = pool.sample(3, task_index);
        let unknown = if with_unknown {
            every_class_pool(d).sample_unknown(3, task_index, &task, 1).unwrap()
        } else {
            Vec::new()
        };
        // Every call starts from the same BatchNorm running statistics (the teacher uses them).
        let restore_running = running_statistics_restorer(&learner);
        let loss_of = || {
            restore_running();
            let (loss, _) = learner
                .task_loss(
                    d,
                    &task,
                    &unknown,
                    &walk(MovePolicy::Sample, learner.net.config.glimpses),
                    weights,
                    &mut move_rng(1, task_index),
                )
                .unwrap();
            loss
        };
        let loss_at = |scale: f64, direction: &[Tensor]| -> f64 {
            let saved: Vec<Tensor> = vars.iter().map(|(_, v)| v.as_tensor().copy().unwrap()).collect();
            for (((_, v), dir), s) in vars.iter().zip(direction).zip(&saved) {
                v.set(&(s + (dir * scale).unwrap()).unwrap()).unwrap();
            }
            let loss = loss_of().to_scalar::<f64>().unwrap();
            for ((_, v), s) in vars.iter().zip(saved) {
                v.set(&s).unwrap();
            }
            loss
        };
        let direction: Vec<Tensor> = vars
            .iter()
            .map(|(_, v)| {
                let values: Vec<f64> = (0..v.elem_count()).map(|_| rng.random_range(-1.0..1.0)).collect();
                Tensor::from_vec(values, v.dims(), v.device()).unwrap()
            })
            .collect();
        let grads = loss_of().backward().unwrap();
        let analytic: f64 = vars
            .iter()
            .zip(&direction)
            .map(|((_, v), dir)| {
                grads
                    .get(v.as_tensor())
                    .map_or(0.0, |g| (g * dir).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap())
            })
            .sum();
        let eps = step;
        let numeric = (loss_at(eps, &direction) - loss_at(-eps, &direction)) / (2.0 * eps);
        out.push((analytic, numeric));
    }
    out
}

/// The unknown-object term: objects of a further class, walked with the queries, add exactly
/// `loss.unknown` times their uniform cross-entropy (less ln N) to the task's loss, are kept out
/// of the query accuracy, and are of no class of the task.
#[test]
fn unknown_objects_add_their_weighted_term_and_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, learner) = tiny_f64_learner(dir.path(), &[]);
    let d = &data.dataset;
    let restore_running = running_statistics_restorer(&learner);
    for task_index in 0..3 {
        let task = pool.sample(9, task_index);
        let unknown = every_class_pool(d).sample_unknown(9, task_index, &task, 1).unwrap();
        assert_eq!(unknown.len(), task.query.len() / task.way, "one further class of `query` objects");
        let label_of = |object: usize| d.labels()[object];
        for item in &unknown {
            assert!(task.support.iter().all(|s| label_of(s.object) != label_of(item.object)), "a task's class");
        }
        let run = |weight: f64| {
            restore_running();
            let weights = LossWeights { unknown: weight, ..LossWeights::default() };
            let (loss, stats) = learner
                .task_loss(
                    d,
                    &task,
                    &unknown,
                    &walk(MovePolicy::Sample, learner.net.config.glimpses),
                    weights,
                    &mut move_rng(4, task_index),
                )
                .unwrap();
            (loss.to_scalar::<f64>().unwrap(), stats)
        };
        let (off, off_stats) = run(0.0);
        let (on, on_stats) = run(2.5);
        assert!(on_stats.unknown > 0.0, "a fresh network is not exactly uniform on unknown objects");
        assert_eq!(on_stats.unknown, off_stats.unknown);
        assert!((on - off - 2.5 * on_stats.unknown).abs() < 1e-12, "{on} - {off} != 2.5 x {}", on_stats.unknown);
        assert_eq!(on_stats.accuracy, off_stats.accuracy);
        assert_eq!(on_stats.cross_entropy, off_stats.cross_entropy);
        // The accuracy is the known queries' own: a multiple of 1 / (known queries).
        let known = task.query.len() as f64;
        assert!((on_stats.accuracy * known - (on_stats.accuracy * known).round()).abs() < 1e-9);
    }
}

/// Decoupled weight decay: from the same weights and gradients, one AdamW step differs from the
/// plain Adam step by exactly `lr * decay * w` on layer weights, and not at all on biases,
/// BatchNorm scales or the adaptation step sizes.
#[test]
fn weight_decay_shrinks_layer_weights_only() {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, learner) = tiny_f64_learner(dir.path(), &[]);
    let task = pool.sample(2, 0);
    let (loss, _) = learner
        .task_loss(
            &data.dataset,
            &task,
            &[],
            &walk(MovePolicy::Sample, learner.net.config.glimpses),
            LossWeights::default(),
            &mut move_rng(2, 0),
        )
        .unwrap();
    let grads = [loss.backward().unwrap()];
    let vars = learner.named_vars();
    let before: Vec<Tensor> = vars.iter().map(|(_, v)| v.as_tensor().copy().unwrap()).collect();
    let step_with = |decay: f64| -> Vec<Tensor> {
        for ((_, v), b) in vars.iter().zip(&before) {
            v.set(b).unwrap();
        }
        let mut adam = metaview_trainer::learner::Adam::new(&learner, 0.01, decay).unwrap();
        adam.step(&grads).unwrap();
        vars.iter().map(|(_, v)| v.as_tensor().copy().unwrap()).collect()
    };
    let plain = step_with(0.0);
    let decayed = step_with(0.5);
    let mut decaying = 0;
    for ((((name, var), b), p), d) in vars.iter().zip(&before).zip(&plain).zip(&decayed) {
        let layer_weight = name.ends_with(".weight") && var.rank() >= 2 && !name.contains("running_");
        let expected = if layer_weight && grads[0].get(var.as_tensor()).is_some() {
            decaying += 1;
            (b * (0.01 * 0.5)).unwrap()
        } else {
            b.zeros_like().unwrap()
        };
        let diff = max_abs_diff(&(p - d).unwrap(), &expected);
        assert!(diff < 1e-12, "{name}: AdamW differs from Adam by {diff} more than lr * decay * w");
    }
    assert!(decaying >= 5, "only {decaying} layer weights decayed");
}

/// The batched look-ahead teacher (every view encoded once, all moves in one GRU batch) picks,
/// for every query and policy step, the allowed move that a direct evaluation (one glimpse step
/// per candidate, views gathered afresh) scores best, and never a revisit.
#[test]
fn lookahead_teacher_picks_the_best_next_glimpse() {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, learner) = tiny_f64_learner(dir.path(), &[]);
    let d = &data.dataset;
    let grid = *d.grid();
    let moves = learner.net.moves;
    let net = &learner.net;
    let mut compared = 0;
    for task_index in 0..3 {
        let task = pool.sample(4, task_index);
        let mut rng = move_rng(2, task_index);
        let (_, rollout, head) = learner.forward_task(d, &task, &walk(MovePolicy::Sample, 3), true, &mut rng).unwrap();
        let scored: Vec<usize> = (0..task.query.len()).collect();
        let teacher = best_moves(
            &learner.lookahead_scores(d, &task, &scored, &rollout, &head, true, LookaheadHorizon::NextGlimpse).unwrap(),
        );
        assert_eq!(teacher.len(), 2, "one target per policy step");
        for (t, targets) in teacher.iter().enumerate() {
            for (&i, &chosen) in scored.iter().zip(targets) {
                let path = &rollout.paths[i];
                let seen = views_seen(&grid, &path[..=t]);
                let allowed = net.unvisited_moves(path[t], &seen);
                let score = |k: usize| -> f64 {
                    let pose = grid.apply(path[t], moves.get(k).unwrap());
                    let views =
                        net.gather_views(d, &[task.query[i].object], &[pose], &candle_core::Device::Cpu).unwrap();
                    let previous = net.one_hot(&[k], &candle_core::Device::Cpu).unwrap();
                    let state = rollout.states[t].narrow(0, i, 1).unwrap();
                    let (next, _) = net.step(&views, &previous, &state, false).unwrap();
                    let log_p = candle_nn::ops::log_softmax(&head.logits(&next).unwrap(), 1).unwrap();
                    log_p.to_vec2::<f64>().unwrap()[0][task.query[i].label]
                };
                let best = (0..moves.len()).filter(|&k| allowed[k]).map(score).fold(f64::NEG_INFINITY, f64::max);
                assert!(allowed[chosen as usize], "task {task_index} step {t} query {i}: the teacher revisits");
                assert!((score(chosen as usize) - best).abs() < 1e-9, "task {task_index} step {t} query {i}");
                compared += 1;
            }
        }
    }
    assert_eq!(compared, 3 * 2 * 4);
}

/// The end-of-walk teacher scores a move by the true class's log-probability at the last glimpse
/// of the walk continued by the greedy policy without revisits: checked against a direct
/// glimpse-by-glimpse evaluation (views gathered afresh) at T = 4, so that the continuation has
/// two moves on the first policy step; on the last policy step it equals the next-glimpse score.
#[test]
fn end_of_walk_teacher_follows_the_greedy_policy_to_the_last_glimpse() {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, learner) = tiny_f64_learner(dir.path(), &[]);
    let d = &data.dataset;
    let grid = *d.grid();
    let moves = learner.net.moves;
    let net = &learner.net;
    let cpu = candle_core::Device::Cpu;
    let task = pool.sample(4, 0);
    let mut rng = move_rng(2, 0);
    let glimpses = 4;
    let (_, rollout, head) =
        learner.forward_task(d, &task, &walk(MovePolicy::Sample, glimpses), true, &mut rng).unwrap();
    let scored: Vec<usize> = (0..task.query.len()).collect();
    let scores = |horizon| learner.lookahead_scores(d, &task, &scored, &rollout, &head, true, horizon).unwrap();
    let (walk, next) = (scores(LookaheadHorizon::EndOfWalk), scores(LookaheadHorizon::NextGlimpse));
    assert_eq!(walk.len(), glimpses - 1);
    assert_eq!(walk[glimpses - 2], next[glimpses - 2], "the last policy step looks one glimpse ahead either way");
    let mut differs = false;
    for t in 0..glimpses - 1 {
        for &i in &scored {
            let object = task.query[i].object;
            let seen = views_seen(&grid, &rollout.paths[i][..=t]);
            for k in 0..moves.len() {
                let Some(teacher) = walk[t][i][k] else {
                    assert!(!net.unvisited_moves(rollout.paths[i][t], &seen)[k], "a None is a revisit");
                    continue;
                };
                let (mut pose, mut seen, mut state, mut mv) =
                    (rollout.paths[i][t], seen, rollout.states[t].narrow(0, i, 1).unwrap(), k);
                for _ in t..glimpses - 1 {
                    pose = grid.apply(pose, moves.get(mv).unwrap());
                    seen.insert(grid.view_index(pose));
                    let views = net.gather_views(d, &[object], &[pose], &cpu).unwrap();
                    let (s, logits) = net.step(&views, &net.one_hot(&[mv], &cpu).unwrap(), &state, false).unwrap();
                    state = s;
                    let logits = logits.to_vec2::<f64>().unwrap().remove(0);
                    let open = net.unvisited_moves(pose, &seen);
                    mv =
                        (0..moves.len()).filter(|&j| open[j]).max_by(|&a, &b| logits[a].total_cmp(&logits[b])).unwrap();
                }
                let log_p = candle_nn::ops::log_softmax(&head.logits(&state).unwrap(), 1).unwrap();
                let direct = log_p.to_vec2::<f64>().unwrap()[0][task.query[i].label];
                assert!(
                    (f64::from(teacher) - direct).abs() < 1e-5,
                    "step {t} query {i} move {k}: {teacher} vs {direct}"
                );
                differs |= next[t][i][k].is_some_and(|n| (n - teacher).abs() > 1e-4);
            }
        }
    }
    assert!(differs, "before the last policy step the horizon must change some score");
}

/// A run of 2 tasks extended by resume to 4 ends with exactly the weights of a run that went to 4
/// without stopping; an extension below the tasks already trained is refused.
#[test]
fn resume_repeats_an_uninterrupted_run() {
    resume_repeats(&[]);
}

/// With weight averaging the average resumes too, and the best checkpoint keeps the average
/// that validation read while `latest.safetensors` goes on from the live weights.
#[test]
fn resume_repeats_an_uninterrupted_run_with_its_weight_average() {
    let (_, dir) = resume_repeats(&["optim.average_tasks=4"]);
    // One validation, at the end: the best checkpoint is the average then.
    let once = dir.path().join("once");
    let sets = ["optim.tasks=2", "optim.validate_every=2", "optim.average_tasks=4"];
    run::start(tiny_config(&dir.path().join("procedural.safetensors"), &sets), &once, false).unwrap();
    let load = |f: &str| candle_core::safetensors::load(once.join(f), &candle_core::Device::Cpu).unwrap();
    let (latest, best) = (load("latest.safetensors"), load("best.safetensors"));
    assert!(latest.contains_key("average.updates"), "latest.safetensors keeps the average");
    assert!(!best.keys().any(|k| k.starts_with("average.") || k.starts_with("adam.")), "best holds weights only");
    let mut moved = 0;
    for (name, weights) in &best {
        assert_eq!(max_abs_diff(weights, &latest[&format!("average.{name}")]), 0.0, "{name}: best is the average");
        moved += usize::from(max_abs_diff(weights, &latest[name]) > 0.0);
    }
    assert!(moved > 5, "only {moved} variables differ between the average and the live weights");
}

/// Trains 4 tasks straight and 2 + 2 resumed with `extra` set, checks that the two end alike,
/// and returns the straight run's folder (and the temporary folder that holds it).
fn resume_repeats(extra: &[&str]) -> (PathBuf, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let dataset = procedural(dir.path(), 4);
    let sets = |tasks: &'static str| [&["optim.validate_every=2", tasks][..], extra].concat();
    let straight = dir.path().join("straight");
    run::start(tiny_config(&dataset, &sets("optim.tasks=4")), &straight, false).unwrap();
    let resumed = dir.path().join("resumed");
    run::start(tiny_config(&dataset, &sets("optim.tasks=2")), &resumed, false).unwrap();
    let refused = run::resume(&resumed, Some(1), false).unwrap_err();
    assert!(format!("{refused:#}").contains("fewer than the 2 tasks"), "{refused:#}");
    let state = run::resume(&resumed, Some(4), false).unwrap();
    assert_eq!(state.tasks_done, 4);
    assert!(std::fs::read_to_string(resumed.join("config.toml")).unwrap().contains("tasks = 4\n"));
    let a = candle_core::safetensors::load(straight.join("latest.safetensors"), &candle_core::Device::Cpu).unwrap();
    let b = candle_core::safetensors::load(resumed.join("latest.safetensors"), &candle_core::Device::Cpu).unwrap();
    assert_eq!(a.len(), b.len());
    for (name, t) in &a {
        let diff = (t.to_dtype(candle_core::DType::F32).unwrap() - b[name].to_dtype(candle_core::DType::F32).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(diff, 0.0, "tensor {name} differs after resume");
    }
    let rows = |d: &Path| std::fs::read_to_string(d.join("metrics.csv")).unwrap().lines().count();
    assert_eq!(rows(&straight), rows(&resumed));
    // A run folder is never overwritten by a new start.
    assert!(run::start(tiny_config(&dataset, &["optim.tasks=2"]), &straight, false).is_err());
    (straight, dir)
}

/// A meta-batch on two threads gives, task for task, the gradients of the tasks run one after
/// another on the shared network, and the same BatchNorm running statistics afterwards.
#[test]
fn a_meta_batch_on_two_threads_equals_its_tasks_in_a_row() {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, learner) = tiny_f64_learner(dir.path(), &[]);
    let config = tiny_config(&dir.path().join("procedural.safetensors"), &[]);
    let o = &config.optim;
    let running: Vec<_> = learner.named_vars().into_iter().filter(|(n, _)| n.contains("running_")).collect();
    let snapshot = || running.iter().map(|(_, v)| v.as_tensor().copy().unwrap()).collect::<Vec<_>>();
    let restore = running_statistics_restorer(&learner);
    let in_a_row: Vec<_> = (0..3u64)
        .map(|j| {
            let task = pool.sample(o.seed, j);
            let mut rng = move_rng(o.seed, j);
            let (loss, _) = learner
                .task_loss(
                    &data.dataset,
                    &task,
                    &[],
                    &WalkSettings { no_revisit: o.no_revisit, ..walk(o.policy, learner.net.config.glimpses) },
                    config.loss,
                    &mut rng,
                )
                .unwrap();
            loss.backward().unwrap()
        })
        .collect();
    let statistics_in_a_row = snapshot();
    restore();
    assert!(statistics_in_a_row.iter().zip(snapshot()).any(|(a, b)| max_abs_diff(a, &b) > 1e-6));
    metaview_trainer::parallel::set_task_threads(2);
    let outcome = run::train_batch(&learner, &data.dataset, &pool, &config, None, 0, 3);
    metaview_trainer::parallel::set_task_threads(1);
    let outcome = outcome.unwrap();
    for (a, b) in statistics_in_a_row.iter().zip(snapshot()) {
        assert!(max_abs_diff(a, &b) < 1e-12);
    }
    assert_eq!(outcome.grads.len(), 3);
    for (sequential, parallel) in in_a_row.iter().zip(&outcome.grads) {
        for (name, var) in learner.named_vars() {
            match (sequential.get(var.as_tensor()), parallel.get(var.as_tensor())) {
                (Some(a), Some(b)) => assert!(max_abs_diff(a, b) < 1e-12, "gradient of {name} differs"),
                (None, None) => {}
                _ => panic!("gradient of {name} present in one run only"),
            }
        }
    }
}

/// Every walk is scored: the largest-move walk classifies exactly the queries that the largest
/// policy does, the walks taken by support and queries alike do not depend on the evaluated
/// policy, the oracles bound every fixed walk, and a walk chosen on other tasks is scored as the
/// hindsight walk's rival.
#[test]
fn walk_outcomes_cover_every_walk_and_bound_the_fixed_ones() {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, learner) = tiny_f64_learner(dir.path(), &[]);
    let m = learner.net.moves.len();
    let largest = learner.net.moves.index(learner.net.moves.largest()).unwrap();
    for i in 0..3u64 {
        let task = pool.sample(7, i);
        let o =
            analysis::walk_outcomes(&learner, &data.dataset, &task, &walk(MovePolicy::Largest, 3), &mut move_rng(7, i))
                .unwrap();
        assert_eq!(o.correct_per_walk.len(), m * m);
        assert_eq!(o.queries, task.query.len());
        let (logits, _, _) = learner
            .forward_task(&data.dataset, &task, &walk(MovePolicy::Largest, 3), false, &mut move_rng(7, i))
            .unwrap();
        let accuracy = metaview_trainer::learner::query_accuracy(&logits, &task).unwrap();
        assert_eq!(o.policy_correct, (accuracy * o.queries as f64).round() as usize);
        assert_eq!(o.correct_per_walk[largest * m + largest], (accuracy * o.queries as f64).round() as usize);
        // The largest walk on both sides is the largest policy, whichever side is enumerated.
        assert_eq!(o.correct_per_support_walk[largest * m + largest], o.correct_per_walk[largest * m + largest]);
        assert_eq!(o.correct_per_matched_walk[largest * m + largest], o.correct_per_walk[largest * m + largest]);
        let random =
            analysis::walk_outcomes(&learner, &data.dataset, &task, &walk(MovePolicy::Random, 3), &mut move_rng(7, i))
                .unwrap();
        assert_eq!(random.correct_per_matched_walk, o.correct_per_matched_walk);
        assert!(o.pooled_support_correct <= o.queries);
        let best_fixed = *o.correct_per_walk.iter().max().unwrap();
        assert!(o.any_walk_correct >= best_fixed && o.any_walk_correct <= o.queries);
        assert!(o.best_walk_correct <= o.any_walk_correct && o.confident_walk_correct <= o.any_walk_correct);
        assert!(o.majority_vote_correct <= o.any_walk_correct);
        for (w, &correct) in o.correct_per_walk.iter().enumerate() {
            let by_elevation: usize = o.correct_per_start_elevation_walk.iter().map(|c| c[w]).sum();
            assert_eq!(by_elevation, correct, "walk {w}: the start-elevation tallies add up to the walk's");
            let by_half = o.correct_per_query_half_walk[0][w] + o.correct_per_query_half_walk[1][w];
            assert_eq!(by_half, correct, "walk {w}: the query halves add up to the walk's");
            assert!(o.correct_per_support_walk[w] <= o.queries);
        }
    }
    let on = six_largest_move_tasks(&data.dataset, &pool);
    let c = analysis::evaluate_walks(&learner, &on, None).unwrap();
    assert_eq!(c.tasks, 6);
    assert_eq!(c.best_walk_per_start_elevation_moves.len(), learner.net.grid.elevation_count());
    let hindsight = [c.largest_walk.0, c.best_fixed_walk.0, c.best_walk_per_start_elevation.0];
    assert!(hindsight.windows(2).all(|w| w[0] <= w[1] + 1e-12), "each rule chooses among more walks: {hindsight:?}");
    assert!(c.best_fixed_walk_cross_fitted.0 <= c.best_fixed_walk.0 + 1e-12);
    assert!(c.best_walk_per_start_elevation_cross_fitted.0 <= c.best_walk_per_start_elevation.0 + 1e-12);
    assert!(c.best_walk_per_start_elevation.0 <= c.oracle_any_walk.0 + 1e-12);
    assert!(c.best_walk_per_task_cross_fitted.0 <= c.oracle_any_walk.0 + 1e-12);
    assert!(c.largest_walk.0 <= c.best_fixed_support_walk.0 + 1e-12);
    assert!(c.best_fixed_support_walk_cross_fitted.0 <= c.best_fixed_support_walk.0 + 1e-12);
    assert!(c.largest_walk.0 <= c.best_fixed_matched_walk.0 + 1e-12);
    assert_eq!(c.best_fixed_matched_walk_moves.len(), 2);
    assert_eq!(c.policy, c.largest_walk, "the largest policy is the largest walk, both sides");
    let paired = c.policy.0 - c.best_fixed_matched_walk_cross_fitted.0;
    assert!((c.policy_minus_best_fixed_matched_walk.0 - paired).abs() < 1e-12);
    assert!(c.chosen_matched_walk.is_none());
    // A walk chosen on these very tasks is the hindsight walk; chosen on other tasks, it does no
    // better here than the hindsight walk, and its paired difference is the difference of means.
    let here = analysis::choose_matched_walk(&learner, &on).unwrap();
    assert_eq!(
        (here.moves.clone(), here.accuracy_where_chosen),
        (c.best_fixed_matched_walk_moves.clone(), c.best_fixed_matched_walk)
    );
    let elsewhere = analysis::choose_matched_walk(&learner, &EvalTasks { seed: 8, tasks: 4, ..on }).unwrap();
    assert_eq!(elsewhere.choice_tasks, 4);
    let [scored_here, scored_elsewhere] = [&here, &elsewhere]
        .map(|choice| analysis::evaluate_walks(&learner, &on, Some(choice)).unwrap().chosen_matched_walk.unwrap());
    for scored in [&scored_here, &scored_elsewhere] {
        assert!(scored.accuracy.0 <= c.best_fixed_matched_walk.0 + 1e-12);
        assert!((scored.policy_minus_walk.0 - (c.policy.0 - scored.accuracy.0)).abs() < 1e-12);
    }
    assert_eq!(scored_here.accuracy, c.best_fixed_matched_walk);
}

/// Where the dataset records visibility, the hidden glimpses that `evaluate` counts along the
/// largest policy's walks are those the walk enumeration counts for the largest-move walk, the
/// walks with the fewest hidden glimpses have no more than any rule's, and the visibility
/// teacher scores each open move by its next view's visibility.
#[test]
fn hidden_glimpses_agree_between_the_policy_and_the_walk_enumeration() {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, learner) = tiny_f64_learner_on(&metaview_tests::procedural_board_dataset(dir.path(), 4), &[]);
    let d = &data.dataset;
    assert!(d.has_visibility());
    let on = six_largest_move_tasks(d, &pool);
    let largest = run::evaluate(&learner, &on).unwrap();
    let c = analysis::evaluate_walks(&learner, &on, None).unwrap();
    let h = c.hidden_glimpses.as_ref().unwrap();
    let counted = largest.hidden_glimpses_per_walk.unwrap();
    assert!((counted - h.largest_walk).abs() < 1e-12, "evaluate {counted} vs enumeration {}", h.largest_walk);
    assert!(h.random_walk > 0.0, "a board beside every object hides some walk's glimpses");
    for rule in [h.largest_walk, h.best_fixed_walk, h.random_walk] {
        assert!(h.least_hidden_walk <= rule + 1e-12, "{h:?}");
    }
    let least = c.least_hidden_walk.unwrap().0;
    assert!((0.0..=1.0).contains(&least) && least <= c.oracle_any_walk.0 + 1e-12);
    assert!(c.random_walk.0 <= c.best_fixed_walk.0 + 1e-12, "no walk beats the best one on average");
    // The visibility teacher scores each open move by its next view's recorded visibility.
    let task = pool.sample(7, 0);
    let (_, rollout, head) =
        learner.forward_task(d, &task, &walk(MovePolicy::Sample, 3), true, &mut move_rng(7, 0)).unwrap();
    let scored: Vec<usize> = (0..task.query.len()).collect();
    let teacher = learner.lookahead_scores(d, &task, &scored, &rollout, &head, true, LookaheadHorizon::NextVisibility);
    let teacher = teacher.unwrap();
    assert_eq!(teacher.len(), 2);
    for (t, step) in teacher.iter().enumerate() {
        for &i in &scored {
            let (pose, seen) = (rollout.paths[i][t], views_seen(d.grid(), &rollout.paths[i][..=t]));
            let open = learner.net.unvisited_moves(pose, &seen);
            for (k, mv) in learner.net.moves.iter().enumerate() {
                let want = open[k].then(|| d.visibility(task.query[i].object, d.grid().apply(pose, mv)).unwrap());
                assert_eq!(step[i][k], want, "step {t}, query {i}, move {k}");
            }
        }
    }
    // Without visibility there is nothing to count, and the visibility teacher is an error.
    let (plain, plain_pool, plain_learner) = tiny_f64_learner(dir.path(), &[]);
    let on = EvalTasks { dataset: &plain.dataset, pool: &plain_pool, ..on };
    assert_eq!(run::evaluate(&plain_learner, &on).unwrap().hidden_glimpses_per_walk, None);
    let task = plain_pool.sample(7, 0);
    let (_, rollout, head) = plain_learner
        .forward_task(&plain.dataset, &task, &walk(MovePolicy::Sample, 3), true, &mut move_rng(7, 0))
        .unwrap();
    let e = plain_learner
        .lookahead_scores(&plain.dataset, &task, &[0], &rollout, &head, true, LookaheadHorizon::NextVisibility)
        .unwrap_err();
    assert!(e.to_string().contains("records visibility") && e.to_string().contains("procedural.safetensors"), "{e}");
    // A run asking for the visibility teacher on such a dataset stops before it starts.
    let teacher = ["loss.lookahead=1.0", "loss.lookahead_horizon=\"next-visibility\""];
    let e = TaskData::open(&tiny_config(plain.dataset.path(), &teacher)).err().unwrap();
    assert!(
        format!("{e:#}").contains("next-visibility") && format!("{e:#}").contains("procedural.safetensors"),
        "{e:#}"
    );
}

/// A short run on real INFOMR meshes (4 small classes per part) beats chance on unseen classes.
#[test]
fn short_run_on_real_meshes_beats_chance() {
    let Some(data) = metaview_tests::shared_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (dataset, split) = metaview_tests::infomr_slice(&data, dir.path());
    let split_set = format!("data.split={}", split.display());
    let config = tiny_config(
        &dataset,
        &[
            &split_set,
            "data.task.way=3",
            "data.task.query=3",
            "model.filters=8",
            "model.hidden=32",
            "optim.tasks=120",
            "optim.validate_every=60",
            "optim.learning_rate=0.003",
        ],
    );
    let run_dir = dir.path().join("run");
    run::start(config.clone(), &run_dir, false).unwrap();
    for plot in ["accuracy.png", "entropy.png"] {
        let image = image::open(run_dir.join(plot)).unwrap();
        assert!(image.width() > 100 && image.height() > 100, "{plot} is drawn");
    }
    let opened = ViewGridDataset::open(&dataset).unwrap();
    let trained = run::TrainedRun::load(&run_dir, &opened).unwrap();
    let data = TaskData::open(&config).unwrap();
    let pool = data.pool(SplitPart::MetaTest, config.data.task).unwrap();
    let on =
        run::EvalTasks { dataset: &data.dataset, pool: &pool, tasks: 100, seed: 7, walk: walk(MovePolicy::Greedy, 3) };
    let e = evaluate(&trained.learner, &on).unwrap();
    let chance = 1.0 / 3.0;
    assert!(e.accuracy - e.ci95 > chance, "3-way accuracy {} +- {} does not beat chance", e.accuracy, e.ci95);
}

/// Intra-instance tasks: the instances of one class, cut into disjoint train / val / test parts
/// that are written down in the run folder.
#[test]
fn intra_instance_runs_use_disjoint_instances_of_one_class() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = procedural(dir.path(), 12);
    let config = tiny_config(&dataset, &["data.task.mode=\"intra-instance\"", "data.intra_class=mug", "optim.tasks=2"]);
    let run_dir = dir.path().join("run");
    run::start(config, &run_dir, false).unwrap();
    let parts: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("instances.json")).unwrap()).unwrap();
    assert_eq!(parts["class"], "mug");
    let names =
        |k: &str| parts[k].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_string()).collect::<Vec<_>>();
    let (train, val, test) = (names("meta_train"), names("meta_val"), names("meta_test"));
    assert_eq!((train.len(), val.len(), test.len()), (7, 2, 3));
    let mut all: Vec<String> = [train, val, test].concat();
    assert!(all.iter().all(|n| n.starts_with("mug/")));
    all.sort();
    all.dedup();
    assert_eq!(all.len(), 12);
    let e = TrainConfig::load(
        None,
        &[format!("data.dataset={}", dataset.display()), "data.task.mode=\"intra-instance\"".into()],
    )
    .unwrap_err();
    assert!(e.to_string().contains("data.intra_class"), "{e}");
}

/// The many-shot baseline: a classifier over the meta-training classes is trained (and saved),
/// validation and evaluation replace it by a head fine-tuned on each task's support, and the
/// fine-tuning grid is scored on meta-validation tasks, best first.
#[test]
fn many_shot_baseline_trains_a_classifier_and_fine_tunes_a_fresh_head() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = procedural(dir.path(), 4);
    let config = tiny_config(&dataset, &["optim.objective=\"many-shot\"", "optim.tasks=4", "optim.validate_every=2"]);
    let run_dir = dir.path().join("run");
    run::start(config.clone(), &run_dir, false).unwrap();
    let saved = candle_core::safetensors::load(run_dir.join("best.safetensors"), &candle_core::Device::Cpu).unwrap();
    assert_eq!(saved["classifier.weight"].dims(), &[2, 8], "one row per meta-training class (bottle, chair)");
    let trained = run::TrainedRun::load(&run_dir, &ViewGridDataset::open(&dataset).unwrap()).unwrap();
    assert_eq!(trained.learner.head_rule, metaview_trainer::learner::HeadRule::FineTuned { iterations: 50, rate: 0.1 });
    let data = TaskData::open(&config).unwrap();
    let pool = data.pool(SplitPart::MetaVal, config.data.task).unwrap();
    let on =
        run::EvalTasks { dataset: &data.dataset, pool: &pool, tasks: 6, seed: 1, walk: walk(MovePolicy::Greedy, 3) };
    let scores = run::tune_fine_tuning(&trained.learner, &on).unwrap();
    assert_eq!(scores.len(), 16);
    assert!(scores.windows(2).all(|w| w[0].accuracy >= w[1].accuracy), "best first");
    assert!(scores.iter().all(|s| (0.0..=1.0).contains(&s.accuracy)));
    // The meta-learned step sizes stay untouched by many-shot training (no task adaptation).
    assert_eq!(saved["adapt.step_sizes"].to_vec1::<f32>().unwrap(), vec![0.1]);
    // A meta-learning run can start from it (its classifier is left out); at a negligible
    // learning rate its weights stay the many-shot ones.
    let init = format!("optim.init_from={}", run_dir.display());
    let sets = [init.as_str(), "optim.tasks=2", "optim.validate_every=2", "optim.learning_rate=1e-12"];
    let meta_dir = dir.path().join("meta");
    run::start(tiny_config(&dataset, &sets), &meta_dir, false).unwrap();
    let meta = candle_core::safetensors::load(meta_dir.join("best.safetensors"), &candle_core::Device::Cpu).unwrap();
    assert!(!meta.contains_key("classifier.weight"));
    let name = "encoder.0.conv.weight";
    let diff = (&meta[name] - &saved[name]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff < 1e-6, "{name} moved by {diff}");
}

/// The paper's all-parameter variant: one first-order step of every weight (and of the N-way
/// head) on the support lowers the support's cross-entropy, and a short run trains and
/// evaluates (the inner step runs at test time too).
#[test]
fn all_parameter_step_lowers_the_support_loss() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = procedural(dir.path(), 4);
    let sets = ["adaptation.variant=\"all-parameters\"", "adaptation.inner_rate=0.5", "optim.tasks=2"];
    let config = tiny_config(&dataset, &sets);
    let data = TaskData::open(&config).unwrap();
    let pool = data.pool(SplitPart::MetaTrain, config.data.task).unwrap();
    let d = &data.dataset;
    let learner = run::learner_for(&config, d).unwrap();
    let step = learner.all_parameters.clone().expect("the variant is set");
    assert_eq!(step.head.weight.dims(), &[2, 8], "a fixed 2-way head");
    // A zero head (the initial one) passes no gradient to the network: start from a random one.
    let head_var = learner.named_vars().into_iter().find(|(n, _)| n == "maml_head.weight").unwrap().1;
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let values: Vec<f32> = (0..16).map(|_| rng.random_range(-1.0..1.0)).collect();
    head_var.set(&Tensor::from_vec(values, (2, 8), &candle_core::Device::Cpu).unwrap()).unwrap();
    let support_loss = |net: &metaview_trainer::network::MetaViewNet,
                        head: &metaview_trainer::head::LinearHead,
                        task: &metaview_trainer::episode::Episode| {
        let objects: Vec<usize> = task.support.iter().map(|i| i.object).collect();
        let starts: Vec<_> = task.support.iter().map(|i| i.start).collect();
        let mut rng = move_rng(0, 0);
        let r = net.rollout(d, &objects, &starts, &walk(MovePolicy::Largest, 3), false, &mut rng).unwrap();
        let labels: Vec<u32> = task.support.iter().map(|i| i.label as u32).collect();
        let targets = Tensor::new(labels.as_slice(), &candle_core::Device::Cpu).unwrap();
        candle_nn::loss::cross_entropy(&head.logits(&r.embedding).unwrap(), &targets)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    for task_index in 0..3 {
        let task = pool.sample(9, task_index);
        let mut rng = move_rng(9, task_index);
        let (net, head) = learner
            .all_parameter_step(&learner.net, &step, d, &task, &walk(MovePolicy::Largest, 3), false, false, &mut rng)
            .unwrap();
        let (before, after) = (support_loss(&learner.net, &step.head, &task), support_loss(&net, &head, &task));
        assert!(after < before - 1e-5, "task {task_index}: support loss {before} -> {after}");
    }
    run::start(config, &dir.path().join("run"), false).unwrap();
}

/// The all-parameter variant evaluates as it trains: the inner step and the query pass on batch
/// statistics, so an evaluation (`train = false`) gives the training-mode logits for the same
/// moves, and leaves the running statistics as they were. (Evaluating on running statistics
/// applied support gradients that training never shaped and gave every query one class:
/// validation was at chance while training accuracy rose.)
#[test]
fn all_parameter_variant_evaluates_as_it_trains() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = procedural(dir.path(), 4);
    let sets = ["adaptation.variant=\"all-parameters\"", "adaptation.inner_rate=0.5"];
    let config = tiny_config(&dataset, &sets);
    let data = TaskData::open(&config).unwrap();
    let pool = data.pool(SplitPart::MetaTrain, config.data.task).unwrap();
    let d = &data.dataset;
    let learner = run::learner_for(&config, d).unwrap();
    let head_var = learner.named_vars().into_iter().find(|(n, _)| n == "maml_head.weight").unwrap().1;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let values: Vec<f32> = (0..16).map(|_| rng.random_range(-1.0..1.0)).collect();
    head_var.set(&Tensor::from_vec(values, (2, 8), &candle_core::Device::Cpu).unwrap()).unwrap();
    let restore_running = running_statistics_restorer(&learner);
    let running = || -> Vec<Vec<f32>> {
        let vars = learner.named_vars().into_iter().filter(|(n, _)| n.contains("running_"));
        vars.map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect()
    };
    let logits_of = |train: bool, task_index: u64| -> Vec<Vec<f32>> {
        let task = pool.sample(9, task_index);
        let (logits, _, _) =
            learner.forward_task(d, &task, &walk(MovePolicy::Largest, 3), train, &mut move_rng(9, task_index)).unwrap();
        logits.to_vec2::<f32>().unwrap()
    };
    for task_index in 0..3 {
        restore_running();
        let before = running();
        let evaluated = logits_of(false, task_index);
        assert_eq!(running(), before, "task {task_index}: evaluation changed the running statistics");
        let trained = logits_of(true, task_index);
        assert_ne!(running(), before, "training records its batch statistics");
        for (e, t) in evaluated.iter().flatten().zip(trained.iter().flatten()) {
            assert!((e - t).abs() < 1e-5, "task {task_index}: evaluation logit {e} vs training {t}");
        }
    }
}

/// Learned per-tensor inner rates (`adaptation.learn_inner_rates`): every adapted weight has a
/// rate `maml_rates.<name>` starting at the fixed rate, so the first loss is the fixed-rate one;
/// the outer gradient reaches the rates and matches finite differences (F64).
#[test]
fn learned_inner_rates_start_at_the_fixed_rate_and_receive_the_outer_gradient() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = procedural(dir.path(), 4);
    let variant = ["adaptation.variant=\"all-parameters\"", "adaptation.inner_rate=0.3"];
    let fixed = tiny_config(&dataset, &variant);
    let learned = tiny_config(&dataset, &[variant.as_slice(), &["adaptation.learn_inner_rates=true"]].concat());
    let data = TaskData::open(&fixed).unwrap();
    let pool = data.pool(SplitPart::MetaTrain, fixed.data.task).unwrap();
    let d = &data.dataset;
    let moves = metaview_core::MoveSet::for_grid(d.grid());
    let make = |config: &TrainConfig| {
        let mut l =
            Learner::with_dtype(config.model, config.adaptation, *d.grid(), moves, d.image_size(), 5, DType::F64)
                .unwrap();
        let a = config.adaptation;
        l.use_all_parameter_step(config.data.task.way, &a, config.loss).unwrap();
        // A zero head passes no gradient to the network: start from a random one.
        let head = l.named_vars().into_iter().find(|(n, _)| n == "maml_head.weight").unwrap().1;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let values: Vec<f64> = (0..head.elem_count()).map(|_| rng.random_range(-1.0..1.0)).collect();
        head.set(&Tensor::from_vec(values, head.dims(), head.device()).unwrap()).unwrap();
        l
    };
    let (fixed_learner, learner) = (make(&fixed), make(&learned));
    let rates: Vec<_> = learner.named_vars().into_iter().filter(|(n, _)| n.starts_with("maml_rates.")).collect();
    let adapted =
        fixed_learner.named_vars().into_iter().filter(|(n, _)| !n.contains("running_") && n != "adapt.step_sizes");
    assert_eq!(rates.len(), adapted.count(), "one rate per adapted tensor");
    let task = pool.sample(5, 0);
    let loss_of = |l: &Learner| {
        let weights = LossWeights { reinforce: 0.0, ..LossWeights::default() };
        l.task_loss(d, &task, &[], &walk(MovePolicy::Largest, l.net.config.glimpses), weights, &mut move_rng(5, 0))
            .unwrap()
            .0
    };
    let restore_fixed = running_statistics_restorer(&fixed_learner);
    let restore = running_statistics_restorer(&learner);
    let (a, b) = (loss_of(&fixed_learner).to_scalar::<f64>().unwrap(), loss_of(&learner).to_scalar::<f64>().unwrap());
    assert!((a - b).abs() < 1e-12, "fixed-rate loss {a} against learned rates at their start {b}");
    restore_fixed();
    restore();
    let grads = loss_of(&learner).backward().unwrap();
    let (name, rate) = rates.iter().find(|(n, _)| n == "maml_rates.encoder.0.conv.weight").unwrap();
    let analytic = grads.get(rate.as_tensor()).unwrap().to_scalar::<f64>().unwrap();
    let at = |delta: f64| {
        restore();
        rate.set(&Tensor::new(0.3 + delta, rate.device()).unwrap()).unwrap();
        loss_of(&learner).to_scalar::<f64>().unwrap()
    };
    let eps = 1e-6;
    let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
    assert!(analytic.abs() > 1e-6, "{name}: a vanishing gradient proves nothing");
    assert!(
        (analytic - numeric).abs() < 1e-3 * analytic.abs().max(numeric.abs()) + 1e-7,
        "{name}: {analytic} vs {numeric}"
    );
}

/// `loss.lookahead_shapes_state = false` confines the imitation to the policy head: adding the
/// term changes the gradient of the policy weights but not of the encoder or the GRU; with
/// `true` it changes those too.
#[test]
fn detached_lookahead_trains_only_the_policy_head() {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, learner) = tiny_f64_learner(dir.path(), &[]);
    let d = &data.dataset;
    let task = pool.sample(6, 0);
    let restore_running = running_statistics_restorer(&learner);
    let gradient_change = |lookahead: f64, shapes_state: bool, name: &str| -> f64 {
        let grad = |weight: f64| {
            restore_running();
            let weights = LossWeights { lookahead: weight, lookahead_shapes_state: shapes_state, ..Default::default() };
            let (loss, _) = learner
                .task_loss(
                    d,
                    &task,
                    &[],
                    &walk(MovePolicy::Sample, learner.net.config.glimpses),
                    weights,
                    &mut move_rng(3, 0),
                )
                .unwrap();
            let var = learner.named_vars().into_iter().find(|(n, _)| n == name).unwrap().1;
            loss.backward().unwrap().get(var.as_tensor()).unwrap().copy().unwrap()
        };
        (grad(lookahead) - grad(0.0)).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap()
    };
    assert!(gradient_change(1.0, false, "policy.weight") > 1e-6);
    assert_eq!(gradient_change(1.0, false, "gru.hidden.weight"), 0.0);
    assert_eq!(gradient_change(1.0, false, "encoder.0.conv.weight"), 0.0);
    assert!(gradient_change(1.0, true, "gru.hidden.weight") > 1e-9);
}

/// A large enough largest-move prior turns the greedy policy into LargestMultiView, and support
/// objects walked by another policy than the queries (their own batch) give the same logits as
/// one batch when the walks agree; with no prior the greedy walks differ from the largest move.
#[test]
fn largest_move_prior_and_support_policy_agree_with_the_fixed_walk() {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, mut learner) = tiny_f64_learner(dir.path(), &[]);
    let d = &data.dataset;
    let task = pool.sample(4, 0);
    let outputs = |learner: &Learner, policy, prior: f32| {
        let on = WalkSettings { largest_move_prior: prior, ..walk(policy, 3) };
        let (logits, rollout, _) = learner.forward_task(d, &task, &on, false, &mut move_rng(4, 0)).unwrap();
        (logits.to_vec2::<f64>().unwrap(), rollout.paths)
    };
    let (largest_logits, largest_paths) = outputs(&learner, MovePolicy::Largest, 0.0);
    let (_, greedy_paths) = outputs(&learner, MovePolicy::Greedy, 0.0);
    assert_ne!(greedy_paths, largest_paths, "the tiny policy must not already be the largest move");
    let (logits, paths) = outputs(&learner, MovePolicy::Greedy, 1e6);
    assert_eq!(paths, largest_paths);
    learner.support_policy = Some(MovePolicy::Greedy);
    let (split_logits, split_paths) = outputs(&learner, MovePolicy::Largest, 1e6);
    assert_eq!(split_paths, largest_paths, "the rollout is the queries'");
    for (a, b) in largest_logits.iter().flatten().zip(logits.iter().flatten()) {
        assert!((a - b).abs() < 1e-9, "greedy under the prior: {a} vs {b}");
    }
    for (a, b) in largest_logits.iter().flatten().zip(split_logits.iter().flatten()) {
        assert!((a - b).abs() < 1e-9, "separate support batch: {a} vs {b}");
    }
}

/// `optim.objective = "policy-head"` fits the policy head of a trained run and leaves every other
/// tensor of it, BatchNorm running statistics included, bit for bit as it was.
#[test]
fn policy_head_objective_trains_the_policy_head_alone() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = procedural(dir.path(), 4);
    let base = dir.path().join("base");
    run::start(tiny_config(&dataset, &["optim.tasks=2", "optim.validate_every=2"]), &base, false).unwrap();
    let head = dir.path().join("head");
    let init_from = format!("optim.init_from=\"{}\"", base.display());
    let extra = [
        "optim.tasks=4",
        "optim.validate_every=2",
        "optim.objective=\"policy-head\"",
        "optim.policy=\"sample\"",
        "loss.lookahead=1.0",
        "loss.lookahead_fit=\"regress\"",
        "loss.lookahead_temperature=1.0",
        "loss.lookahead_horizon=\"end-of-walk\"",
        init_from.as_str(),
    ];
    run::start(tiny_config(&dataset, &extra), &head, false).unwrap();
    let cpu = candle_core::Device::Cpu;
    let before = candle_core::safetensors::load(base.join("best.safetensors"), &cpu).unwrap();
    let after = candle_core::safetensors::load(head.join("latest.safetensors"), &cpu).unwrap();
    let mut changed = Vec::new();
    for (name, t) in before.iter().filter(|(n, _)| !n.starts_with("adam.")) {
        let diff = (t.to_dtype(DType::F64).unwrap() - after[name].to_dtype(DType::F64).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        if diff > 0.0 {
            changed.push(name.clone());
        }
    }
    changed.sort();
    assert_eq!(changed, ["policy.bias", "policy.weight"]);
    let metrics = std::fs::read_to_string(head.join("metrics.csv")).unwrap();
    let header: Vec<&str> = metrics.lines().next().unwrap().split(',').collect();
    let last: Vec<f64> = metrics.lines().last().unwrap().split(',').map(|v| v.parse().unwrap()).collect();
    let variance = last[header.iter().position(|&h| h == "lookahead_variance").unwrap()];
    assert!(variance > 0.0, "the teacher's scores spread over the moves");
}

/// Contrastive pretraining (`optim.objective = "contrastive"`) shapes every layer the final state
/// depends on but not the policy head (its moves take no part in the term), its validation
/// accuracy is a few-shot one of the prototype head, and episodic training starts from it.
#[test]
fn contrastive_pretraining_trains_the_recognizer_and_episodic_training_starts_from_it() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = procedural(dir.path(), 4);
    let pre = dir.path().join("pre");
    let extra =
        ["optim.tasks=4", "optim.validate_every=2", "optim.objective=\"contrastive\"", "optim.policy=\"random\""];
    run::start(tiny_config(&dataset, &extra), &pre, false).unwrap();
    let cpu = candle_core::Device::Cpu;
    let config = tiny_config(&dataset, &extra);
    let data = TaskData::open(&config).unwrap();
    let init = run::learner_for(&config, &data.dataset).unwrap();
    let after = candle_core::safetensors::load(pre.join("latest.safetensors"), &cpu).unwrap();
    let mut changed = Vec::new();
    for (name, var) in init.named_vars() {
        if name.ends_with("running_mean") || name.ends_with("running_var") {
            continue;
        }
        let diff =
            (var.as_tensor() - &after[&name]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        if diff > 0.0 {
            changed.push(name);
        }
    }
    for layer in ["encoder.", "fusion.", "gru.", "move_embedding."] {
        assert!(changed.iter().any(|n| n.starts_with(layer)), "{layer}: {changed:?}");
    }
    assert!(!changed.iter().any(|n| n.starts_with("policy.") || n.starts_with("adapt.")), "{changed:?}");
    let metrics = std::fs::read_to_string(pre.join("metrics.csv")).unwrap();
    let header: Vec<&str> = metrics.lines().next().unwrap().split(',').collect();
    for line in metrics.lines().skip(1) {
        let row: Vec<f64> = line.split(',').map(|v| v.parse().unwrap()).collect();
        let at = |h: &str| row[header.iter().position(|&x| x == h).unwrap()];
        assert!(at("loss").is_finite() && at("loss") > 0.0, "{line}");
        assert!((0.0..=1.0).contains(&at("train_accuracy")), "{line}");
        assert!(at("val_accuracy") > 0.0 && at("val_accuracy") <= 1.0, "{line}");
    }
    let episodic = dir.path().join("episodic");
    let init_from = format!("optim.init_from=\"{}\"", pre.display());
    run::start(
        tiny_config(&dataset, &["optim.tasks=2", "optim.validate_every=2", "loss.contrastive=0.5", &init_from]),
        &episodic,
        false,
    )
    .unwrap();
    assert!(episodic.join("best.safetensors").exists());
}

/// Self-distillation: a many-shot student taught by a many-shot run (`optim.teacher`,
/// `loss.distill`) trains to other weights than the same student untaught, and a teacher that is
/// not a many-shot run is refused by name.
#[test]
fn a_many_shot_student_learns_from_its_teacher() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = procedural(dir.path(), 4);
    let many_shot =
        ["optim.tasks=6", "optim.validate_every=6", "optim.objective=\"many-shot\"", "optim.policy=\"random\""];
    let teacher = dir.path().join("teacher");
    run::start(tiny_config(&dataset, &[&many_shot[..], &["optim.seed=3"]].concat()), &teacher, false).unwrap();
    let taught = format!("optim.teacher=\"{}\"", teacher.display());
    let student = dir.path().join("student");
    run::start(
        tiny_config(&dataset, &[&many_shot[..], &[taught.as_str(), "loss.distill=2"]].concat()),
        &student,
        false,
    )
    .unwrap();
    let alone = dir.path().join("alone");
    run::start(tiny_config(&dataset, &many_shot), &alone, false).unwrap();
    let cpu = candle_core::Device::Cpu;
    let weights = |d: &Path| candle_core::safetensors::load(d.join("latest.safetensors"), &cpu).unwrap();
    let (a, b) = (weights(&student), weights(&alone));
    // Adam's first step is the sign of the gradient, alike for both; the later ones differ.
    let diff = (&a["classifier.weight"] - &b["classifier.weight"]).unwrap().abs().unwrap().max_all().unwrap();
    assert!(diff.to_scalar::<f32>().unwrap() > 1e-6, "the teacher's term changed nothing");

    let meta = dir.path().join("meta");
    run::start(tiny_config(&dataset, &["optim.tasks=2", "optim.validate_every=2"]), &meta, false).unwrap();
    let wrong = format!("optim.teacher=\"{}\"", meta.display());
    let e = run::start(
        tiny_config(&dataset, &[&many_shot[..], &[wrong.as_str(), "loss.distill=1"]].concat()),
        &dir.path().join("refused"),
        false,
    )
    .err()
    .expect("a meta-learning run is no many-shot teacher");
    assert!(e.to_string().contains("optim.teacher") && e.to_string().contains("many-shot"), "{e}");
}

/// A network that follows a rollout's paths and moves ends in the rollout's own states: what
/// the self-distillation teacher relies on to see what its student saw.
#[test]
fn following_a_rollouts_paths_repeats_its_states() {
    let dir = tempfile::tempdir().unwrap();
    let (data, pool, learner) = tiny_f64_learner(dir.path(), &[]);
    let task = pool.sample(2, 0);
    let objects: Vec<usize> = task.query.iter().map(|i| i.object).collect();
    let starts: Vec<_> = task.query.iter().map(|i| i.start).collect();
    let glimpses = learner.net.config.glimpses;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let rollout = learner
        .net
        .rollout(&data.dataset, &objects, &starts, &walk(MovePolicy::Sample, glimpses), false, &mut rng)
        .unwrap();
    assert!(rollout.moves.iter().any(|m| m.iter().any(|&k| k != rollout.moves[0][0])), "the walks differ");
    let followed = learner.net.follow(&data.dataset, &objects, &rollout.paths, &rollout.moves, false).unwrap();
    assert_eq!(max_abs_diff(&followed, &rollout.embedding), 0.0);
    let short: Vec<Vec<usize>> = rollout.moves.iter().map(|m| m[1..].to_vec()).collect();
    assert!(learner.net.follow(&data.dataset, &objects, &rollout.paths, &short, false).is_err());
}
