#!/usr/bin/env python3
"""Draws ROC curves written by `metaview-runtime eval --open-set K --roc FILE` as one SVG.

Usage: experiments/plot_roc.py OUT.svg LABEL=FILE.csv [LABEL=FILE.csv ...]
Standard library only; not part of CI.
"""
import csv
import sys

W, H, M = 420, 420, 50  # size and margin, pixels
COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]


def points(path, keep=400):
    with open(path) as f:
        rows = [(float(r["false_accept_rate"]), float(r["known_accepted"])) for r in csv.DictReader(f)]
    step = max(1, len(rows) // keep)
    return rows[::step] + [rows[-1]]


def xy(far, acc):
    return M + far * (W - 2 * M), H - M - acc * (H - 2 * M)


def main():
    out, curves = sys.argv[1], [a.split("=", 1) for a in sys.argv[2:]]
    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
           f'<rect width="{W}" height="{H}" fill="white"/>',
           f'<rect x="{M}" y="{M}" width="{W - 2 * M}" height="{H - 2 * M}" fill="none" stroke="black"/>']
    x0, y0 = xy(0, 0)
    x1, y1 = xy(1, 1)
    svg.append(f'<line x1="{x0}" y1="{y0}" x2="{x1}" y2="{y1}" stroke="#999" stroke-dasharray="4 4"/>')
    for t in (0.25, 0.5, 0.75):
        gx, _ = xy(t, 0)
        _, gy = xy(0, t)
        svg.append(f'<text x="{gx}" y="{H - M + 16}" text-anchor="middle">{t}</text>')
        svg.append(f'<text x="{M - 6}" y="{gy + 4}" text-anchor="end">{t}</text>')
    svg.append(f'<text x="{W / 2}" y="{H - 12}" text-anchor="middle">false-accept rate (unknown objects accepted)</text>')
    svg.append(f'<text x="14" y="{H / 2}" text-anchor="middle" transform="rotate(-90 14 {H / 2})">known objects accepted</text>')
    for i, (label, path) in enumerate(curves):
        pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in (xy(f, a) for f, a in points(path)))
        colour = COLOURS[i % len(COLOURS)]
        svg.append(f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="2"/>')
        svg.append(f'<text x="{M + 10}" y="{M + 18 + 16 * i}" fill="{colour}">{label}</text>')
    svg.append("</svg>")
    with open(out, "w") as f:
        f.write("\n".join(svg) + "\n")


if __name__ == "__main__":
    main()
