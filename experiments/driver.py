#!/usr/bin/env python3
"""Runs an experiment of experiments/runs.toml, the one list of this project's experiments.

    python3 experiments/driver.py --list
    python3 experiments/driver.py EXPERIMENT [--tasks N] [--param NAME=VALUE ...] [--dry-run]

Builds the binaries and renders the datasets (each once), trains or resumes every run (a run
that has trained more tasks than asked is left as it is), side by side where a step lists
several runs, and evaluates into experiments/results/LABEL.json
(written as LABEL.json.partial, then renamed), each result stamped with a "provenance" object:
git revision (+"-dirty"), sha256 of the run folder's config.toml, experiment, eval argv.
`--dry-run` prints every command in order, as shell, and runs nothing. Schema: experiments/README.md.
Python 3.11 standard library only.
"""
import argparse
import ast
import hashlib
import itertools
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RUNS_TOML = ROOT / "experiments" / "runs.toml"
# Trained runs whose weights are committed (a session's runs/ does not outlive it): see its README.
CHECKPOINTS = ROOT / "experiments" / "checkpoints"
RESULTS = "experiments/results"

STEP_KINDS = ("train", "eval", "last_checkpoint", "snapshot", "command", "include", "stop", "do", "export",
              "runtime_eval")
STEP_KEYS = set(STEP_KINDS) | {"when", "foreach", "threads", "params"}
RUN_KEYS = {"run", "tasks", "set", "refit", "dataset"}
EVAL_KEYS = {"label", "run", "flags", "keep_existing", "when"}
EXPORT_KEYS = {"run", "model", "flags", "centred", "centre_on"}
RUNTIME_EVAL_KEYS = {"label", "model", "flags", "dataset"}
EXPERIMENT_KEYS = {"description", "tasks", "dataset", "threads", "params", "vars", "lists", "steps"}


class Stop(Exception):
    """A `stop` step: the experiment ends here (`exit 0`)."""


class ConfigError(Exception):
    pass


# ---------------------------------------------------------------- templates and conditions

def _arith(node, env):
    """Integer arithmetic over the variables, as bash's $(( )) (division truncates)."""
    if isinstance(node, ast.Expression):
        return _arith(node.body, env)
    if isinstance(node, ast.Constant) and isinstance(node.value, int):
        return node.value
    if isinstance(node, ast.Name):
        if node.id not in env:
            raise ConfigError(f"unknown variable {node.id!r}")
        try:
            return int(env[node.id])
        except ValueError:
            raise ConfigError(f"variable {node.id}={env[node.id]!r} is not an integer") from None
    if isinstance(node, ast.BinOp):
        a, b = _arith(node.left, env), _arith(node.right, env)
        ops = {ast.Add: lambda: a + b, ast.Sub: lambda: a - b, ast.Mult: lambda: a * b,
               ast.Div: lambda: int(a / b), ast.FloorDiv: lambda: int(a / b), ast.Mod: lambda: a % b}
        for op, f in ops.items():
            if isinstance(node.op, op):
                return f()
    raise ConfigError(f"unsupported expression: {ast.dump(node)}")


def arith(expr, env):
    if isinstance(expr, int):
        return expr
    try:
        tree = ast.parse(str(expr).strip(), mode="eval")
    except SyntaxError:
        raise ConfigError(f"bad expression {expr!r}") from None
    return _arith(tree, env)


def expand(text, env):
    """{NAME} is a variable, any other {EXPR} integer arithmetic over the variables."""
    if not isinstance(text, str):
        return str(text)

    def one(m):
        inner = m.group(1).strip()
        if inner in env:
            return str(env[inner])
        return str(arith(inner, env))
    return re.sub(r"\{([^{}]+)\}", one, text)


def parse_condition(cond, env):
    """('value', bool) for a comparison, ('file', op, path) for a test done when the step runs."""
    text = expand(cond, env).strip()
    for op in (" == ", " != "):
        if op in text:
            a, b = (s.strip().strip("'\"") for s in text.split(op, 1))
            return ("value", (a == b) == (op == " == "))
    word, _, path = text.partition(" ")
    if word in ("exists", "missing", "nonempty", "empty", "trained") and path.strip():
        return ("file", word, path.strip())
    raise ConfigError(f"bad condition {cond!r}")


def run_trained(folder):
    """Whether the run folder has finished its training: its state.json's tasks_done at least its
    config's optim.tasks (a run still training, or stopped, has a best checkpoint that is not
    its last word). A run absent from runs/ is read from its committed copy
    (experiments/checkpoints/NAME), which the step's restore puts there."""
    if not folder.exists() and folder.parent == ROOT / "runs":
        folder = CHECKPOINTS / folder.name
    try:
        done = json.loads((folder / "state.json").read_text())["tasks_done"]
        tasks = tomllib.loads((folder / "config.toml").read_text())["optim"]["tasks"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return isinstance(done, int) and isinstance(tasks, int) and done >= tasks


def file_test(word, path):
    p = ROOT / path
    if word == "trained":
        return run_trained(p)
    return {"exists": p.exists(), "missing": not p.exists(),
            "nonempty": p.is_file() and p.stat().st_size > 0,
            "empty": not (p.is_file() and p.stat().st_size > 0)}[word]


def shell_test(word, path):
    q = shlex.quote(path)
    if word == "trained":
        return f"python3 experiments/driver.py --trained {q}"
    return {"exists": f"[ -e {q} ]", "missing": f"[ ! -e {q} ]",
            "nonempty": f"[ -s {q} ]", "empty": f"[ ! -s {q} ]"}[word]


def bindings(foreach):
    """foreach = { a = [..], b = [..] } (every combination, a outermost) or [ {a=.., b=..}, .. ]."""
    if foreach is None:
        return [{}]
    if isinstance(foreach, list):
        return [{k: str(v) for k, v in b.items()} for b in foreach]
    keys = list(foreach)
    return [dict(zip(keys, map(str, combo))) for combo in itertools.product(*(foreach[k] for k in keys))]


# ---------------------------------------------------------------- provenance

def git_revision():
    def git(*args):
        return subprocess.run(["git", "--no-optional-locks", *args], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout
    try:
        rev = git("rev-parse", "HEAD").strip()
        # Uncommitted changes to tracked files, or untracked files that are not ignored; the
        # results folder is output, not input, and does not count.
        dirty = git("status", "--porcelain", "--", ".", f":(exclude){RESULTS}").strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("-dirty" if dirty else "")


def config_hash(run_dir, file="config.toml"):
    cfg = ROOT / run_dir / file
    return hashlib.sha256(cfg.read_bytes()).hexdigest() if cfg.is_file() else None


# ---------------------------------------------------------------- the driver

class Driver:
    def __init__(self, config, dry_run):
        self.config = config
        self.settings = config["settings"]
        self.datasets = config["datasets"]
        self.dry = dry_run
        self.revision = None
        self.top = None
        self.caller_threads = os.environ.get("RAYON_NUM_THREADS")
        self.only = {}  # --only NAME=V1,V2: the foreach values to run

    def out(self, line, depth=0):
        print("  " * depth + line, flush=True)

    def env_for(self, threads):
        env = dict(os.environ)
        if threads is None:
            env.pop("RAYON_NUM_THREADS", None)
            if self.caller_threads is not None:
                env["RAYON_NUM_THREADS"] = self.caller_threads
        else:
            env["RAYON_NUM_THREADS"] = str(threads)
        return env

    def base_env(self):
        return {"data": self.settings["data"]}

    def dataset_path(self, name):
        if name not in self.datasets:
            raise ConfigError(f"unknown dataset {name!r}")
        return expand(self.datasets[name]["path"], self.base_env())

    # -- preparation: build, then render the pca dataset and the experiment's own (boards, unaligned, COIL's import)

    def prepare(self, exp, build, depth, threads):
        if build:
            self.out("mkdir -p runs experiments/results", depth)
            self.out(shlex.join(self.settings["build"]), depth)
            if not self.dry:
                (ROOT / "runs").mkdir(exist_ok=True)
                (ROOT / RESULTS).mkdir(parents=True, exist_ok=True)
                subprocess.run(self.settings["build"], cwd=ROOT, check=True)
        names = ["pca"] + ([exp["dataset"]] if exp.get("dataset", "pca") != "pca" else [])
        for name in names:
            self.render(name, depth, threads)
        world = exp.get("dataset", "pca")
        return self.dataset_path(world if self.datasets[world].get("world", True) else "pca")

    def render(self, name, depth, threads=None):
        """Renders the dataset `name` unless its file is there."""
        ds = self.datasets[name]
        env = self.base_env() | {"path": self.dataset_path(name)}
        argv = [expand(a, env) for a in ds["render"]]
        line = f"[ -f {shlex.quote(env['path'])} ] || {shlex.join(argv)}"
        if "threads" in ds:  # COIL's import runs with RAYON_NUM_THREADS=1
            line = f"[ -f {shlex.quote(env['path'])} ] || RAYON_NUM_THREADS={ds['threads']} {shlex.join(argv)}"
        self.out(line, depth)
        if not self.dry and not (ROOT / env["path"]).is_file():
            subprocess.run(argv, cwd=ROOT, check=True, env=self.env_for(ds.get("threads", threads)))

    # -- steps

    def run_experiment(self, name, tasks=None, params=None, depth=0, build=True, threads=None):
        exps = self.config["experiments"]
        if name not in exps:
            raise ConfigError(f"no experiment {name!r} (see --list)")
        exp = exps[name]
        unknown = set(exp) - EXPERIMENT_KEYS
        if unknown:
            raise ConfigError(f"{name}: unknown keys {sorted(unknown)}")
        env = self.base_env()
        if "tasks" in exp:
            env["tasks"] = str(tasks if tasks is not None else exp["tasks"])
        elif tasks is not None:
            raise ConfigError(f"{name} has no task budget (evaluation only)")
        declared = {k: str(v) for k, v in exp.get("params", {}).items()}
        for k in (params or {}):
            if k not in declared:
                raise ConfigError(f"{name}: no parameter {k!r} (has {sorted(declared) or 'none'})")
        env |= declared | {k: str(v) for k, v in (params or {}).items()}
        for k, v in exp.get("vars", {}).items():
            if isinstance(v, dict):
                kind, ok = parse_condition(v["if"], env)
                if kind != "value":
                    raise ConfigError(f"{name}: vars.{k}: only value comparisons")
                v = v["then"] if ok else v.get("else", "")
            env[k] = expand(v, env)
        self.out(f"# {name}" + (f" (tasks {env['tasks']})" if "tasks" in env else "")
                 + "".join(f" {k}={env[k]}" for k in declared), depth)
        ctx = {"exp": exp, "name": name, "dataset": self.prepare(exp, build, depth, threads), "threads": threads}
        if "threads" in exp:
            self.set_threads(ctx, exp["threads"], depth)
        try:
            self.steps(exp.get("steps", []), env, ctx, depth)
        except Stop:
            pass

    def set_threads(self, ctx, value, depth):
        if value == "inherit":
            ctx["threads"] = None
            shown = self.caller_threads
            self.out("unset RAYON_NUM_THREADS" if shown is None else f"export RAYON_NUM_THREADS={shown}", depth)
        else:
            ctx["threads"] = int(value)
            self.out(f"export RAYON_NUM_THREADS={int(value)}", depth)

    def steps(self, steps, env, ctx, depth):
        for step in steps:
            unknown = set(step) - STEP_KEYS
            kinds = [k for k in STEP_KINDS if k in step]
            if unknown or len(kinds) > 1 or (not kinds and "threads" not in step):
                raise ConfigError(f"{ctx['name']}: bad step {step}")
            if "threads" in step:
                self.set_threads(ctx, step["threads"], depth)
            # --only NAME=...: a step repeated over other names only is skipped; one without a
            # foreach (a dataset, a shared file) runs.
            if self.only and step.get("foreach") and not set(self.only) & set(step["foreach"]):
                continue
            for b in bindings(step.get("foreach")):
                if any(k in b and b[k] not in vals for k, vals in self.only.items()):
                    continue
                self.step(step, kinds[0] if kinds else None, env | b, ctx, depth)

    def step(self, step, kind, env, ctx, depth):
        if kind is None:
            return
        test = None
        if "when" in step:
            cond = parse_condition(step["when"], env)
            if cond[0] == "value":
                if not cond[1]:
                    return
            elif self.dry:
                test = shell_test(*cond[1:])
            else:
                # A test of a committed run's file (runs/NAME/...) sees it restored.
                parts = Path(cond[2]).parts
                if len(parts) > 1 and parts[0] == "runs":
                    self.restore(parts[1], depth)
                if not file_test(*cond[1:]):
                    return
        if kind == "stop":
            self.out(f"{test} && exit 0" if test else "exit 0", depth)
            if test is None:
                raise Stop
            return
        if test:
            self.out(f"if {test}; then", depth)
            depth += 1
        getattr(self, "do_" + kind)(step, env, ctx, depth)
        if test:
            self.out("fi", depth - 1)

    def do_do(self, step, env, ctx, depth):
        self.steps(step["do"], env, ctx, depth)

    def do_include(self, step, env, ctx, depth):
        params = {k: expand(v, env) for k, v in step.get("params", {}).items()}
        # As a run of its own: its own preparation (cargo build, datasets), the
        # thread setting inherited, and whatever it sets undone afterwards.
        self.out(f"# include {step['include']}", depth)
        self.run_experiment(step["include"], None, params, depth + 1, threads=ctx["threads"])

    def do_command(self, step, env, ctx, depth):
        argv = [expand(a, env) for a in step["command"]]
        self.out(shlex.join(argv), depth)
        if not self.dry:
            subprocess.run(argv, cwd=ROOT, env=self.env_for(ctx["threads"]), check=True)

    # -- train (and refit: a run's policy head refitted alone)

    def train_argv(self, run, env, ctx):
        unknown = set(run) - RUN_KEYS
        if unknown:
            raise ConfigError(f"{ctx['name']}: run {run.get('run')}: unknown keys {sorted(unknown)}")
        name = expand(run["run"], env)
        tasks = arith(run.get("tasks", "tasks"), env)
        folder = f"runs/{name}"
        state = ROOT / folder / "state.json"
        binary = self.settings["train"]
        if state.is_file():
            found = re.findall(r'"tasks_done": *([0-9]*)', state.read_text())
            done = int(found[-1]) if found and found[-1] else 0
            if done > tasks:
                return None, f"{folder}: has trained {done} tasks, more than {tasks}; left as it is"
            if done == tasks and not (ROOT / folder / "latest.safetensors").is_file():
                return None, f"{folder}: trained ({done} tasks; restored from {CHECKPOINTS.name}/)"
            return [binary, "--resume", folder, "--tasks", str(tasks), "--quiet"], f"{folder}: resumes ({done} done)"
        if "dataset" in run:
            # A run's own dataset (a parameter, such as recipe_seeds' views) is rendered first.
            self.render(expand(run["dataset"], env), 1)
            dataset = self.dataset_path(expand(run["dataset"], env))
        else:
            dataset = ctx["dataset"]
        sets = []
        if "refit" in run:  # refit_policy_head
            base = expand(run["refit"], env)
            sets += ['optim.objective="policy-head"', f'optim.init_from="{base}"', "optim.policy=sample",
                     "loss.lookahead=1.0"]
        for s in run.get("set", []):
            if s.startswith("@"):
                lists = ctx["exp"].get("lists", {})
                if s[1:] not in lists:
                    raise ConfigError(f"{ctx['name']}: no list {s[1:]!r}")
                sets += [expand(x, env) for x in lists[s[1:]]]
            else:
                sets.append(expand(s, env))
        argv = [binary, "--quiet", "--out", folder, "--set", f"data.dataset={dataset}",
                "--set", f"data.split={expand(self.settings['split'], env)}", "--set", f"optim.tasks={tasks}"]
        for s in sets:
            argv += ["--set", s]
        return argv, f"{folder}: new"

    def do_train(self, step, env, ctx, depth):
        group = step["train"] if isinstance(step["train"], list) else [step["train"]]
        side_by_side = len(group) > 1
        procs = []
        for run in group:
            self.restore(expand(run["run"], env), depth)
            argv, note = self.train_argv(run, env, ctx)
            if argv is None:
                self.out(f"# {note}", depth)
                if not self.dry:
                    print(note, file=sys.stderr)
                continue
            self.out(shlex.join(argv) + (" &" if side_by_side else "") + f"  # {note}", depth)
            if not self.dry:
                procs.append((argv, subprocess.Popen(argv, cwd=ROOT, env=self.env_for(ctx["threads"]))))
        if side_by_side:
            self.out("wait", depth)
        failed = [shlex.join(a) for a, p in procs if p.wait() != 0]
        if failed:
            raise RuntimeError("training failed:\n  " + "\n  ".join(failed))

    def restore(self, name, depth):
        """A run absent from runs/ whose trained weights are committed (experiments/checkpoints/NAME:
        best.safetensors, config.toml, split.json, state.json, metrics.csv) is copied there, and so
        is not trained again."""
        kept = CHECKPOINTS / name
        if (ROOT / "runs" / name).exists() or not (kept / "best.safetensors").is_file():
            return
        self.copy_files(str(kept.relative_to(ROOT)), f"runs/{name}", sorted(f.name for f in kept.iterdir()), depth)

    # -- last_checkpoint, snapshot_run

    def copy_files(self, src, dst, files, depth):
        self.out(f"mkdir -p {dst}", depth)
        if not self.dry:
            (ROOT / dst).mkdir(parents=True, exist_ok=True)
        for f in files:
            self.out(f"[ -f {src}/{f} ] && cp {src}/{f} {dst}/", depth)
            if not self.dry and (ROOT / src / f).is_file():
                shutil.copy(ROOT / src / f, ROOT / dst / f)

    def do_last_checkpoint(self, step, env, ctx, depth):
        name = expand(step["last_checkpoint"], env)
        src, dst = f"runs/{name}", f"runs/{name}-last"
        self.copy_files(src, dst, ["config.toml", "split.json", "instances.json"], depth)
        self.out(f"cp {src}/latest.safetensors {dst}/best.safetensors", depth)
        if not self.dry:
            shutil.copy(ROOT / src / "latest.safetensors", ROOT / dst / "best.safetensors")

    def do_snapshot(self, step, env, ctx, depth):
        s = step["snapshot"]
        self.copy_files(f"runs/{expand(s['run'], env)}", f"runs/{expand(s['tag'], env)}",
                        ["config.toml", "split.json", "instances.json", "best.safetensors",
                         "latest.safetensors"], depth)

    # -- evaluate_as

    @staticmethod
    def entries(step, kind, keys, ctx):
        """The entry or list of entries of a `kind` step, each checked for unknown keys."""
        items = step[kind] if isinstance(step[kind], list) else [step[kind]]
        for e in items:
            unknown = set(e) - keys
            if unknown:
                raise ConfigError(f"{ctx['name']}: {kind} {e}: unknown keys {sorted(unknown)}")
        return items

    def do_eval(self, step, env, ctx, depth):
        for e in self.entries(step, "eval", EVAL_KEYS, ctx):
            run = expand(e["run"], env)
            label = expand(e.get("label", e["run"]), env)
            out = f"{RESULTS}/{label}.json"
            tests = []
            if "when" in e:
                cond = parse_condition(e["when"], env)
                if cond[0] == "value":
                    if not cond[1]:
                        continue
                else:
                    tests.append(cond[1:])
            keep = e.get("keep_existing", False)
            if keep:
                tests.append(("empty" if keep == "nonempty" else "missing", out))
            self.restore(run, depth)
            argv = [self.settings["train"], "eval", "--checkpoint", f"runs/{run}",
                    "--tasks", str(self.settings["eval_tasks"]), "--seed", str(self.settings["eval_seed"]),
                    "--json"] + [expand(f, env) for f in e.get("flags", [])]
            guard = "".join(f"{shell_test(*t)} && " for t in tests)
            self.out(f"{guard}{shlex.join(argv)} > {out}  # stamped, via .partial", depth)
            if self.dry or not all(file_test(*t) for t in tests):
                continue
            self.evaluate(argv, run, out, ctx)

    # -- model folders and the runtime's evaluation

    def do_export(self, step, env, ctx, depth):
        [e] = self.entries(step, "export", EXPORT_KEYS, ctx)
        model = f"runs/{expand(e['model'], env)}"
        self.restore(expand(e["run"], env), depth)
        if "centre_on" in e:  # the views, rendered first: the export's verification reads the run's views too
            self.render(expand(e["centre_on"], env), depth)
        argv = [self.settings["export"], "--checkpoint", f"runs/{expand(e['run'], env)}", "--out", model]
        argv += [expand(f, env) for f in e.get("flags", [])]
        self.out(f"[ -f {model}/manifest.json ] || {shlex.join(argv)}", depth)
        if not self.dry and not (ROOT / model / "manifest.json").is_file():
            subprocess.run(argv, cwd=ROOT, env=self.env_for(ctx["threads"]), check=True)
        if "centred" not in e:
            return
        # A copy of the folder given a centred head (metaview-export --centre on the canonical
        # split's meta-training tasks of the dataset `centre_on`, rendered first if missing);
        # centring a centred folder changes nothing.
        if "centre_on" not in e:
            raise ConfigError(f"{ctx['name']}: export {e}: `centred` needs `centre_on` (the dataset to centre on)")
        views = expand(e["centre_on"], env)
        centred = f"runs/{expand(e['centred'], env)}"
        copy = ["cp", "-rT", model, centred]
        self.out(f"[ -f {centred}/manifest.json ] || {shlex.join(copy)}", depth)
        if not self.dry and not (ROOT / centred / "manifest.json").is_file():
            subprocess.run(copy, cwd=ROOT, check=True)
        centre = [self.settings["export"], "--centre", centred, "--dataset", self.dataset_path(views),
                  "--split", expand("{data}/infomr-split.json", env)]
        self.out(shlex.join(centre), depth)
        if not self.dry:
            subprocess.run(centre, cwd=ROOT, env=self.env_for(ctx["threads"]), check=True)

    def do_runtime_eval(self, step, env, ctx, depth):
        for e in self.entries(step, "runtime_eval", RUNTIME_EVAL_KEYS, ctx):
            model = expand(e["model"], env)
            model = model if "/" in model else f"runs/{model}"  # a run's export, or a path such as models/default
            out = f"{RESULTS}/{expand(e['label'], env)}.json"
            # The views of the model's size: the pca renders unless the entry names another dataset
            # (rendered first if missing).
            name = expand(e.get("dataset", "pca"), env)
            self.render(name, depth)
            dataset = self.dataset_path(name)
            argv = [self.settings["runtime"], "eval", "--model", model, "--dataset", dataset,
                    "--split", expand(self.settings["split"], env), "--tasks", str(self.settings["eval_tasks"]),
                    "--seed", str(self.settings["eval_seed"]), "--json"] + [expand(f, env) for f in e.get("flags", [])]
            self.out(f"{shlex.join(argv)} > {out}  # stamped (manifest hash), via .partial", depth)
            if not self.dry:
                self.evaluate(argv, None, out, ctx, hash_of=(model, "manifest.json"))

    def evaluate(self, argv, run, out, ctx, hash_of=None):
        if self.revision is None:
            self.revision = git_revision()
        partial = ROOT / (out + ".partial")
        proc = subprocess.run(argv, cwd=ROOT, env=self.env_for(ctx["threads"]), stdout=subprocess.PIPE)
        if proc.returncode != 0:
            partial.write_bytes(proc.stdout)
            raise RuntimeError(f"evaluation failed ({proc.returncode}): {shlex.join(argv)}")
        result = json.loads(proc.stdout)
        if not isinstance(result, dict):
            partial.write_bytes(proc.stdout)
            raise RuntimeError(f"evaluation printed no JSON object: {shlex.join(argv)}")
        digest = config_hash(*hash_of) if hash_of else config_hash(f"runs/{run}")
        result["provenance"] = {"git_revision": self.revision, "config_hash": digest,
                                "experiment": self.top, "command": argv}
        text = json.dumps(result, separators=(",", ":")) + "\n"
        partial.write_text(text)
        os.replace(partial, ROOT / out)
        sys.stdout.write(text)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", nargs="?")
    ap.add_argument("--tasks", type=int, help="the task budget (default: the experiment's `tasks`)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="an experiment parameter (`--list` shows them)")
    ap.add_argument("--only", action="append", default=[], metavar="NAME=V1,V2",
                    help="run only the foreach repetitions whose NAME is one of these values, and skip the "
                         "steps repeated over other names (one core per driver: `--only seed=0` beside "
                         "`--only seed=1,2`)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    ap.add_argument("--list", action="store_true", help="list the experiments")
    ap.add_argument("--trained", metavar="RUN_FOLDER",
                    help="exit 0 when the run folder has finished its training (the `trained` condition), else 1")
    ap.add_argument("--config", default=str(RUNS_TOML), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.trained:
        sys.exit(0 if run_trained(ROOT / args.trained) else 1)
    with open(args.config, "rb") as f:
        config = tomllib.load(f)
    if args.list:
        for name, exp in config["experiments"].items():
            desc = " ".join(exp.get("description", "").split())
            first = desc.split(". ")[0].rstrip(".")
            first = first if len(first) <= 90 else first[:89].rstrip() + "…"
            params = "".join(f" --param {k}={v!r}" for k, v in exp.get("params", {}).items())
            print(f"{name:28} {str(exp.get('tasks', '-')):>6} {exp.get('dataset', 'pca'):9} {first}"
                  + (f" [{params.strip()}]" if params else ""))
        return 0
    if not args.experiment:
        ap.error("name an experiment, or --list")
    params = {}
    for p in args.param:
        k, sep, v = p.partition("=")
        if not sep:
            ap.error(f"--param {p!r}: want NAME=VALUE")
        params[k] = v
    driver = Driver(config, args.dry_run)
    for o in args.only:
        k, sep, v = o.partition("=")
        if not sep or not v:
            ap.error(f"--only {o!r}: want NAME=VALUE[,VALUE...]")
        driver.only[k] = set(v.split(","))
    driver.top = args.experiment
    os.chdir(ROOT)
    try:
        if not args.dry_run:
            driver.revision = git_revision()
        driver.run_experiment(args.experiment, args.tasks, params)
    except ConfigError as e:
        print(f"driver.py: {e}", file=sys.stderr)
        return 2
    except (RuntimeError, subprocess.CalledProcessError) as e:
        print(f"driver.py: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
