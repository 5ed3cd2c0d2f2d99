#!/usr/bin/env python3
"""The capacity screen's device-cost columns, measured side by side (the recognizer issue, item 2).

    python3 bench/screen_rows.py [--rounds 3] RUN [RUN ...]     # RUN: screen-a-32px-32f, ... (row A first)

Each RUN is a trainer run folder under runs/ whose export is runs/RUN-model (metaview-export
--checkpoint runs/RUN --out runs/RUN-model) and whose meta-validation result is
experiments/results/RUN-meta-val.json (capacity_screen). For each row it reports:
- meta-validation accuracy (1,000 tasks, 95 % interval) and the training rate (tasks / s, from
  the run's metrics.csv: its last row's tasks over its seconds);
- instructions per native glimpse: valgrind's callgrind, (110 glimpses - 10 glimpses) / 100;
- the native glimpse time: `metaview-runtime bench --json --model M`, run alternately with the first
  RUN's model in each round, the median over rounds of each row's median and of its ratio to the first row;
- arena bytes and f32 weights bytes (the model's manifest).
It prints a Markdown table, writes the raw figures to runs/screen-rows/rows.json and draws the
front (validation accuracy against instructions per glimpse) as docs/images/capacity-front.svg.
Standard library only; needs valgrind and target/release/metaview-runtime. Not part of CI.
"""
import argparse
import json
import re
import statistics
import subprocess
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RUNTIME = ROOT / "target/release/metaview-runtime"
OUT = ROOT / "runs/screen-rows"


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


def row_facts(run):
    folder, model = ROOT / "runs" / run, ROOT / "runs" / f"{run}-model"
    config = tomllib.loads((folder / "config.toml").read_text())
    manifest = json.loads((model / "manifest.json").read_text())
    rows = (folder / "metrics.csv").read_text().split("\n")
    last = [r for r in rows[1:] if r.strip()][-1].split(",")
    # `seconds` counts from the start of the process that trained the row: a resumed run starts
    # again from 0, so the training time is summed over the segments.
    seconds, before = 0.0, 0.0
    for r in rows[1:]:
        if r.strip():
            t = float(r.split(",")[1])
            seconds += t - before if t > before else t
            before = t
    result = ROOT / "experiments/results" / f"{run}-meta-val.json"
    evaluation = json.loads(result.read_text())["evaluation"] if result.is_file() else None
    # A run still training has no result yet: its best checkpoint's validation so far is shown.
    header = rows[0].split(",")
    best = max(([int(r.split(",")[0]), float(r.split(",")[header.index("val_accuracy")])]
                for r in rows[1:] if r.strip()), key=lambda t: t[1])
    return {
        "run": run,
        "side": manifest["image"]["size"],
        "filters": config["model"].get("filters", 32),
        "blocks": config["model"].get("blocks", 4),
        "meta_val": 100 * evaluation["accuracy"] if evaluation else None,
        "meta_val_ci95": 100 * evaluation["ci95"] if evaluation else None,
        "training": None if evaluation else {"tasks_done": int(last[0]), "best_val": 100 * best[1], "best_at": best[0]},
        "tasks_per_s": int(last[0]) / seconds,
        "arena_bytes": manifest["native"]["arena_bytes"],
        "weights_bytes": manifest["native"]["weights_bytes"],
    }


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


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("runs", nargs="+")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    rows = [row_facts(r) for r in args.runs]
    for r in rows:
        r["label"] = r["run"].split("-")[1].upper()
    base = str(ROOT / "runs" / f"{args.runs[0]}-model")
    times = {r["run"]: [] for r in rows}
    ratios = {r["run"]: [] for r in rows}
    for _ in range(args.rounds):
        for r in rows:
            model = str(ROOT / "runs" / f"{r['run']}-model")
            a, m = bench(base), bench(model)
            times[r["run"]].append(m)
            ratios[r["run"]].append(m / a)
    for r in rows:
        r["glimpse_us"] = statistics.median(times[r["run"]])
        r["glimpse_us_range"] = [min(times[r["run"]]), max(times[r["run"]])]
        r["over_first"] = statistics.median(ratios[r["run"]])
        r["instructions"] = instructions(str(ROOT / "runs" / f"{r['run']}-model"), r["run"])
    (OUT / "rows.json").write_text(json.dumps(rows, indent=1) + "\n")
    front(rows, ROOT / "docs/images/capacity-front.svg")
    print("| row | side | filters | blocks | meta-val (1,000 tasks) | training tasks/s | instructions / glimpse "
          "| glimpse (us) | / row A | arena | f32 weights |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        t = r["training"]
        accuracy = (f"{r['meta_val']:.2f} ± {r['meta_val_ci95']:.2f} %" if t is None else
                    f"training ({t['tasks_done']:,} tasks; best so far {t['best_val']:.1f} % at {t['best_at']:,})")
        print(f"| {r['label']} | {r['side']} | {r['filters']} | {r['blocks']} | {accuracy} | "
              f"{r['tasks_per_s']:.2f} | {r['instructions'] / 1e6:.2f} M | "
              f"{r['glimpse_us']:.0f} ({r['glimpse_us_range'][0]:.0f}-{r['glimpse_us_range'][1]:.0f}) | "
              f"{r['over_first']:.2f} | {r['arena_bytes'] // 1024} KiB | {r['weights_bytes'] / 1e6:.2f} MB |")


if __name__ == "__main__":
    main()
