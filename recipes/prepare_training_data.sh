#!/usr/bin/env bash
# The data every shipped model saw, end to end: simulated drives (training, validation and test,
# each with its own seed, all from one simulator version) and the segments built from them, at
# the reduced scale of the twelve-model comparison and the recipe search (128 x 128 cells of
# 0.4 m) first, then at the deployment scale (256 x 256 of 0.2 m, the same 51.2 m x 51.2 m). The
# real KITTI sample is prepared for evaluation only.
#
#   recipes/prepare_training_data.sh [DATA_ROOT]     # default /work/ogm_data; resumable
#   SCALES="128 0.4" recipes/prepare_training_data.sh   # the reduced scale only
#   TRAIN_DRIVES=8 ...                                   # the first 8 training drives only
#
# Each split's drives are simulated once, into DATA_ROOT/sim_raw/<split>, and segmented drive
# by drive as they finish (`ogm-prepare synth --segments`), so every dataset's manifest records
# the simulator version, seed and configuration in its source. Each split is also cut into
# whole-drive streams (`ogm-prepare streams`, STREAM_LENGTH scans, the rolling formulation's
# training data) as DATA_ROOT/<split>_streams<rows>. The raw drives stay until the last scale's
# segments and streams are built from them (about 2 MB a scan). A re-run skips what is done.
set -euo pipefail
DATA=${1:-/work/ogm_data}
KITTI=${OGM_KITTI_ROOT:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data/kitti_raw}
WORKERS=${WORKERS:-1}
TRAIN_DRIVES=${TRAIN_DRIVES:-24}
STREAM_LENGTH=${STREAM_LENGTH:-60}
# A RollingConfig JSON file for the streams (e.g. {"max_age": 15}, docs/TRAINING.md's recipe);
# default: RollingConfig's defaults.
ROLLING=${ROLLING:-}
read -r -a SCALE_LIST <<< "${SCALES:-128 0.4 256 0.2}"

# split seed drives frames stride stream-stride: overlapping training segments (stride 5) and
# streams (stride 20) for more samples; evaluation segments do not overlap, evaluation streams
# overlap by half (a 120-scan drive holds three). Evaluation splits first: they are small and every
# training run needs them. A drive is the same whatever else is built, so a later run with
# more training drives only adds drives.
SPLITS=("val 202 3 120 40 30" "test 303 4 120 20 30" "train 101 $TRAIN_DRIVES 200 5 20")

for ((k = 0; k < ${#SCALE_LIST[@]}; k += 2)); do
    n=${SCALE_LIST[k]} res=${SCALE_LIST[k + 1]}
    for split in "${SPLITS[@]}"; do
        read -r name seed drives frames stride stream_stride <<< "$split"
        echo "== $name at $n x $n, $res m ($(date -u +%H:%M:%S))"
        ogm-prepare synth --out "$DATA/sim_raw/$name" --drives "$drives" --frames "$frames" \
            --seed "$seed" --workers "$WORKERS" --segments "$DATA/$name$n" --stride "$stride" \
            --rows "$n" --cols "$n" --resolution "$res" --keep-drives
        streams="$DATA/${name}_streams$n"
        # Every drive still on disk (a re-run skips its finished streams and keeps the
        # manifest's records of drives already deleted); none left: nothing to add.
        if compgen -G "$DATA/sim_raw/$name/*/*_drive_*_sync" > /dev/null; then
            echo "== $name streams at $n x $n ($(date -u +%H:%M:%S))"
            ogm-prepare streams --root "$DATA/sim_raw/$name" --out "$streams" \
                --length "$STREAM_LENGTH" --stride "$stream_stride" --rows "$n" --cols "$n" \
                --resolution "$res" ${ROLLING:+--rolling "$ROLLING"}
        fi
        if ((k + 2 >= ${#SCALE_LIST[@]})); then
            rm -rf "$DATA/sim_raw/$name"/*/*_drive_*_sync   # the last scale is built from them
        fi
    done
    echo "== kitti at $n x $n, $res m ($(date -u +%H:%M:%S))"
    ogm-prepare kitti --root "$KITTI" --out "$DATA/kitti$n" --stride 10 --rows "$n" --cols "$n" \
        --resolution "$res" --workers "$WORKERS"
done
echo "== done ($(date -u +%H:%M:%S))"
