#!/usr/bin/env bash
# Score the shipped models for docs/results.md (ogm-table results assembles it):
# on the paper's grid (test256, kitti256) the default, ED Base trained with the same recipe and
# budget, the real-time profile upsampled from its own grid (ogm-eval --coarse) and the
# baselines; and the real-time profile on its own grid (test128, kitti128). The two shipped
# models are calibrated on their validation segments first; ED Base is scored raw.
#
#   recipes/evaluate_results.sh [DATA_ROOT] [RUNS_ROOT]     # defaults /work/ogm_data /work/ogm_runs
#   DEFAULT_RUN=X1_adv ED_RUN=p256_edbase2400_rl REALTIME_RUN=Wa_rt_advected recipes/evaluate_results.sh
set -euo pipefail
DATA=${1:-/work/ogm_data}
RUNS=${2:-/work/ogm_runs}
THREADS=${THREADS:-1}
DEFAULT_RUN=$RUNS/${DEFAULT_RUN:-X1_adv}
ED_RUN=$RUNS/${ED_RUN:-p256_edbase2400_rl}
REALTIME_RUN=$RUNS/${REALTIME_RUN:-Wa_rt_advected}

calibrate() {   # RUN VAL_SET
    [[ -f $1/calibrated.pt ]] || ogm-calibrate "$1/best.pt" --data "$DATA/$2" --out "$1/calibrated.pt" \
        --threads "$THREADS" --no-progress > "$1/calibration.json"
}
calibrate "$DEFAULT_RUN" val256
calibrate "$REALTIME_RUN" val128

# ED Base is scored when its run is there (runs live outside git; a rebuilt machine may lack it).
ED_CKPT=()
[[ -f $ED_RUN/best.pt ]] && ED_CKPT=("$ED_RUN/best.pt") || echo "no $ED_RUN/best.pt: ED Base not scored"
# The two sets run side by side, one thread each.
for set in test256 kitti256; do
    ogm-eval --data "$DATA/$set" --checkpoint "$DEFAULT_RUN/calibrated.pt" "${ED_CKPT[@]}" \
        --coarse "$REALTIME_RUN/calibrated.pt=$DATA/${set/256/128}" --baselines \
        --out "$RUNS/eval_shipped_$set" --figures 1 --threads "$THREADS" --no-progress &
done
wait
for set in test128 kitti128; do
    ogm-eval --data "$DATA/$set" --checkpoint "$REALTIME_RUN/calibrated.pt" --baselines \
        --out "$RUNS/eval_realtime_$set" --figures 1 --threads "$THREADS" --no-progress &
done
wait
