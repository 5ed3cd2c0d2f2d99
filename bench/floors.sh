#!/usr/bin/env bash
# The x86 native glimpse against its two floors, side by side in each round (the ARM issue, item 4):
# - executed-work floor: the multiply-adds the engine executes (Winograd blocks at 16 per 2x2
#   outputs, `Architecture::executed_macs`), 2 flops each, at this core's AVX2 FMA peak
#   (bench/fma_peak.c);
# - bandwidth floor: the bytes the dense layers stream per glimpse (`Architecture::dense_macs`
#   weights, 4 bytes each in f32, 1 in int8), at this core's read bandwidth over a working set
#   of that size (bench/read_bandwidth.c; the weights live in L3 at 1.8 MB, in L2 at 0.45 MB);
# - and their sum (the convolutions and the dense layers run one after the other).
# Prints one line per round and engine, then the medians. Usage: bash bench/floors.sh [ROUNDS] [MODEL]
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
model=${2:-models/default}
mkdir -p runs
cc -O2 -mavx2 -mfma bench/fma_peak.c -o runs/fma_peak
cc -O2 -mavx2 -mfma bench/read_bandwidth.c -o runs/read_bandwidth
cargo build --release -q --bin metaview-runtime
out=$(mktemp -d); trap 'rm -rf "$out"' EXIT
for r in $(seq "$rounds"); do
  target/release/metaview-runtime bench --json --repeat 400 --model "$model" 2>/dev/null > "$out/bench-$r.json"
  f32=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['dense_f32_weight_bytes_per_glimpse'])" "$out/bench-$r.json")
  int8=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['dense_int8_weight_bytes_per_glimpse'])" "$out/bench-$r.json")
  runs/fma_peak > "$out/peak-$r.txt"
  runs/read_bandwidth "$f32" "$int8" > "$out/bw-$r.txt"
done
python3 - "$out" "$rounds" <<'PY'
import json, statistics, sys
out, rounds = sys.argv[1], int(sys.argv[2])
rows = {"native": [], "native_int8": []}
for r in range(1, rounds + 1):
    b = json.load(open(f"{out}/bench-{r}.json"))
    peak = float(open(f"{out}/peak-{r}.txt").read().split()[0])  # GFLOP/s
    bw = dict(tuple(map(float, line.split())) for line in open(f"{out}/bw-{r}.txt"))
    executed = b["executed_flops_per_glimpse"] / peak / 1e3  # us
    dense_flops = 2 * b["dense_int8_weight_bytes_per_glimpse"] / peak / 1e3
    for engine, key, bytes_key in [("native", "native_glimpse_us", "dense_f32_weight_bytes_per_glimpse"),
                                   ("native_int8", "native_int8_glimpse_us", "dense_int8_weight_bytes_per_glimpse")]:
        if key not in b:
            continue
        nbytes = b[bytes_key]
        bandwidth = nbytes / bw[float(nbytes // 256 * 256)] / 1e3  # us
        # The sum: the convolutions' executed work at the peak, then the dense layers' stream.
        summed = executed - dense_flops + max(bandwidth, dense_flops)
        t = b[key]
        row = dict(glimpse=t, peak=peak, bw=bw[float(nbytes // 256 * 256)], executed=executed, bandwidth=bandwidth,
                   summed=summed, over_larger=t / max(executed, bandwidth), over_sum=t / summed)
        rows[engine].append(row)
        print(f"round {r} {engine}: glimpse {t:.1f} us; FMA peak {peak:.1f} GFLOP/s, executed-work floor {executed:.1f} us; "
              f"read bandwidth over {nbytes} B {row['bw']:.1f} GB/s, bandwidth floor {bandwidth:.1f} us; "
              f"sum {summed:.1f} us; glimpse / larger floor {row['over_larger']:.2f}, / sum {row['over_sum']:.2f}")
for engine, rs in rows.items():
    if rs:
        med = {k: statistics.median(x[k] for x in rs) for k in rs[0]}
        print(f"median {engine}: " + ", ".join(f"{k} {v:.2f}" for k, v in med.items()))
PY
