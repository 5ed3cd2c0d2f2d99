#!/usr/bin/env bash
# Table II's 10-way 1-shot row: the 5-way-trained Jet runs of experiments/instance_intra.sh
# evaluated on 10-way 1-shot tasks of the 36 meta-test instances (the deployable head takes any
# N; evaluation only). 1,000 tasks, seed 2024, the same for every method.
#
#   bash experiments/instance_intra_10way.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
for name in metaview random largest oneview; do
  evaluate_as "intra10w1s-jet-$name" "intra5w1s-jet-$name" --way 10
done
