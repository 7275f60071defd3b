#!/usr/bin/env bash
# The second edition's measures, after its ship steps (ogm-train --plan recipes/edition2/<model>,
# last step): the test data, then every score the models are shipped on, then the summary.
#
#   recipes/edition2/evaluate.sh prepare     # test drives and the real sample's segments (~8 min)
#   recipes/edition2/evaluate.sh score       # ogm-eval, ogm-eval modes, ogm-bench (~90 min, 2 cores)
#   recipes/edition2/evaluate.sh summary     # the measures against their targets
#   ogm-table results                        # docs/results.md from the runs and the above
#
# Run from the repository root. The test drives are new seeds, scored after every decision:
# six lidar presets x 2 drives x 120 scans (seed 3300, the first edition's per-setup table's
# drives, mounts at 1.4-2.2 m with up to 2 degrees of tilt), and 6 drives mixing the presets,
# mounts and motion profiles like the validation drives (seed 4303). The real sample is scored
# whole (64 rings) and thinned to 32 and 16; it is one street, so its intervals are wide.
# The first edition's models, which the second replaces, are read from git (EDITION1_COMMIT) for
# the no-regression and latency measures. A re-run skips what is done.
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA=${DATA:-ogm_data2/test}
RUNS=${RUNS:-ogm_runs2/test}
KITTI=${OGM_KITTI_ROOT:-../shared/data/kitti_raw}
EDITION1_COMMIT=${EDITION1_COMMIT:-68c7d8c}
EXPORTS=${EXPORTS:-ogm_infer/shipped_models}
# The exports' checkpoints: calibrated, and carrying the sensor limits their graphs record.
DEFAULT=${DEFAULT:-$EXPORTS/default/checkpoint.pt}
REALTIME=${REALTIME:-$EXPORTS/realtime/checkpoint.pt}
ED_BASE=${ED_BASE:-ogm_runs2/ed-base/export/checkpoint.pt}
EDITION1=$RUNS/edition1
read -r -a PRESETS <<< "${PRESETS:-hdl64e hdl32e vlp16 vlp32c os1-64 os1-128}"
# Scans per test drive (a shorter run only checks the recipe end to end).
FRAMES=${FRAMES:-120}
RINGS=(64 32 16)
# The real sample's setup lies inside the models' limits at 64 rings; thinned it is a lidar no
# drive was simulated with, which ogm-eval refuses without a reason.
THINNED_REASON="the real sample thinned by ring: a sparser lidar on real data, for evaluation"
# The mixed drives draw mounts over the training drives' 1.0-2.2 m, and some land above the
# highest training drive's (the limits span the drives, not the range they were drawn from).
MIXED_REASON="a mixed test drive's mount beyond the training drives' own, inside the range they were drawn from"

grid() {   # ROWS -> the ogm-prepare grid arguments of that scale
    if [[ $1 == 256 ]]; then echo "--rows 256 --cols 256 --resolution 0.2"
    else echo "--rows 128 --cols 128 --resolution 0.4"; fi
}

prepare() {
    mkdir -p "$DATA"
    # synth goes on from the drives it finished (its dataset's manifest grows drive by drive,
    # so that file says nothing of a run cut short); the other steps write theirs last.
    for p in "${PRESETS[@]}"; do
        ogm-prepare synth --drives 2 --frames "$FRAMES" \
            --seed 3300 --sensors "$p" --heights 1.4:2.2 --tilt-deg 2 --keep-drives --workers 2 \
            --out "$DATA/raw/$p" --segments "$DATA/${p}256" --stride 20 $(grid 256)
        [[ -f $DATA/${p}128/manifest.json ]] || ogm-prepare kitti --root "$DATA/raw/$p" \
            --out "$DATA/${p}128" --stride 20 $(grid 128)
    done
    ogm-prepare synth --drives 6 --frames "$FRAMES" \
        --seed 4303 --motion default,real-like,gentle-curves \
        --sensors "$(IFS=,; echo "${PRESETS[*]}")" --heights 1:2.2 --tilt-deg 3 --keep-drives \
        --workers 2 --out "$DATA/raw/mixed" --segments "$DATA/mixed256" --stride 20 $(grid 256)
    [[ -f $DATA/mixed128/manifest.json ]] || ogm-prepare kitti --root "$DATA/raw/mixed" \
        --out "$DATA/mixed128" --stride 20 $(grid 128)
    for r in 32 16; do
        # A thinned drive is whole once its thin.json is written (the last file); a copy cut
        # short is made again.
        compgen -G "$DATA/thin$r/*/*/thin.json" > /dev/null || { rm -rf "$DATA/thin$r"
            ogm-prepare thin --root "$KITTI" --rings "$r" --out "$DATA/thin$r"; }
    done
    for r in "${RINGS[@]}"; do
        root=$KITTI; [[ $r == 64 ]] || root=$DATA/thin$r
        for s in 256 128; do
            [[ -f $DATA/kitti${r}_$s/manifest.json ]] || ogm-prepare kitti --root "$root" \
                --out "$DATA/kitti${r}_$s" --stride 5 $(grid $s)
        done
    done
}

score() {
    mkdir -p "$RUNS"
    [[ -d $EDITION1 ]] || { mkdir -p "$EDITION1"
        git archive "$EDITION1_COMMIT" "$EXPORTS" | tar -x -C "$EDITION1" --strip-components 2; }
    # Table 2 per setup: the default and ED Base on the paper's grid with the real-time profile
    # upsampled beside them, and the real-time profile on its own grid; the baselines in both.
    # On the real sample at 64 rings the first edition's default is scored in the same run.
    evaluate() {   # NAME SET OUTSIDE_REASON [EXTRA CHECKPOINTS...]
        # OUTSIDE_LIMITS: a reason for every setup (checking the recipe with other models).
        local name=$1 set=$2 reason=${3:-${OUTSIDE_LIMITS:-}}; shift 3
        local outside=(); [[ -z $reason ]] || outside=(--outside-limits "$reason")
        [[ -f $RUNS/$name/report.json ]] || ogm-eval --data "$DATA/${set}256" \
            --checkpoint "$DEFAULT" "$ED_BASE" "$@" --coarse "$REALTIME=$DATA/${set}128" \
            --baselines "${outside[@]}" --out "$RUNS/$name" --figures 1 --threads 1 --no-progress \
            > "$RUNS/$name.log"
        [[ -f $RUNS/${name}_128/report.json ]] || ogm-eval --data "$DATA/${set}128" \
            --checkpoint "$REALTIME" --baselines "${outside[@]}" --out "$RUNS/${name}_128" \
            --figures 1 --threads 1 --no-progress > "$RUNS/${name}_128.log"
    }
    local jobs=0
    for p in "${PRESETS[@]}" mixed; do
        local reason=""; [[ $p == mixed ]] && reason=$MIXED_REASON
        evaluate "$p" "$p" "$reason" & (( ++jobs % 2 )) || wait
    done
    evaluate kitti64 kitti64_ "" "$EDITION1/default/checkpoint.pt" &
    evaluate kitti32 kitti32_ "$THINNED_REASON" &
    wait
    evaluate kitti16 kitti16_ "$THINNED_REASON"
    # Streaming against exact and both against constant velocity, on the same forecasts,
    # paired over drives: every simulated test drive pooled, with the real sample; the
    # thinned sample apart. The two models side by side, one thread each.
    local sims=(); for p in "${PRESETS[@]}" mixed; do sims+=(--sim-root "$DATA/raw/$p"); done
    for m in default realtime; do
        [[ -f $RUNS/modes_$m/compare_modes.json ]] || ogm-eval modes --model-dir "$EXPORTS/$m" \
            "${sims[@]}" --frames "$FRAMES" --kitti-root "$KITTI" --baseline \
            --outside-limits "$MIXED_REASON" --out "$RUNS/modes_$m" \
            > "$RUNS/modes_$m.log" &
    done
    wait
    for r in 32 16; do
        for m in default realtime; do
            [[ -f $RUNS/modes_${m}_$r/compare_modes.json ]] || ogm-eval modes \
                --model-dir "$EXPORTS/$m" --kitti-root "$DATA/thin$r" --baseline \
                --outside-limits "$THINNED_REASON" \
                --out "$RUNS/modes_${m}_$r" > "$RUNS/modes_${m}_$r.log" &
        done
        wait
    done
    # Latency: the replaced models beside the new ones in one benchmark run, the backend auto
    # would take on this CPU.
    local configs=onnxruntime:fp32,openvino:fp32
    python3 -c "from ogm_infer.cpu_features import CpuFeatures as C; exit(not C.detect().native_bf16)" \
        && configs=onnxruntime:fp32,openvino:bf16
    [[ -f $RUNS/latency.txt ]] || ogm-bench runtime \
        --models "$EDITION1/default,$EXPORTS/default,$EDITION1/realtime,$EXPORTS/realtime" \
        --configs "$configs" --scans 20 > "$RUNS/latency.txt"
}

summary() {   # printed, and kept in RUNS/summary.md for ogm-table results
    # Kept only when whole: a run that fails part-way leaves no summary for the page to copy.
    python3 recipes/edition2/measures.py --runs "$RUNS" --presets "${PRESETS[@]}" --checkpoint \
        "default=$DEFAULT" "realtime=$REALTIME" "ed-base=$ED_BASE" \
        "edition1=$EDITION1/default/checkpoint.pt" > "$RUNS/summary.md.tmp"
    mv "$RUNS/summary.md.tmp" "$RUNS/summary.md"
    cat "$RUNS/summary.md"
}

case ${1:-} in
    prepare) prepare ;;
    score) score ;;
    summary) summary ;;
    *) echo "usage: $0 prepare|score|summary" >&2; exit 2 ;;
esac
