#!/usr/bin/env bash
# Score what scripts/prepare_training_data.sh and the training runs produced, for docs/results.md:
# the twelve reduced-scale models (ogm-table) and the default model against the baselines, on
# the simulated test drives and on the real KITTI sample; and t/f through onnxruntime.
#
#   scripts/evaluate_results.sh [DATA_ROOT] [RUNS_ROOT]     # defaults /work/ogm_data /work/runs
#   PARTS=table scripts/evaluate_results.sh                 # only the twelve (or default, long)
set -euo pipefail
DATA=${1:-/work/ogm_data}
RUNS=${2:-/work/runs}
HERE=$(cd "$(dirname "$0")" && pwd)
THREADS=${THREADS:-1}

PARTS=${PARTS:-"table long default"}
# Only runs that reached the declared budget enter the table.
mapfile -t table < <(python -c "
import sys, json
from pathlib import Path
from ogm_models.table import finished
root = Path(sys.argv[1])
steps = json.loads((root / 'budget.json').read_text())['steps']
print('\n'.join(str(r / 'best.pt') for r in sorted(root.iterdir()) if r.is_dir() and finished(r, steps)))
" "$RUNS/table")
default=$RUNS/default_diff2_diff/calibrated.pt

if [[ $PARTS == *table* ]]; then
# The twelve, at the reduced scale they were trained at (128 x 128 cells of 0.4 m).
for set in test128 kitti128; do
    ogm-eval --data "$DATA/$set" --checkpoint "${table[@]}" --baselines --out "$RUNS/eval_table_$set" \
        --figures 1 --threads "$THREADS" --no-progress
done
fi
if [[ $PARTS == *long* ]]; then
# ED Base against Diff.2 Ext2 at the reduced scale with three times the table's budget.
long=("$RUNS"/table_long/*/best.pt)
for set in test128 kitti128; do
    ogm-eval --data "$DATA/$set" --checkpoint "${long[@]}" --baselines --out "$RUNS/eval_long_$set" \
        --threads "$THREADS" --no-progress
done
fi
if [[ $PARTS == *default* ]]; then
# The default deployment model at full scale, against persistence and constant velocity; its
# probability calibration is fitted on the validation drives, then scored on the test sets.
ogm-calibrate "$RUNS/default_diff2_diff/best.pt" --data "$DATA/val256" --out "$default" \
    --threads "$THREADS" --no-progress > "$RUNS/default_diff2_diff/calibration.json"
# ED Base trained with the default model's recipe at the same (paper) size, when that run exists.
paper_ed=()
[[ -f $RUNS/paper_ed_none/best.pt ]] && paper_ed=("$RUNS/paper_ed_none/best.pt")
for set in test256 kitti256; do
    ogm-eval --data "$DATA/$set" --checkpoint "$default" "${paper_ed[@]}" --baselines \
        --out "$RUNS/eval_default_$set" --figures 1 --threads "$THREADS" --no-progress
done

fi

# t/f through onnxruntime, one thread, on the same CPU.
if [[ $PARTS == *table* ]]; then
exports=()
for ck in "${table[@]}"; do
    name=$(basename "$(dirname "$ck")")
    ogm-export "$ck" --out "$RUNS/exports/$name" >/dev/null
    exports+=("$RUNS/exports/$name")
done
python "$HERE/time_onnx.py" --data "$DATA/test128" --threads 1 "${exports[@]}" > "$RUNS/onnx_times_table.jsonl"
fi
if [[ $PARTS == *default* ]]; then
ogm-export "$default" --out "$RUNS/exports/default" >/dev/null
python "$HERE/time_onnx.py" --data "$DATA/test256" --threads 1 "$RUNS/exports/default" > "$RUNS/onnx_times_default.jsonl"
fi
