#!/usr/bin/env bash
# The data every shipped model saw, end to end: simulated drives (training, validation and test,
# each with its own seed) and the segments built from them, at the deployment scale (256 x 256
# cells of 0.2 m) and at the reduced scale of the twelve-model comparison (128 x 128 of 0.4 m,
# the same 51.2 m x 51.2 m). The real KITTI sample is prepared for evaluation only.
#
#   scripts/prepare_training_data.sh [DATA_ROOT]     # default /work/data; resumable
set -euo pipefail
DATA=${1:-/work/data}
KITTI=${OGM_KITTI_ROOT:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data/kitti_raw}
WORKERS=${WORKERS:-2}

ogm-prepare synth --out "$DATA/sim_train" --drives 24 --frames 200 --seed 101 --workers "$WORKERS"
ogm-prepare synth --out "$DATA/sim_val" --drives 3 --frames 120 --seed 202 --workers "$WORKERS"
ogm-prepare synth --out "$DATA/sim_test" --drives 4 --frames 120 --seed 303 --workers "$WORKERS"

for scale in "256 0.2" "128 0.4"; do
    set -- $scale
    n=$1 res=$2
    # Overlapping training segments (stride 5) for more samples; evaluation segments do not overlap.
    ogm-prepare kitti --root "$DATA/sim_train" --out "$DATA/train$n" --stride 5 --rows "$n" --cols "$n" --resolution "$res" --workers "$WORKERS"
    ogm-prepare kitti --root "$DATA/sim_val" --out "$DATA/val$n" --stride 40 --rows "$n" --cols "$n" --resolution "$res" --workers "$WORKERS"
    ogm-prepare kitti --root "$DATA/sim_test" --out "$DATA/test$n" --stride 20 --rows "$n" --cols "$n" --resolution "$res" --workers "$WORKERS"
    ogm-prepare kitti --root "$KITTI" --out "$DATA/kitti$n" --stride 10 --rows "$n" --cols "$n" --resolution "$res" --workers "$WORKERS"
done
