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
#
# Declared in experiments/runs.toml (experiment `board3_visibility_state`), run by experiments/driver.py;
# `python3 experiments/driver.py board3_visibility_state --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py board3_visibility_state ${1:+--tasks "$1"} ${2:+--param seed="$2"} ${3:+--param weight="$3"}
