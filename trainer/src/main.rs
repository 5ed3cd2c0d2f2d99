use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use metaview_core::selection::{MovePolicy, WalkSettings};
use metaview_runtime::data::split::SplitPart;
use metaview_runtime::process::{self, data_out, DataOut, StdoutError};
use metaview_trainer::analysis;
use metaview_trainer::config::{Objective, TrainConfig, MAX_EVAL_TASKS, MAX_GLIMPSES, MAX_TASKS};
use metaview_trainer::episode::{TaskMode, TaskShape};
use metaview_trainer::learner::{HeadRule, Variant};
use metaview_trainer::run::{self, deploy_policy, evaluate, EvalTasks, TaskData, TrainedRun};

/// candle allocates a fresh buffer for every op: glibc's allocator returns the large ones to the
/// system each time, paying page faults on every reuse; mimalloc keeps them.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc.h's `mi_option_purge_delay` (between `mi_option_eager_commit_delay` = 14 and
/// `mi_option_use_numa_nodes` = 16, which libmimalloc-sys names; it does not name this one).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory instead of handing it back to the system after mimalloc's default 10 ms:
/// a training task frees and re-allocates the same buffers every few milliseconds, and memory
/// handed back comes back as fresh pages the kernel must zero (5% of meta-training time,
/// `docs/BENCHMARKS.md`). The process's footprint stays at its peak, about one task's graph per
/// thread.
fn keep_freed_memory() {
    // SAFETY: sets one integer option; mimalloc reads it when it next considers purging.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

/// MetaView's meta-trainer: learns a view-selection policy and a recognizer that adapt to unseen
/// classes from a few examples. Without a subcommand, trains.
#[derive(Debug, Parser)]
#[command(name = "metaview-train", version, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// Training configuration (TOML); every field defaults to the paper's value.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a configuration field, e.g. `--set optim.tasks=5000` (repeatable).
    #[arg(long = "set", value_name = "FIELD=VALUE")]
    overrides: Vec<String>,
    /// Run folder to create.
    #[arg(long, required_unless_present = "resume")]
    out: Option<PathBuf>,
    /// Continue the run in this folder from its last checkpoint.
    #[arg(long, conflicts_with_all = ["config", "overrides", "out"])]
    resume: Option<PathBuf>,
    /// With --resume: train on until the run has seen this many tasks in all (its config's
    /// `optim.tasks` is raised to it), the same as a run configured with this count from the start.
    #[arg(long, requires = "resume", value_name = "N", value_parser = clap::value_parser!(u64).range(1..=MAX_TASKS))]
    tasks: Option<u64>,
    /// With --resume: train on even if the run's config.toml differs from the configuration its
    /// checkpoint was trained with (each change is said on stderr); without it such a resume is
    /// refused.
    #[arg(long, requires = "resume")]
    allow_changed_config: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Evaluate a trained run on a split part: accuracy over many tasks with a 95% confidence
    /// interval, and how varied the moves are.
    Eval(EvalArgs),
    /// Draw the paper's figure 5: the view grids of meta-test objects, one row each, with the
    /// views chosen by the run's learned policy (left) and by random moves (right) numbered.
    Trajectories(TrajectoryArgs),
    /// Redraw a run folder's `accuracy.png` and `entropy.png` from its `metrics.csv`.
    Plot {
        /// Run folder.
        run: PathBuf,
    },
    /// Measure meta-training throughput: per-task forward, backward and optimizer time.
    Bench(BenchArgs),
}

#[derive(Debug, clap::Args)]
struct BenchArgs {
    /// Training configuration (TOML); defaults as for training.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a configuration field (repeatable).
    #[arg(long = "set", value_name = "FIELD=VALUE")]
    overrides: Vec<String>,
    /// Tasks to time (after two warm-up tasks).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=MAX_EVAL_TASKS))]
    tasks: u64,
}

/// A trained run to look at, on a part of its split.
#[derive(Debug, clap::Args)]
struct RunArgs {
    /// Run folder (its config.toml and best.safetensors).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Dataset (default: the run's).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Split part.
    #[arg(long, default_value = "meta-test", value_parser = parse_part)]
    part: SplitPart,
}

impl RunArgs {
    /// The run's own config, the config with the dataset override, its data and weights.
    fn open(&self) -> Result<(TrainConfig, TrainConfig, TaskData, TrainedRun)> {
        let run_config = TrainConfig::load(Some(&self.checkpoint.join("config.toml")), &[])?;
        let mut config = run_config.clone();
        if let Some(d) = &self.dataset {
            config.data.dataset = d.clone();
        }
        let data = TaskData::open(&config)?;
        let trained = TrainedRun::load(&self.checkpoint, &data.dataset)?;
        Ok((run_config, config, data, trained))
    }
}

#[derive(Debug, clap::Args)]
struct EvalArgs {
    #[command(flatten)]
    run: RunArgs,
    /// Task mode (default: the run's).
    #[arg(long, value_enum)]
    mode: Option<TaskMode>,
    /// N (default: the run's).
    #[arg(long, value_parser = clap::value_parser!(u32).range(2..=64))]
    way: Option<u32>,
    /// K (default: the run's).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=256))]
    shot: Option<u32>,
    /// Queries per label (default: the run's).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=256))]
    query: Option<u32>,
    /// Number of test tasks.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    tasks: u64,
    /// Move policy (default: greedy for a learned policy, the training rule for baselines).
    #[arg(long, value_parser = policy_parser())]
    policy: Option<MovePolicy>,
    /// Also evaluate this move policy on the same tasks and report the paired difference of the
    /// accuracy (the first policy minus this one, with its 95% interval).
    #[arg(long, value_parser = policy_parser())]
    versus: Option<MovePolicy>,
    /// Move policy of the support objects (default: the queries'); a diagnostic.
    #[arg(long, value_parser = policy_parser())]
    support_policy: Option<MovePolicy>,
    /// Greedy policy: nats added to the largest move's log-probability before the argmax (0 = the
    /// plain greedy policy; large = always the largest move).
    #[arg(long, default_value_t = 0.0, value_parser = parse_prior, allow_negative_numbers = true)]
    largest_move_prior: f64,
    /// Also score every walk on the same tasks (support objects walked by the policy): the
    /// largest-move walk, the best fixed walk in hindsight, two label-knowing oracles per query
    /// (the walk that rates the true class highest; any walk that classifies it right), and per
    /// query the walk with the most confident prediction (no label, but every view seen).
    #[arg(long)]
    walk_ceiling: bool,
    /// With --walk-ceiling: also choose the best fixed walk (support objects and queries alike) on
    /// this split part's tasks, e.g. meta-validation, and score that walk on the evaluated tasks.
    #[arg(long, requires = "walk_ceiling", value_parser = parse_part, value_name = "PART")]
    walk_chosen_on: Option<SplitPart>,
    /// With --walk-chosen-on: the number of tasks the walk is chosen on (seed as --seed).
    #[arg(long, requires = "walk_chosen_on", default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=MAX_EVAL_TASKS))]
    choice_tasks: u64,
    /// Glimpses, 1 to 16 (default: the run's).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=MAX_GLIMPSES as u64))]
    glimpses: Option<usize>,
    /// Seed of the test task stream (the same seed gives every method the same tasks).
    #[arg(long, default_value_t = 2024)]
    seed: u64,
    /// Print JSON instead of a table row.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
struct TrajectoryArgs {
    #[command(flatten)]
    run: RunArgs,
    /// Objects drawn, one per class in turn (1 to 256).
    #[arg(long, default_value_t = 6, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=256))]
    objects: usize,
    /// Seed of the objects and start views.
    #[arg(long, default_value_t = 2024)]
    seed: u64,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
}

fn trajectories(args: TrajectoryArgs) -> Result<()> {
    use metaview_runtime::trace::{compose, save_png, walk_panel};
    use rand::{Rng, SeedableRng};
    let (_, config, data, trained) = args.run.open()?;
    let net = &trained.learner.net;
    let classes: Vec<Vec<usize>> =
        data.partition.part_classes(&data.dataset, args.run.part)?.into_iter().filter(|c| !c.is_empty()).collect();
    if classes.is_empty() {
        anyhow::bail!("{}: the split part {} has no objects", args.run.checkpoint.display(), args.run.part.key());
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let grid = *data.dataset.grid();
    let objects: Vec<usize> = (0..args.objects)
        .map(|i| classes[i % classes.len()][rng.random_range(0..classes[i % classes.len()].len())])
        .collect();
    let starts: Vec<metaview_core::Pose> = objects
        .iter()
        .map(|_| grid.pose_at(rng.random_range(0..grid.view_count())).expect("index below count"))
        .collect();
    let walks = |policy: MovePolicy, rng: &mut rand_chacha::ChaCha8Rng| {
        let walk = WalkSettings {
            policy,
            no_revisit: config.optim.no_revisit,
            largest_move_prior: 0.0,
            glimpses: config.model.glimpses,
        };
        net.rollout(&data.dataset, &objects, &starts, &walk, false, rng).map(|r| r.paths)
    };
    let learned = walks(deploy_policy(config.optim.policy), &mut rng)?;
    let random = walks(MovePolicy::Random, &mut rng)?;
    let size = data.dataset.image_size() as u32;
    let rows: Vec<_> = objects
        .iter()
        .enumerate()
        .map(|(i, &o)| {
            let view_of = |p| Some(data.dataset.view(o, p));
            vec![walk_panel(&grid, size, view_of, &learned[i]), walk_panel(&grid, size, view_of, &random[i])]
        })
        .collect();
    save_png(&compose(&rows), &args.out).with_context(|| format!("{}: cannot write", args.out.display()))?;
    for (i, &o) in objects.iter().enumerate() {
        let name = &data.dataset.objects()[o].name;
        let fmt = |path: &[metaview_core::Pose]| {
            path.iter().map(|p| format!("({},{})", p.elevation, p.azimuth)).collect::<Vec<_>>().join(" -> ")
        };
        eprintln!("{name:<28} learned {}   random {}", fmt(&learned[i]), fmt(&random[i]));
    }
    Ok(())
}

/// `--policy`, `--versus`, `--support-policy`: the trainer's names of the move policies (the
/// core's [`MovePolicy`]).
fn policy_parser() -> impl clap::builder::TypedValueParser<Value = MovePolicy> {
    use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
    PossibleValuesParser::new([
        PossibleValue::new("sample").help("Sample from the policy head (training)"),
        PossibleValue::new("greedy").help("The policy head's most likely move (MetaView at test time)"),
        PossibleValue::new("random").help("A uniformly random move (RandomMultiView)"),
        PossibleValue::new("largest").help("Always the largest move (LargestMultiView)"),
    ])
    .try_map(|name| name.parse::<MovePolicy>())
}

/// `--largest-move-prior`: finite nats, at most 10^6 either way (far past any log-probability gap).
fn parse_prior(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v.abs() <= 1e6 => Ok(v),
        _ => Err("expected a finite number of nats from -1e6 to 1e6".into()),
    }
}

fn parse_part(text: &str) -> Result<SplitPart, String> {
    match text {
        "meta-train" => Ok(SplitPart::MetaTrain),
        "meta-val" => Ok(SplitPart::MetaVal),
        "meta-test" => Ok(SplitPart::MetaTest),
        _ => Err("expected meta-train, meta-val or meta-test".into()),
    }
}

fn eval(args: EvalArgs) -> Result<()> {
    let (run_config, config, data, trained) = args.run.open()?;
    let t = run_config.data.task;
    let shape = TaskShape {
        mode: args.mode.unwrap_or(t.mode),
        way: args.way.map_or(t.way, |v| v as usize),
        shot: args.shot.map_or(t.shot, |v| v as usize),
        query: args.query.map_or(t.query, |v| v as usize),
    };
    if run_config.adaptation.variant == Variant::AllParameters && shape.way != t.way {
        anyhow::bail!(
            "{}: an all-parameter run has a fixed {}-way head; --way {} does not fit it",
            args.run.checkpoint.display(),
            t.way,
            shape.way
        );
    }
    let pool = data.pool(args.run.part, shape)?;
    let policy = args.policy.unwrap_or(deploy_policy(run_config.optim.policy));
    let glimpses = args.glimpses.unwrap_or(run_config.model.glimpses);
    let mut learner = trained.learner;
    learner.support_policy = args.support_policy;
    let walk = |policy| WalkSettings {
        policy,
        no_revisit: run_config.optim.no_revisit,
        largest_move_prior: args.largest_move_prior as f32,
        glimpses,
    };
    // The many-shot baseline's fine-tuning is tuned on meta-validation tasks of the same shape.
    let fine_tuning = if run_config.optim.objective == Objective::ManyShot {
        let val_pool = data.pool(SplitPart::MetaVal, shape)?;
        let tasks = run_config.optim.validation_tasks;
        let on_validation = EvalTasks {
            dataset: &data.dataset,
            pool: &val_pool,
            tasks,
            seed: run::validation_seed(run_config.optim.seed),
            walk: walk(policy),
        };
        let scores = run::tune_fine_tuning(&learner, &on_validation)?;
        let best = scores[0];
        eprintln!(
            "fine-tuning: {} iterations at rate {} ({:.2} % on {tasks} meta-validation tasks)",
            best.iterations,
            best.rate,
            100.0 * best.accuracy
        );
        learner.head_rule = HeadRule::FineTuned { iterations: best.iterations, rate: best.rate };
        Some(scores)
    } else {
        None
    };
    let on = |policy| EvalTasks {
        dataset: &data.dataset,
        pool: &pool,
        tasks: args.tasks,
        seed: args.seed,
        walk: walk(policy),
    };
    let e = evaluate(&learner, &on(policy))?;
    let versus = args.versus.map(|other| evaluate(&learner, &on(other)).map(|o| (other, o))).transpose()?;
    let difference = versus.as_ref().and_then(|(_, o)| e.paired_difference(o));
    let choice = args
        .walk_chosen_on
        .map(|part| {
            let choice_pool = data.pool(part, shape)?;
            let on_choice = EvalTasks { pool: &choice_pool, tasks: args.choice_tasks, ..on(policy) };
            let choice = analysis::choose_matched_walk(&learner, &on_choice)?;
            eprintln!("fixed walk chosen on {} tasks of {}: {:?}", choice.choice_tasks, part.key(), choice.moves);
            anyhow::Ok(choice)
        })
        .transpose()?;
    let ceiling =
        args.walk_ceiling.then(|| analysis::evaluate_walks(&learner, &on(policy), choice.as_ref())).transpose()?;
    if args.json {
        let mut out = serde_json::json!({
            "run": args.run.checkpoint.to_string_lossy(), "dataset": config.data.dataset.to_string_lossy(), "part": args.run.part.key(),
            "shape": shape, "policy": policy.name(), "glimpses": glimpses, "seed": args.seed, "evaluation": e,
            "fine_tuning_on_meta_val": fine_tuning, "support_policy": args.support_policy.map(MovePolicy::name),
            "largest_move_prior": args.largest_move_prior,
        });
        if let (Some((other, o)), Some((mean, ci95))) = (&versus, difference) {
            out["versus"] = serde_json::json!({
                "policy": other.name(), "evaluation": o, "paired_difference": { "mean": mean, "ci95": ci95 },
            });
        }
        if let Some(ceiling) = &ceiling {
            out["walk_ceiling"] = serde_json::to_value(ceiling)?;
        }
        if let Some(part) = args.walk_chosen_on {
            out["walk_chosen_on"] = serde_json::json!(part.key());
        }
        data_out().line(out)?;
    } else {
        let mut out = data_out();
        let row = |out: &mut DataOut, policy: MovePolicy, e: &run::Evaluation| -> Result<(), StdoutError> {
            out.line(format_args!(
                "{:<32} {:?} {}-way {}-shot T={} {:?}: {:.2} +- {:.2} % over {} tasks; distinct moves per step {:?}",
                args.run.checkpoint.display(),
                shape.mode,
                shape.way,
                shape.shot,
                glimpses,
                policy,
                100.0 * e.accuracy,
                100.0 * e.ci95,
                e.tasks,
                e.distinct_moves_per_step
            ))?;
            if let Some(hidden) = e.hidden_glimpses_per_walk {
                out.line(format_args!("  hidden glimpses per query walk: {hidden:.3}"))?;
            }
            Ok(())
        };
        row(&mut out, policy, &e)?;
        if let (Some((other, o)), Some((mean, ci95))) = (&versus, difference) {
            row(&mut out, *other, o)?;
            out.line(format_args!(
                "paired difference, {policy:?} - {other:?}: {:+.2} +- {:.2} points",
                100.0 * mean,
                100.0 * ci95
            ))?;
        }
        if let Some(c) = &ceiling {
            out.bytes(analysis::walk_ceiling_report(c, policy, args.walk_chosen_on).as_bytes())?;
        }
    }
    Ok(())
}

fn bench(args: BenchArgs) -> Result<()> {
    use std::time::Instant;
    let config = TrainConfig::load(args.config.as_deref(), &args.overrides)?;
    if config.adaptation.second_order() {
        metaview_trainer::learner::keep_gradient_graphs();
    }
    let data = TaskData::open(&config)?;
    let pool = data.pool(SplitPart::MetaTrain, config.data.task)?;
    let learner = run::learner_for(&config, &data.dataset)?;
    let mut adam =
        metaview_trainer::learner::Adam::new(&learner, config.optim.learning_rate, config.optim.weight_decay)?;
    let batch = config.optim.tasks_per_batch;
    let (mut forward, mut backward, mut step, mut wall) = (0.0, 0.0, 0.0, 0.0);
    let warm_up = 2u64.div_ceil(batch);
    let batches = args.tasks.div_ceil(batch);
    for b in 0..warm_up + batches {
        let t0 = Instant::now();
        let outcome = run::train_batch(&learner, &data.dataset, &pool, &config, None, b * batch, batch)?;
        let t1 = Instant::now();
        adam.step(&outcome.grads)?;
        let t2 = Instant::now();
        if b >= warm_up {
            forward += outcome.forward_seconds.iter().sum::<f64>();
            backward += outcome.backward_seconds.iter().sum::<f64>();
            step += (t2 - t1).as_secs_f64();
            wall += (t2 - t0).as_secs_f64();
        }
    }
    let n = (batches * batch) as f64;
    let t = config.data.task;
    data_out().line(format_args!(
        "{}-way {}-shot, {} queries per class, T={}, filters {}, hidden {}, {} tasks per batch on {} threads: \
         forward {:.1} ms, backward {:.1} ms per task (on its thread), optimizer {:.1} ms per batch; {:.2} tasks/s",
        t.way,
        t.shot,
        t.query,
        config.model.glimpses,
        config.model.filters,
        config.model.hidden,
        batch,
        metaview_trainer::parallel::task_threads().min(batch as usize),
        1e3 * forward / n,
        1e3 * backward / n,
        1e3 * step / batches as f64,
        n / wall
    ))?;
    Ok(())
}

fn main() -> ExitCode {
    process::install();
    if let Err(e) = process::check_thread_counts() {
        return process::exit_code(Err(anyhow::Error::from(e)));
    }
    keep_freed_memory();
    metaview_trainer::parallel::use_task_threads_from_env();
    let cli = Cli::parse();
    let result = match cli.command {
        Some(Command::Eval(args)) => eval(args),
        Some(Command::Bench(args)) => bench(args),
        Some(Command::Trajectories(args)) => trajectories(args),
        Some(Command::Plot { run }) => metaview_trainer::plot::draw_run_plots(&run).map_err(anyhow::Error::from),
        None => match (&cli.resume, &cli.out) {
            (Some(dir), _) => run::resume_with(dir, cli.tasks, cli.allow_changed_config, !cli.quiet)
                .map(|s| eprintln!("done: {} tasks", s.tasks_done))
                .map_err(anyhow::Error::from),
            (None, Some(dir)) => TrainConfig::load(cli.config.as_deref(), &cli.overrides)
                .map_err(anyhow::Error::from)
                .and_then(|config| Ok(run::start(config, dir, !cli.quiet)?))
                .map(|s| {
                    eprintln!(
                        "done: {} tasks, best validation accuracy {:.3} at {}",
                        s.tasks_done, s.best_validation_accuracy, s.best_at_tasks
                    )
                }),
            (None, None) => Err(anyhow::anyhow!("give --out RUN to train or --resume RUN to continue")),
        },
    };
    process::exit_code(result)
}
