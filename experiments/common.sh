# Bash helpers for models/reproduce-default.sh: build, render the INFOMR dataset once, train
# resumably, evaluate. The experiments themselves are declared in experiments/runs.toml and run by
# `python3 experiments/driver.py NAME [--tasks N] [--dry-run]` (experiments/README.md), which
# does the same steps and stamps each result JSON with its git revision and config hash; the
# experiments/*.sh scripts call it. Source from the repository root after `set -euo pipefail`.
data=../shared/data
dataset=runs/infomr-pca.safetensors
mkdir -p runs experiments/results
cargo build --release --bin metaview-sim --bin metaview-train
[ -f "$dataset" ] || target/release/metaview-sim render --meshes "$data/infomr" --align pca --out "$dataset"

# board_world BOARDS: sets `dataset` to the INFOMR meshes with BOARDS boards beside every object
# (seed 1; board.sh), rendered once.
board_world() {
  local boards=$1
  dataset=runs/infomr-pca-board$([ "$boards" = 1 ] || echo "$boards").safetensors
  [ -f "$dataset" ] || target/release/metaview-sim render --meshes "$data/infomr" --align pca \
    --occluder-seed 1 --occluder-count "$boards" --out "$dataset"
}

# unaligned_world: sets `dataset` to the INFOMR meshes rendered in the poses they come in (no
# principal-axes alignment; the data's README: "models lie in arbitrary poses"), rendered once.
unaligned_world() {
  dataset=runs/infomr-unaligned.safetensors
  [ -f "$dataset" ] || target/release/metaview-sim render --meshes "$data/infomr" --out "$dataset"
}

# train RUN_NAME TASKS [--set FIELD=VALUE ...]: trains runs/RUN_NAME, or resumes it, up to TASKS
# (a finished run asked for more tasks trains on).
train() {
  local dir=runs/$1 tasks=$2; shift 2
  if [ -f "$dir/state.json" ]; then
    local done
    done=$(sed -n 's/.*"tasks_done": *\([0-9]*\).*/\1/p' "$dir/state.json")
    if [ "${done:-0}" -gt "$tasks" ]; then
      echo "$dir: has trained $done tasks, more than $tasks; left as it is" >&2
      return 0
    fi
    target/release/metaview-train --resume "$dir" --tasks "$tasks" --quiet
  else
    target/release/metaview-train --quiet --out "$dir" \
      --set data.dataset="$dataset" --set data.split="$data/infomr-split.json" \
      --set optim.tasks="$tasks" "$@"
  fi
}

# refit_policy_head RUN_NAME TASKS BASE_DIR [--set FIELD=VALUE ...]: trains runs/RUN_NAME, or resumes
# it: the network of run folder BASE_DIR with its policy head refitted alone (optim.objective =
# "policy-head": every other weight and BatchNorm statistic frozen) to the look-ahead teacher,
# moves sampled from the head; the teacher's fit, temperature and horizon from the --set flags.
refit_policy_head() {
  local name=$1 tasks=$2 base=$3; shift 3
  train "$name" "$tasks" --set optim.objective='"policy-head"' --set optim.init_from="\"$base\"" \
    --set optim.policy=sample --set loss.lookahead=1.0 "$@"
}

# evaluate_as LABEL RUN_NAME [eval flags ...]: 1,000 meta-test tasks (seed 2024, the same tasks for
# every run), JSON into experiments/results/LABEL.json (written only if the evaluation succeeds).
evaluate_as() {
  local label=$1 name=$2; shift 2
  local out=experiments/results/$label.json
  target/release/metaview-train eval --checkpoint "runs/$name" --tasks 1000 --seed 2024 --json "$@" \
    > "$out.partial" && mv "$out.partial" "$out" && cat "$out"
}

# evaluate RUN_NAME [eval flags ...]: as evaluate_as, labelled by the run's name.
evaluate() {
  local name=$1; shift
  evaluate_as "$name" "$name" "$@"
}

# last_checkpoint RUN_NAME: runs/RUN_NAME-last, a run folder whose best.safetensors is the run's
# last checkpoint, so that `evaluate RUN_NAME-last` scores the end of training, not the
# validation's choice.
last_checkpoint() {
  local dir=runs/$1 last=runs/$1-last
  mkdir -p "$last"
  local file
  for file in config.toml split.json instances.json; do
    if [ -f "$dir/$file" ]; then cp "$dir/$file" "$last/"; fi
  done
  cp "$dir/latest.safetensors" "$last/best.safetensors"
}

# snapshot_run RUN_NAME TAG: runs/TAG, a frozen copy of the run as it stands (its validation-chosen
# and latest checkpoints, no state to resume), so that results labelled TAG stay reproducible
# while the run trains on (`train` with more tasks).
snapshot_run() {
  local dir=runs/$1 copy=runs/$2
  mkdir -p "$copy"
  local file
  for file in config.toml split.json instances.json best.safetensors latest.safetensors; do
    if [ -f "$dir/$file" ]; then cp "$dir/$file" "$copy/"; fi
  done
}

# versus_largest_after_refits SPEC ...: waits for the refits running in the background, then, on
# two threads, versus_largest_at_best_and_last for each run named first in a SPEC (NAME:...).
versus_largest_after_refits() {
  wait
  export RAYON_NUM_THREADS=2
  local spec
  for spec in "$@"; do
    versus_largest_at_best_and_last "${spec%%:*}"
  done
}

# versus_largest_at_best_and_last RUN_NAME: the run's validation-chosen and last checkpoints, each
# against the largest move on the same network and tasks (paired), into
# experiments/results/RUN_NAME[-last]-vs-largest.json; results already there are kept.
versus_largest_at_best_and_last() {
  local name=$1 run
  last_checkpoint "$name"
  for run in "$name" "$name-last"; do
    [ -f "experiments/results/$run-vs-largest.json" ] || evaluate_as "$run-vs-largest" "$run" --versus largest
  done
}
