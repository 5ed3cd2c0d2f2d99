#!/usr/bin/env bash
# The visibility teacher shaping the recognizer too: MetaView meta-trained from scratch in the
# three-board world (board3.sh) with the privileged next-visibility teacher's regression as the
# policy's whole training signal (no REINFORCE), its gradient reaching the encoder and the
# recurrent cell (`loss.lookahead_shapes_state`, the default), so the state may learn where the
# boards stand. Its greedy policy against the largest move on the same network (paired), and
# every fixed walk on the same network, support and queries walked alike (the walk ceiling, the
# greedy policy paired against the best of those walks chosen on the other half of the tasks),
# and, at the validation-chosen checkpoint, the fixed walk one would deploy instead: the best on
# 500 meta-validation tasks, scored and paired on the meta-test tasks. Resumable; a run
# asked for more tasks than it has trains on, and each TASKS gets its own frozen copy
# (runs/board3-visible[-seedS][-wW]-<TASKS/1000>k) and results, so the figures in RESULTS.md came from
#
#   bash experiments/board3_visibility_state.sh 5000      # then
#   bash experiments/board3_visibility_state.sh 15000     # the same run trained on
#   bash experiments/board3_visibility_state.sh 15000 1   # a second seed
#   bash experiments/board3_visibility_state.sh 15000 0 5 # the teacher's loss weighted 5 (default 1)
#
#   bash experiments/board3_visibility_state.sh [TASKS] [SEED] [TEACHER_WEIGHT]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
board_world 3
tasks=${1:-5000}
seed=${2:-0}
weight=${3:-1}
name=board3-visible$([ "$seed" = 0 ] || echo "-seed$seed")$([ "$weight" = 1 ] || echo "-w$weight")
train "$name" "$tasks" --set optim.seed="$seed" --set optim.policy=sample --set loss.reinforce=0.0 \
  --set loss.lookahead="$weight" --set loss.lookahead_horizon='"next-visibility"' --set loss.lookahead_fit='"regress"' \
  --set loss.lookahead_temperature=1.0
tag=$name-$((tasks / 1000))k
[ -d "runs/$tag" ] || snapshot_run "$name" "$tag"
versus_largest_at_best_and_last "$tag"
for run in "$tag" "$tag-last"; do
  [ -f "experiments/results/$run-walk-ceiling.json" ] || evaluate_as "$run-walk-ceiling" "$run" --walk-ceiling
done
[ -s "experiments/results/$tag-walk-chosen-on-validation.json" ] ||
  evaluate_as "$tag-walk-chosen-on-validation" "$tag" --walk-ceiling --walk-chosen-on meta-val --choice-tasks 500
# LargestMultiView trained in the same world for as many tasks (seed 0).
[ "$seed" = 0 ] || exit 0
largest_tag=board3-largest-$((tasks / 1000))k
[ -f "experiments/results/$largest_tag.json" ] && exit 0
train board3-largest "$tasks" --set optim.policy=largest
[ -d "runs/$largest_tag" ] || snapshot_run board3-largest "$largest_tag"
evaluate "$largest_tag"
