#!/usr/bin/env bash
# Fills fuzz/corpus/<target>/ with seeds made from real files (models/default, ../shared/data)
# and hand-written ones. Works without ../shared (fewer seeds) and needs only python3's standard
# library; without python3 it writes the few seeds that need no conversion.
set -euo pipefail
cd "$(dirname "$0")"
if command -v python3 >/dev/null 2>&1; then
    exec python3 seeds.py
fi
echo "seed.sh: no python3; hand-written seeds and plain file copies only" >&2
data="${METAVIEW_DATA:-../../shared/data}"
seed() { mkdir -p "corpus/$1"; { printf "$2"; cat "$3"; } > "corpus/$1/seed-$4"; }
[ -f ../models/default/manifest.json ] && seed model_folder '\000\000' ../models/default/manifest.json manifest
[ -f ../models/default/adaptation.safetensors ] && seed model_folder '\001\001' ../models/default/adaptation.safetensors adaptation
[ -f "$data/infomr-split.json" ] && seed split_json '\000' "$data/infomr-split.json" infomr-split
mkdir -p corpus/mesh corpus/rig_protocol corpus/frames corpus/gallery corpus/dataset corpus/native_weights corpus/split_json
printf '\001OFF\n4 4 6\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 1 2 3\n3 2 0 3\n' > corpus/mesh/seed-tetra-off
printf '\000v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 3 1 4\n' > corpus/mesh/seed-tetra-obj
printf '\000METAVIEW-RIG 1 5x6\nFRAME 2 0 18\nP5\n4 3\n255\n\000\024\050\074\120\144\170\214\240\264\310\334ERROR done\n' > corpus/rig_protocol/seed-tiny
printf '\000\000P5\n4 3\n255\n\000\024\050\074\120\144\170\214\240\264\310\334' > corpus/frames/seed-tiny-pgm
