#!/usr/bin/env bash
# Usage: fuzz/run.sh SECONDS [TARGET...]   (FORK=1: libFuzzer fork mode, going on after crashes)
# Seeds the corpora (seed.sh), then runs every fuzz target (or the ones named) for SECONDS each,
# one after another, and appends to fuzz/results.md: executions, exec/s and new artifacts per target.
# Needs the nightly toolchain and cargo-fuzz 0.13; no network once the dependencies are fetched.
set -uo pipefail
cd "$(dirname "$0")"
seconds="${1:?usage: run.sh SECONDS [TARGET...]}"
shift
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    targets=(model_folder gallery dataset mesh frames rig_protocol split_json native_weights onnx_graph)
fi
nice="${NICE:-nice -n 10}"
./seed.sh
mkdir -p logs artifacts
# Build first, so that the timings below are fuzzing only.
$nice cargo +nightly fuzz build -s none 2>&1 | tail -3
[ -f results.md ] || printf '# Fuzzing results\n\nOne section per `fuzz/run.sh` run, newest last.\n' > results.md
{
    echo
    echo "## $(date -u '+%Y-%m-%d %H:%M UTC'), nproc $(nproc), ${seconds} s per target"
    echo
    echo "\`cargo +nightly fuzz run -s none\` (no sanitizer; debug assertions and overflow checks on)${FORK:+, fork mode (-fork=1, crashes, timeouts and OOMs ignored)}; dictionaries from fuzz/dicts/ where present."
    echo
    echo "| target | seconds | executions | exec/s | corpus | new artifacts | result |"
    echo "|---|---|---|---|---|---|---|"
} > results.md.new
for t in "${targets[@]}"; do
    mkdir -p "corpus/$t" "artifacts/$t"
    before=$(ls "artifacts/$t" | wc -l)
    start=$(date +%s)
    extra=()
    [ -f "dicts/$t.dict" ] && extra+=(-dict="dicts/$t.dict")
    [ -n "${FORK:-}" ] && extra+=(-fork=1 -ignore_crashes=1 -ignore_timeouts=1 -ignore_ooms=1)
    $nice cargo +nightly fuzz run -s none "$t" "corpus/$t" -- \
        -max_total_time="$seconds" -rss_limit_mb=2048 -max_len=1048576 -timeout=10 \
        -print_final_stats=1 "${extra[@]}" > "logs/$t.log" 2>&1
    rc=$?
    elapsed=$(( $(date +%s) - start ))
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "logs/$t.log" | tail -1 | grep -o '[0-9]*$')
    rate=$(grep -o 'stat::average_exec_per_sec: *[0-9]*' "logs/$t.log" | tail -1 | grep -o '[0-9]*$')
    if [ -z "$execs" ]; then
        # Fork mode prints no final stats: take the last status line (`#N: ... exec/s: R ...`).
        last=$(grep -E '^#[0-9]+: ' "logs/$t.log" | tail -1)
        execs=$(printf '%s' "$last" | grep -oE '^#[0-9]+' | tr -d '#')
        rate=$(( ${execs:-0} / (elapsed > 0 ? elapsed : 1) ))
    fi
    after=$(ls "artifacts/$t" | wc -l)
    corpus=$(ls "corpus/$t" | wc -l)
    first=$(grep -m1 -o 'panicked at [^ ]*\|ERROR: libFuzzer: [a-z-]*\|Timeout\|out-of-memory' "logs/$t.log")
    if [ "$rc" -eq 0 ] && [ "$after" -eq "$before" ]; then result="ok"
    elif [ -n "${FORK:-}" ]; then result="$((after - before)) new artifacts, first: ${first:-?} (fuzz/triage.sh $t groups them)"
    else result="stopped (exit $rc): ${first:-?}, see logs/$t.log"
    fi
    echo "| $t | $elapsed | ${execs:-?} | ${rate:-?} | $corpus | $((after - before)) | $result |" >> results.md.new
    echo "$t: rc=$rc execs=${execs:-?} exec/s=${rate:-?} new artifacts=$((after - before))"
done
cat results.md.new >> results.md
rm results.md.new
tail -n $(( ${#targets[@]} + 6 )) results.md
