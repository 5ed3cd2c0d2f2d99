#!/usr/bin/env python3
"""The capacity screen's device-cost columns, measured side by side (the recognizer issue, item 2).

    python3 bench/screen_rows.py [--rounds 3] [--no-times] ROW [ROW ...]   # row A first

ROW is RUN or RUN=MODEL. RUN names a screen run (screen-a-32px-32f, ...): its meta-validation
result is experiments/results/RUN-meta-val.json (capacity_screen), and its config.toml and
metrics.csv are read from runs/RUN, or from experiments/checkpoints/RUN where runs/ lost it.
MODEL is the export whose device cost is measured, by default runs/RUN-model (metaview-export
--checkpoint runs/RUN --out runs/RUN-model). A glimpse's cost does not depend on the weights, so
any verified export of the row's architecture stands in for a run whose weights are lost
(models/default for row A, an architecture_probes export); the row's record names the one used.
For each row it reports:
- meta-validation accuracy (1,000 tasks, 95 % interval) and the training rate (tasks / s, from
  the run's metrics.csv: its last row's tasks over its seconds; none where metrics.csv is lost);
- instructions per native glimpse: valgrind's callgrind, (110 glimpses - 10 glimpses) / 100;
- the native glimpse time: `metaview-runtime bench --json --model M`, run alternately with the first
  ROW's model in each round, the median over rounds of each row's median and of its ratio to the
  first row (skipped with --no-times, for a machine that is busy: instruction counts do not
  depend on the load);
- arena bytes and f32 weights bytes (the model's manifest).
It prints a Markdown table and merges the rows, each with its date, machine and git revision, into
experiments/results/screen-rows.json (a row measured again replaces its record; times left out
with --no-times keep the record's earlier ones; the file's provenance stamp is its latest
invocation's, each row's is under `measured`), then draws the front from every row of that file
(validation accuracy against instructions per glimpse) as docs/images/capacity-front.svg.
Standard library only; needs valgrind and target/release/metaview-runtime. Not part of CI.
"""
import argparse
import datetime
import json
import re
import statistics
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RUNTIME = ROOT / "target/release/metaview-runtime"
OUT = ROOT / "runs/screen-rows"
RECORD = ROOT / "experiments/results/screen-rows.json"


def bench(model):
    out = subprocess.run([RUNTIME, "bench", "--json", "--repeat", "400", "--model", model],
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out)["native_glimpse_us"]


def instructions(model, name):
    counts = {}
    for n in (10, 110):
        cg = OUT / f"callgrind-{name}-{n}.out"
        subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={cg}", RUNTIME, "bench",
                        "--model", model, "--engine", "native", "--glimpses-only", str(n)],
                       check=True, capture_output=True)
        totals = re.search(r"^totals: *([0-9]+)", cg.read_text(), re.M) or re.search(r"^summary: *([0-9]+)",
                                                                                   cg.read_text(), re.M)
        counts[n] = int(totals.group(1))
    return (counts[110] - counts[10]) / 100


def run_file(run, name):
    """A file of the run folder, from runs/ or, where runs/ lost it, its committed copy."""
    for folder in (ROOT / "runs" / run, ROOT / "experiments/checkpoints" / run):
        if (folder / name).is_file():
            return folder / name
    return None


def machine():
    cpu = re.search(r"^model name\s*: *(.*)$", Path("/proc/cpuinfo").read_text(), re.M)
    return cpu.group(1).strip() if cpu else "unknown"


def git_revision():
    rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                           capture_output=True, text=True).stdout.strip()
    return rev + ("-dirty" if dirty else "")


def read_json(path, *keys):
    """The JSON value at `path` (then its `keys`, in turn), or one `error:` line naming the file and exit 2."""
    try:
        value = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        print(f"error: {path}: {e}", file=sys.stderr)
        sys.exit(2)
    return pick(value, path, *keys)


def pick(value, path, *keys):
    """`value[k0][k1]...` of the file at `path`, or one `error:` line naming the missing field and exit 2."""
    try:
        for key in keys:
            value = value[key]
        return value
    except (KeyError, TypeError, IndexError):
        print(f"error: {path}: no {'/'.join(map(str, keys))}", file=sys.stderr)
        sys.exit(2)


def row_facts(run, model):
    manifest_path = model / "manifest.json"
    manifest = read_json(manifest_path)
    result = ROOT / "experiments/results" / f"{run}-meta-val.json"
    evaluation = read_json(result, "evaluation") if result.is_file() else None
    facts = {
        "run": run,
        "cost_model": str(model.relative_to(ROOT)) if model.is_relative_to(ROOT) else str(model),
        "side": pick(manifest, manifest_path, "image", "size"),
        "meta_val": 100 * evaluation["accuracy"] if evaluation else None,
        "meta_val_ci95": 100 * evaluation["ci95"] if evaluation else None,
        "training": None,
        "tasks_per_s": None,
        "arena_bytes": pick(manifest, manifest_path, "native", "arena_bytes"),
        "weights_bytes": pick(manifest, manifest_path, "native", "weights_bytes"),
    }
    config, metrics = run_file(run, "config.toml"), run_file(run, "metrics.csv")
    if config is None or metrics is None:
        return facts
    config = tomllib.loads(config.read_text())
    facts["filters"] = config["model"].get("filters", 32)
    facts["blocks"] = config["model"].get("blocks", 4)
    rows = metrics.read_text().split("\n")
    last = [r for r in rows[1:] if r.strip()][-1].split(",")
    # `seconds` counts from the start of the process that trained the row: a resumed run starts
    # again from 0, so the training time is summed over the segments.
    seconds, before = 0.0, 0.0
    for r in rows[1:]:
        if r.strip():
            t = float(r.split(",")[1])
            seconds += t - before if t > before else t
            before = t
    # A run still training has no result yet: its best checkpoint's validation so far is shown.
    header = rows[0].split(",")
    best = max(([int(r.split(",")[0]), float(r.split(",")[header.index("val_accuracy")])]
                for r in rows[1:] if r.strip()), key=lambda t: t[1])
    if evaluation is None:
        facts["training"] = {"tasks_done": int(last[0]), "best_val": 100 * best[1], "best_at": best[0]}
    facts["tasks_per_s"] = int(last[0]) / seconds
    return facts


def front(rows, path):
    W, H, M = 520, 380, 60
    rows = [r for r in rows if r["meta_val"] is not None]
    xs = [r["instructions"] / 1e6 for r in rows]
    ys = [r["meta_val"] for r in rows]
    x_hi = max(xs) * 1.15
    y_lo, y_hi = min(ys) - 2, max(ys) + 2

    def xy(x, y):
        return M + x / x_hi * (W - 2 * M), H - M - (y - y_lo) / (y_hi - y_lo) * (H - 2 * M)

    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
           f'<rect width="{W}" height="{H}" fill="white"/>',
           f'<rect x="{M}" y="{M}" width="{W - 2 * M}" height="{H - 2 * M}" fill="none" stroke="black"/>']
    for i in range(5):
        x = x_hi * i / 4
        gx, _ = xy(x, y_lo)
        svg.append(f'<text x="{gx:.1f}" y="{H - M + 16}" text-anchor="middle">{x:.1f}</text>')
        y = y_lo + (y_hi - y_lo) * i / 4
        _, gy = xy(0, y)
        svg.append(f'<text x="{M - 6}" y="{gy + 4:.1f}" text-anchor="end">{y:.0f}</text>')
    svg.append(f'<text x="{W / 2}" y="{H - 16}" text-anchor="middle">instructions per native glimpse (millions, callgrind)</text>')
    svg.append(f'<text x="16" y="{H / 2}" text-anchor="middle" transform="rotate(-90 16 {H / 2})">'
               'meta-validation accuracy, 5-way 1-shot (%)</text>')
    svg.append(f'<text x="{W / 2}" y="24" text-anchor="middle" font-size="14">Capacity screen: accuracy against device cost</text>')
    for r, x, y in zip(rows, xs, ys):
        px, py = xy(x, y)
        _, lo = xy(x, y - r["meta_val_ci95"])
        _, hi = xy(x, y + r["meta_val_ci95"])
        svg.append(f'<line x1="{px:.1f}" y1="{lo:.1f}" x2="{px:.1f}" y2="{hi:.1f}" stroke="#1f77b4"/>')
        svg.append(f'<circle cx="{px:.1f}" cy="{py:.1f}" r="4" fill="#1f77b4"/>')
        svg.append(f'<text x="{px + 8:.1f}" y="{py - 6:.1f}">{r["label"]}</text>')
    svg.append("</svg>")
    path.write_text("\n".join(svg) + "\n")


def parse_row(arg):
    run, _, model = arg.partition("=")
    model = Path(model) if model else ROOT / "runs" / f"{run}-model"
    model = model if model.is_absolute() else ROOT / model
    if not (model / "manifest.json").is_file():
        print(f"error: {model}: no manifest.json (export the run, or name a stand-in export as RUN=MODEL)",
              file=sys.stderr)
        sys.exit(2)
    return run, model


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-times", action="store_true", help="instruction counts only (a busy machine)")
    ap.add_argument("rows", nargs="+", metavar="ROW", help="RUN or RUN=MODEL (row A first)")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    parsed = [parse_row(a) for a in args.rows]
    rows = [row_facts(run, model) for run, model in parsed]
    models = {run: str(model) for run, model in parsed}
    command = ["python3", "bench/screen_rows.py"] + sys.argv[1:]
    stamp = {"date": datetime.date.today().isoformat(), "machine": machine(), "git_revision": git_revision(),
             "command": command}
    for r in rows:
        r["label"] = r["run"].split("-")[1].upper()
        r["instructions"] = instructions(models[r["run"]], r["run"])
        r["measured"] = dict(stamp)
    if not args.no_times:
        base = models[rows[0]["run"]]
        times = {r["run"]: [] for r in rows}
        ratios = {r["run"]: [] for r in rows}
        for _ in range(args.rounds):
            for r in rows:
                a, m = bench(base), bench(models[r["run"]])
                times[r["run"]].append(m)
                ratios[r["run"]].append(m / a)
        for r in rows:
            r["glimpse_us"] = statistics.median(times[r["run"]])
            r["glimpse_us_range"] = [min(times[r["run"]]), max(times[r["run"]])]
            r["over_first"] = statistics.median(ratios[r["run"]])
            r["times_measured"] = dict(stamp)
    record = {r["run"]: r for r in read_json(RECORD, "rows")} if RECORD.is_file() else {}
    for r in rows:
        if args.no_times and r["run"] in record:
            for key in ("glimpse_us", "glimpse_us_range", "over_first", "times_measured"):
                if key in record[r["run"]]:
                    r[key] = record[r["run"]][key]
        record[r["run"]] = r
    merged = sorted(record.values(), key=lambda r: r["label"])
    partial = RECORD.with_suffix(".json.partial")
    # The file's provenance is its latest invocation's; each row keeps its own in `measured`.
    provenance = {"git_revision": stamp["git_revision"], "config_hash": None, "experiment": "screen_rows",
                  "command": command}
    partial.write_text(json.dumps({"provenance": provenance, "rows": merged}, indent=1) + "\n")
    partial.replace(RECORD)
    front(merged, ROOT / "docs/images/capacity-front.svg")
    print("| row | side | filters | blocks | meta-val (1,000 tasks) | training tasks/s | instructions / glimpse "
          "| glimpse (us) | / row A | arena | f32 weights |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in merged:
        t = r["training"]
        accuracy = ("—" if r["meta_val"] is None and t is None else
                    f"{r['meta_val']:.2f} ± {r['meta_val_ci95']:.2f} %" if t is None else
                    f"training ({t['tasks_done']:,} tasks; best so far {t['best_val']:.1f} % at {t['best_at']:,})")
        rate = "—" if r["tasks_per_s"] is None else f"{r['tasks_per_s']:.2f}"
        time = ("— | —" if "glimpse_us" not in r else
                f"{r['glimpse_us']:.0f} ({r['glimpse_us_range'][0]:.0f}-{r['glimpse_us_range'][1]:.0f}) | {r['over_first']:.2f}")
        print(f"| {r['label']} | {r['side']} | {r.get('filters', '—')} | {r.get('blocks', '—')} | {accuracy} | "
              f"{rate} | {r['instructions'] / 1e6:.2f} M | {time} | "
              f"{r['arena_bytes'] // 1024} KiB | {r['weights_bytes'] / 1e6:.2f} MB |")


if __name__ == "__main__":
    main()
