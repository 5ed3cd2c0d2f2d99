#!/usr/bin/env python3
"""The seeds-and-splits table of screen rows (the recognizer issue, item 1), from the driver's results.

    python3 experiments/seed_table.py b-32px-64f c-48px-32f a-32px-32f
    python3 experiments/seed_table.py --test c-48px-32f b-32px-64f a-32px-32f

For each row: meta-validation accuracy (1,000 tasks, 95 % interval) of seed 0 (recipe_seeds'
seeds-ROW-seed0 where it exists, else the row's capacity_screen run, of the same config), seeds 1
and 2 (recipe_seeds), the mean and sample standard deviation over the seeds, the
seeded class splits 1 and 2 (seed 0), and the mean over the canonical split and the two others.
A result not there yet is a dash, and a mean over fewer than all of its runs says how many it has.
Rows are chosen on these means (meta-validation), never on meta-test. With --test: the finalists'
meta-test accuracy (finalists_test) of each canonical-split seed beside its meta-validation, and
the means over seeds of both. With --series: for each result label pattern with {seed} in it (say
manyshot-c-48px-32f-seed{seed}-meta-test), its seeds 0, 1 and 2 and their mean and spread.

    python3 experiments/seed_table.py --series 'manyshot-c-48px-32f-seed{seed}-meta-val'
"""
import json
import statistics
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def fail(message):
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def accuracy(label):
    path = RESULTS / f"{label}.json"
    if not path.is_file():
        return None
    try:
        result = json.loads(path.read_text())
        e = result.get("evaluation", result)  # the trainer's results nest it; the runtime's do not
        return 100 * e["accuracy"], 100 * e["ci95"]
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        fail(f"{path}: not a driver result with an accuracy and its interval ({err!r})")


def cell(r):
    return "—" if r is None else f"{r[0]:.2f} ± {r[1]:.2f}"


def summary(values, of):
    got = [v[0] for v in values if v is not None]
    if not got:
        return "—"
    spread = f" ± {statistics.stdev(got):.2f}" if len(got) > 1 else ""
    return f"{statistics.mean(got):.2f}{spread}" + ("" if len(got) == of else f" ({len(got)} of {of})")


def main(rows):
    print("| row | seed 0 | seed 1 | seed 2 | seeds: mean ± sd | split 1 | split 2 | splits: mean ± sd |")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        seed0 = accuracy(f"seeds-{row}-seed0-meta-val") or accuracy(f"screen-{row}-meta-val")
        seeds = [seed0] + [accuracy(f"seeds-{row}-seed{s}-meta-val") for s in (1, 2)]
        splits = [seeds[0]] + [accuracy(f"seeds-{row}-split{s}-meta-val") for s in (1, 2)]
        print(f"| {row} | " + " | ".join(cell(r) for r in seeds) + f" | {summary(seeds, 3)} | "
              + " | ".join(cell(r) for r in splits[1:]) + f" | {summary(splits, 3)} |")


def test_table(rows):
    print("| row | seed 0 | seed 1 | seed 2 | meta-test: mean ± sd | meta-validation of the same seeds: mean ± sd |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        tests = [accuracy(f"seeds-{row}-seed{s}-meta-test") for s in (0, 1, 2)]
        vals = [accuracy(f"seeds-{row}-seed{s}-meta-val") for s in (0, 1, 2)]
        vals = [v if t is not None else None for v, t in zip(vals, tests)]
        print(f"| {row} | " + " | ".join(cell(r) for r in tests) + f" | {summary(tests, 3)} | {summary(vals, 3)} |")


def series_table(patterns):
    for pattern in patterns:
        if "{seed}" not in pattern:
            fail(f"--series {pattern}: the pattern has no {{seed}}")
    table = [(p, [accuracy(p.replace("{seed}", str(s))) for s in (0, 1, 2)]) for p in patterns]
    print("| results | seed 0 | seed 1 | seed 2 | mean ± sd |")
    print("|---|---|---|---|---|")
    for pattern, runs in table:
        print(f"| {pattern} | " + " | ".join(cell(r) for r in runs) + f" | {summary(runs, 3)} |")


if __name__ == "__main__":
    args = sys.argv[1:]
    if args[:1] == ["--series"]:
        series_table(args[1:] or fail("usage: seed_table.py --series PATTERN..."))
        sys.exit(0)
    test = "--test" in args
    rows = [a for a in args if a != "--test"]
    if not rows:
        fail("usage: seed_table.py [--test] ROW... (the screen run's name after \"screen-\", say b-32px-64f), "
             "or seed_table.py --series PATTERN...")
    (test_table if test else main)(rows)
