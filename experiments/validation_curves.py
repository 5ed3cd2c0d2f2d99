#!/usr/bin/env python3
"""How far a run's validation accuracy swings from checkpoint to checkpoint, from its metrics.csv.

    python3 experiments/validation_curves.py seeds-a-32px-32f-seed0 seeds-b-32px-64f-seed1
    python3 experiments/validation_curves.py --all          # every committed run
    python3 experiments/validation_curves.py --pair seeds-a-32px-32f-seed0 seeds-a-32px-32f-avg1k-seed0

A run is read from runs/NAME/metrics.csv, else from experiments/checkpoints/NAME/metrics.csv. For
each: the validation accuracy (%) at every checkpoint, the largest and where, the mean and the
sample standard deviation over the checkpoints, the mean absolute change between consecutive
checkpoints, and the mean 95 % interval of one validation (task noise alone). With --pair: two
runs side by side, checkpoint by checkpoint, and whether their training columns (loss, train
accuracy) agree, as they do when the second run is the first with weight averaging (the average
does not change the live weights' path).
"""
import csv
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHECKPOINTS = ROOT / "experiments" / "checkpoints"


def fail(message):
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def curve(name):
    """(tasks, validation %, interval %, training columns) per checkpoint of run NAME."""
    for folder in (ROOT / "runs" / name, CHECKPOINTS / name):
        path = folder / "metrics.csv"
        if path.is_file():
            break
    else:
        fail(f"{name}: no metrics.csv in runs/{name}/ or experiments/checkpoints/{name}/")
    try:
        rows = list(csv.DictReader(path.open()))
        return [(int(r["tasks"]), 100 * float(r["val_accuracy"]), 100 * float(r["val_ci95"]),
                 (r["loss"], r["train_accuracy"])) for r in rows]
    except (ValueError, KeyError, TypeError) as err:
        fail(f"{path}: not a run's metrics.csv ({err!r})")


def stats(points):
    vals = [v for _, v, _, _ in points]
    best = max(range(len(vals)), key=vals.__getitem__)
    steps = [abs(b - a) for a, b in zip(vals, vals[1:])]
    return {
        "max": f"{vals[best]:.2f} at {points[best][0]}",
        "mean": f"{statistics.mean(vals):.2f}",
        "sd": f"{statistics.stdev(vals):.2f}" if len(vals) > 1 else "—",
        "step": f"{statistics.mean(steps):.2f}" if steps else "—",
        "ci": f"{statistics.mean(c for _, _, c, _ in points):.2f}",
    }


def table(names):
    print("| run | validation at each checkpoint (%) | largest | mean | sd | mean change between checkpoints | mean 95 % interval |")
    print("|---|---|---|---|---|---|---|")
    for name in names:
        points = curve(name)
        if not points:
            fail(f"{name}: metrics.csv has no checkpoint")
        s = stats(points)
        vals = ", ".join(f"{v:.1f}" for _, v, _, _ in points)
        print(f"| {name} | {vals} | {s['max']} | {s['mean']} | {s['sd']} | {s['step']} | {s['ci']} |")


def pair(a, b):
    pa, pb = curve(a), curve(b)
    print(f"| tasks | {a} | {b} | second minus first | training columns |")
    print("|---|---|---|---|---|")
    for (ta, va, _, ra), (tb, vb, _, rb) in zip(pa, pb):
        if ta != tb:
            fail(f"{a} and {b}: checkpoints at {ta} and {tb} tasks")
        print(f"| {ta} | {va:.2f} | {vb:.2f} | {vb - va:+.2f} | {'same' if ra == rb else 'differ'} |")
    table([a, b])


def main(args):
    if args[:1] == ["--pair"]:
        if len(args) != 3:
            fail("--pair takes two runs")
        return pair(args[1], args[2])
    if args == ["--all"]:
        args = sorted(p.parent.name for p in CHECKPOINTS.glob("*/metrics.csv"))
    if not args or any(a.startswith("-") for a in args):
        fail("usage: validation_curves.py RUN... | --all | --pair RUN RUN")
    table(args)


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except BrokenPipeError:  # a reader that stopped early (`| head`)
        sys.stderr.close()
        sys.exit(0)
