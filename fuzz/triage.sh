#!/usr/bin/env bash
# Usage: fuzz/triage.sh TARGET [FILE...]: runs each artifact (default: all of
# fuzz/artifacts/TARGET/) once and groups them by panic location and message.
cd "$(dirname "$0")"
t="${1:?usage: triage.sh TARGET [FILE...]}"; shift
bin="target/x86_64-unknown-linux-gnu/release/$t"
files=("$@"); [ ${#files[@]} -eq 0 ] && files=(artifacts/"$t"/*)
for f in "${files[@]}"; do
    out=$(timeout 60 "$bin" "$f" 2>&1)
    where=$(printf '%s\n' "$out" | grep -m1 -A1 'panicked at' | tr '\n' ' ' | sed 's/thread .* panicked at //')
    [ -z "$where" ] && where=$(printf '%s\n' "$out" | grep -m1 -o 'ERROR: libFuzzer: .*\|Timeout\|out-of-memory.*' || echo "no crash")
    printf '%s\t%s\n' "$where" "$f"
done | sort | awk -F'\t' '{ if ($1 != last) { print "== " $1; last = $1 } print "   " $2 }'
