"""Writes bench/device.sh's results as the "Device path" table of docs/BENCHMARKS.md (between the
`<!-- device-table -->` markers): medians over rounds, with the rounds' range, and the ratios the
issue's targets are stated in.

    python3 bench/device_table.py runs/device-bench docs/BENCHMARKS.md "CPU NAME"
"""
import json
import pathlib
import re
import statistics
import sys

out, doc, cpu = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), sys.argv[3]
benches = [json.loads(p.read_text()) for p in sorted(out.glob("bench-*.json"))]
orts = [json.loads(p.read_text()) for p in sorted(out.glob("ort-*.json"))]
peaks = [float(p.read_text()) for p in sorted(out.glob("peak-*.txt"))]


def med(values):
    return statistics.median(values)


def field(key, source=benches):
    values = [b[key] for b in source if key in b]
    return (med(values), min(values), max(values)) if values else None


def instructions(engine):
    counts = {}
    for n in (10, 110):
        text = (out / f"callgrind-{engine}-{n}.out").read_text()
        counts[n] = int(re.search(r"^(?:summary|totals): (\d+)", text, re.M).group(1))
    return (counts[110] - counts[10]) / 100


flops = benches[0]["flops_per_glimpse"]
peak = med(peaks)
floor_us = flops / (peak * 1e3)
native, tract, ort = field("native_glimpse_us"), field("tract_glimpse_us"), field("ort_glimpse_us", orts)
rows = []


def row(name, value, unit, target=""):
    rows.append(f"| {name} | {value} | {unit} | {target} |")


def timed(name, key, target="", source=benches):
    f = field(key, source)
    if f:
        row(name, f"{f[0]:.1f} ({f[1]:.1f}-{f[2]:.1f})", "us", target)
    return f


row("FMA peak, one core, AVX2 (bench/fma_peak.c)", f"{peak:.1f} ({min(peaks):.1f}-{max(peaks):.1f})", "GFLOP/s")
row("arithmetic floor: FLOPs of one glimpse (direct conv) at that peak", f"{floor_us:.1f}", "us")
timed("one glimpse, native (f32, " + benches[0]["kernels"] + ")", "native_glimpse_us", "<= 1.5x floor")
timed("one glimpse, native, portable kernels", "native_portable_glimpse_us")
timed("one glimpse, native int8 dense layers (" + benches[0]["kernels"] + ")", "native_int8_glimpse_us")
timed("one glimpse, native int8, portable kernels", "native_int8_portable_glimpse_us")
timed("one glimpse, tract", "tract_glimpse_us")
timed(f"one glimpse, ONNX Runtime {orts[0]['onnxruntime']}, 1 thread, same perception.onnx", "ort_glimpse_us", source=orts)


def paired(name, ratios, target):
    """A ratio taken within each round (the machine drifts between rounds): median and range."""
    row(name, f"{med(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f})", "x", target)


floors = [flops / (p * 1e3) for p in peaks]
paired("native / floor, per round", [b["native_glimpse_us"] / f for b, f in zip(benches, floors)], "<= 1.5")
paired("native / ONNX Runtime, per round", [b["native_glimpse_us"] / o["ort_glimpse_us"] for b, o in zip(benches, orts)], "< 1")
paired("tract / native, per round", [b["tract_glimpse_us"] / b["native_glimpse_us"] for b in benches], ">= 3")
if all("native_int8_glimpse_us" in b for b in benches):
    paired("native f32 / native int8, per round", [b["native_glimpse_us"] / b["native_int8_glimpse_us"] for b in benches], ">= 1.5")
row("instructions per glimpse, native (callgrind)", f"{instructions('native'):,.0f}", "instructions")
row("instructions per glimpse, tract (callgrind)", f"{instructions('tract'):,.0f}", "instructions")
if (out / "callgrind-native-int8-110.out").exists():
    row("instructions per glimpse, native int8 (callgrind)", f"{instructions('native-int8'):,.0f}", "instructions")
row("heap allocations per glimpse, native", f"{field('native_allocs_per_glimpse')[0]:.0f}", "", "0")
if field("native_int8_allocs_per_glimpse"):
    row("heap allocations per glimpse, native int8", f"{field('native_int8_allocs_per_glimpse')[0]:.0f}", "", "0")
row("heap allocations per glimpse, tract", f"{field('tract_allocs_per_glimpse')[0]:.0f}", "")
timed("640x480 JPEG frame to a view (DCT-scaled decode)", "jpeg_640x480_to_view_us", "<= 500")
timed("640x480 JPEG frame to a view, full decode (the old path)", "jpeg_640x480_full_decode_to_view_us")
timed("640x480 PNG frame to a view", "png_640x480_to_view_us")
timed("640x480 raw gray frame to a view", "raw_640x480_to_view_us", "<= 50")
timed("enrol 5-way 1-shot (5 walks of T = 3, adaptation)", "enroll_5w1s_us")
timed("enrol 5-way 5-shot", "enroll_5w5s_us")
timed("enrol 64 objects", "enroll_64_objects_us")
timed("recognise, T = 3 (walk and decision), compute", "recognize_t3_compute_us", "< 400")
r1, r2 = field("one_core_recognitions_per_s"), field("two_core_recognitions_per_s")
row("recognitions per second, one core", f"{r1[0]:.0f} ({r1[1]:.0f}-{r1[2]:.0f})", "1/s")
row("recognitions per second, two cores", f"{r2[0]:.0f} ({r2[1]:.0f}-{r2[2]:.0f})", "1/s")
paired("two cores / one, per round", [b["two_over_one_core"] for b in benches], ">= 1.8")
row("activation arena", f"{benches[0]['arena_bytes']:,}", "bytes", "<= 65,536")
row("weights file", f"{benches[0]['weights_bytes']:,}", "bytes")
if "int8_weights_bytes" in benches[0]:
    row("int8 weights file", f"{benches[0]['int8_weights_bytes']:,}", "bytes")

table = "\n".join(
    [
        f"Machine: {cpu}, one core per measurement (two for the two-core row); "
        f"{len(benches)} rounds, median of the rounds' medians (range over rounds); ratios are taken "
        "within each round, then the median of the rounds. "
        "Command: `bash bench/device.sh`.",
        "",
        "| measurement | value | unit | target |",
        "|---|---:|---|---|",
        *rows,
    ]
)
text = doc.read_text()
begin, end = "<!-- device-table -->", "<!-- /device-table -->"
if begin in text:
    text = text[: text.index(begin) + len(begin)] + "\n" + table + "\n" + text[text.index(end):]
else:
    text += f"\n## Device path\n\n{begin}\n{table}\n{end}\n"
doc.write_text(text)
print(table)
