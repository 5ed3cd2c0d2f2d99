#!/usr/bin/env bash
# As experiments/lookahead_soft.sh (look-ahead teacher + the paper's REINFORCE), but the policy
# regresses the teacher's move scores instead of imitating a target distribution
# (loss.lookahead_fit = "regress"): its logits become a one-step value of every move, greedy at
# test, Boltzmann exploration at the temperature in training (1.0: broad; 0.1: near-greedy, so
# that the recognizer trains on walks like the deployed ones). Each run is scored at its
# validation-chosen and at its last checkpoint, greedy and with the largest move; then
# RandomMultiView's network with the largest move, and the temperature-1.0 network on 5-shot
# tasks. Resumable.
#
#   bash experiments/lookahead_value.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `lookahead_value`), run by experiments/driver.py;
# `python3 experiments/driver.py lookahead_value --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py lookahead_value ${1:+--tasks "$1"}
