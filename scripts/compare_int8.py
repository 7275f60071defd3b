"""How far an int8 export's forecasts move from its fp32 source's, scan by scan on one drive.

    python -m ogm_export.quantize FP32_DIR --out INT8_DIR --segments DATASET
    python scripts/compare_int8.py FP32_DIR INT8_DIR [--kitti-root ROOT] [--scans 64]

Both exports see the same grids (built once with their common preprocessing) in ``exact`` mode;
printed: the mean and max absolute difference of the raw output and of the returned (calibrated)
probabilities over every forecast, and how many cells change side of 0.5. Accuracy against the
later scans comes from ``ogm-predict`` on each export. Prints figures; not a test.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ogm_infer.data.kitti import KittiDrive
from ogm_infer.predictor import StreamingPredictor

from compare_modes import paired_forecasts  # scripts/ is on sys.path when run as a script

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fp32")
    ap.add_argument("int8")
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "data" / "kitti_raw")
    ap.add_argument("--scans", type=int, default=64)
    a = ap.parse_args(argv)

    ref = StreamingPredictor.from_export_dir(a.fp32)
    low = StreamingPredictor.from_export_dir(a.int8, spec=ref.spec,
                                             preprocess=ref.model.preprocess)
    print(f"fp32 {ref.model.metadata.precision} vs {low.model.metadata.precision}, "
          f"{ref.spec.rows}x{ref.spec.cols}")
    drive = KittiDrive.open(a.kitti_root, "2011_09_26", "0013")
    raw, cal, flips, cells = [], [], 0, 0
    for f, g in paired_forecasts(drive, ref, low, min(a.scans, drive.num_frames)):
        raw.append(np.abs(f.raw_probs - g.raw_probs))
        cal.append(np.abs(f.probs - g.probs))
        flips += int(((f.raw_probs >= 0.5) != (g.raw_probs >= 0.5)).sum())
        cells += f.raw_probs.size
    raw_d, cal_d = np.stack(raw), np.stack(cal)
    print(f"{len(raw)} forecasts: raw |dp| mean {raw_d.mean():.2e} max {raw_d.max():.4f}; "
          f"calibrated |dp| mean {cal_d.mean():.2e} max {cal_d.max():.4f}; "
          f"cells changing side of 0.5: {flips} of {cells} ({100 * flips / cells:.4f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
