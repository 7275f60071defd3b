"""The runtime inside a planner loop: replay a drive scan by scan and, at every forecast, check a
handful of candidate ego trajectories against the predicted grids at the matching future times.

    python examples/planner_loop.py [--model-dir DIR] [--kitti-root ROOT --drive 0013]
                                    [--mode exact|streaming] [--scans 30] [--threshold 0.5]

Each candidate is a constant speed and yaw rate (a unicycle) starting at the car's pose at
``t0``; at forecast time ``timestamps[k]`` the car's footprint is placed on the trajectory in the
``t0`` frame (the forecast's frame, so no further egomotion is needed) and the forecast grid
``probs[k]`` is read under it. A candidate collides when a cell under the footprint with evidence
has ``p >= threshold`` (with a calibrated model, as the shipped one, ``probs`` are calibrated
probabilities, so the threshold is a risk level a planner can reason about); cells without evidence (``no_evidence``) cannot clear a path, so they are
counted and printed, and a planner would treat them with caution. Only the runtime is used: no
torch.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ogm_infer.geometry import GridSpec
from ogm_datasets.kitti import KittiDrive
from ogm_infer import MODES, Forecast, StreamConfig, StreamingPredictor

REPO = Path(__file__).resolve().parents[1]
# Footprint in the sensor frame: the Velodyne sits about 1.2 m behind the front of the car's
# middle on KITTI's car; only the part ahead of the sensor is inside the grid.
FOOTPRINT_AHEAD_M = 2.5
FOOTPRINT_HALF_WIDTH_M = 0.95


@dataclass(frozen=True)
class Candidate:
    name: str
    speed: float     # m/s
    yaw_rate: float  # rad/s

    def pose_at(self, t: float) -> tuple[float, float, float]:
        """Pose after ``t`` seconds in the frame of its start (x forward, y left)."""
        if abs(self.yaw_rate) < 1e-9:
            return self.speed * t, 0.0, 0.0
        r = self.speed / self.yaw_rate
        yaw = self.yaw_rate * t
        return r * math.sin(yaw), r * (1.0 - math.cos(yaw)), yaw


CANDIDATES = (
    Candidate("stop", 0.0, 0.0),
    Candidate("slow straight", 4.0, 0.0),
    Candidate("keep 10 m/s", 10.0, 0.0),
    Candidate("fast 15 m/s", 15.0, 0.0),
    Candidate("veer left", 8.0, 0.25),
    Candidate("veer right", 8.0, -0.25),
)


def footprint_cells(spec: GridSpec, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid cells under the footprint at pose (x, y, yaw) of the forecast's frame."""
    step = spec.resolution / 2.0
    u, v = np.meshgrid(np.arange(0.0, FOOTPRINT_AHEAD_M + 1e-9, step),
                       np.arange(-FOOTPRINT_HALF_WIDTH_M, FOOTPRINT_HALF_WIDTH_M + 1e-9, step))
    c, s = math.cos(yaw), math.sin(yaw)
    px, py = x + c * u - s * v, y + s * u + c * v
    row, col = spec.metric_to_cell(px.ravel(), py.ravel())
    inside = spec.contains(row, col)
    cells = np.unique(np.stack([row[inside], col[inside]]), axis=1)
    return cells[0], cells[1]


def check(f: Forecast, cand: Candidate, threshold: float) -> tuple[str, int]:
    """("safe" | "collision at +T s", number of footprint cells without evidence)."""
    unknown = 0
    for k, t in enumerate(f.timestamps):
        rows, cols = footprint_cells(f.spec, *cand.pose_at(float(t - f.t0_timestamp)))
        evid = ~f.no_evidence[rows, cols]
        unknown += int((~evid).sum())
        if (f.probs[k][rows, cols][evid] >= threshold).any():
            return f"collision at +{t - f.t0_timestamp:.1f} s", unknown
    return "safe", unknown


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir", default=None, help="export directory (default: the shipped model)")
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "data" / "kitti_raw")
    ap.add_argument("--date", default="2011_09_26")
    ap.add_argument("--drive", default="0013")
    ap.add_argument("--mode", default="exact", choices=MODES)
    ap.add_argument("--scans", type=int, default=30)
    ap.add_argument("--threshold", type=float, default=0.5)
    a = ap.parse_args(argv)

    drive = KittiDrive.open(a.kitti_root, a.date, a.drive)
    predictor = StreamingPredictor.from_export_dir(a.model_dir, config=StreamConfig(mode=a.mode))
    poses, stamps = drive.poses(), drive.timestamps
    for i in range(min(a.scans, drive.num_frames)):
        result = predictor.push(drive.scan(i), poses[i], stamps[i])
        if result.reset:
            print(f"scan {i}: stream restarted ({result.reason})")
        if result.forecast is None:
            print(f"scan {i}: warming up ({result.frames_seen} scans)")
            continue
        verdicts = [(c, *check(result.forecast, c, a.threshold)) for c in CANDIDATES]
        safe = [c.name for c, v, _ in verdicts if v == "safe"]
        print(f"scan {i} (t0 {stamps[i] - stamps[0]:.1f} s): safe: {', '.join(safe) or 'none'}")
        for c, v, unknown in verdicts:
            if v != "safe" or unknown:
                print(f"    {c.name:14s} {v:22s} {unknown} footprint cells without evidence")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
