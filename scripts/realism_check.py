#!/usr/bin/env python
"""Compare simulated drives with the real KITTI sample, scans and grids side by side.

Both go through the same path: :class:`ogm_infer.data.kitti.KittiDrive` reads the files,
:class:`ogm_infer.scan_to_grid.GridBuilder` builds the grids, :func:`ogm_infer.warp.warp_to_frame`
compensates egomotion. The real sample's scans lack the points behind the car (x < -5 m), so
the simulated scans get the same cut first. Prints a Markdown table.

    python scripts/realism_check.py                      # simulates 3 drives x 60 frames first
    python scripts/realism_check.py --sim-root /work/data/synth   # or reads existing drives
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ogm_infer.geometry import GridSpec
from ogm_infer.data.kitti import KittiDrive, find_drives
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig
from ogm_infer.data.sim.drive import SimConfig, simulate_drive
from ogm_infer.warp import NEAREST, warp_to_frame

REPO = Path(__file__).resolve().parents[1]
REAL_CUT_X = -5.0
RANGE_BINS = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, np.inf)


@dataclass
class Stats:
    points: list[int] = field(default_factory=list)
    ranges: np.ndarray = field(default_factory=lambda: np.zeros(len(RANGE_BINS) - 1))
    occupied: list[float] = field(default_factory=list)
    visible: list[float] = field(default_factory=list)
    occupied_of_visible: list[float] = field(default_factory=list)
    changed: list[float] = field(default_factory=list)
    frames: int = 0


def collect(drives: list[Path], cut: bool, spec: GridSpec, config: PreprocessConfig,
            max_frames: int | None) -> Stats:
    st = Stats()
    builder = GridBuilder(spec, config)
    for path in drives:
        drive = KittiDrive(path)
        poses = drive.poses()
        prev = None
        n = drive.num_frames if max_frames is None else min(max_frames, drive.num_frames)
        for i in range(n):
            pts = drive.scan(i)
            if cut:
                pts = pts[pts[:, 0] >= REAL_CUT_X]
            st.points.append(len(pts))
            r = np.linalg.norm(pts[:, :3], axis=1)
            st.ranges += np.histogram(r, bins=RANGE_BINS)[0]
            g = builder(pts)
            st.occupied.append(float(g.occupied.mean()))
            st.visible.append(float(g.visible.mean()))
            st.occupied_of_visible.append(float(g.occupied.sum() / max(g.visible.sum(), 1)))
            if prev is not None:
                p_occ = warp_to_frame(prev[0].occupied, spec, prev[1], poses[i], NEAREST)
                p_vis = warp_to_frame(prev[0].visible, spec, prev[1], poses[i], NEAREST)
                both = p_vis & g.visible
                st.changed.append(float((p_occ != g.occupied)[both].mean()) if both.any() else 0.0)
            prev = (g, poses[i])
            st.frames += 1
    return st


def _ms(v: list[float], scale: float = 1.0, digits: int = 1) -> str:
    a = np.asarray(v, dtype=np.float64) * scale
    return f"{a.mean():.{digits}f} ± {a.std():.{digits}f}" if len(a) else "n/a"


def table(real: Stats, sim: Stats) -> str:
    rows = [("frames", str(real.frames), str(sim.frames)),
            ("points per scan (x >= -5 m)", _ms(real.points, digits=0), _ms(sim.points, digits=0))]
    for k in range(len(RANGE_BINS) - 1):
        lo, hi = RANGE_BINS[k], RANGE_BINS[k + 1]
        label = f"range {lo:.0f}-{hi:.0f} m (% of points)" if np.isfinite(hi) else f"range > {lo:.0f} m (% of points)"
        rows.append((label, f"{100 * real.ranges[k] / real.ranges.sum():.1f}",
                     f"{100 * sim.ranges[k] / sim.ranges.sum():.1f}"))
    rows += [("cells occupied (% of grid)", _ms(real.occupied, 100, 2), _ms(sim.occupied, 100, 2)),
             ("cells visible (% of grid)", _ms(real.visible, 100, 1), _ms(sim.visible, 100, 1)),
             ("occupied among visible (%)", _ms(real.occupied_of_visible, 100, 2),
              _ms(sim.occupied_of_visible, 100, 2)),
             ("cells changing between consecutive warped grids (% of cells visible in both)",
              _ms(real.changed, 100, 2), _ms(sim.changed, 100, 2))]
    out = ["| measure | real KITTI sample | simulated |", "|---|---|---|"]
    out += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "data" / "kitti_raw")
    ap.add_argument("--sim-root", type=Path, default=None,
                    help="existing simulated drives (default: simulate --drives x --frames first)")
    ap.add_argument("--drives", type=int, default=3)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-frames", type=int, default=None, help="per drive, for both sides")
    args = ap.parse_args(argv)

    spec, config = GridSpec(), PreprocessConfig()
    real = collect(find_drives(args.kitti_root), False, spec, config, args.max_frames)
    if args.sim_root is not None:
        sim = collect(find_drives(args.sim_root), True, spec, config, args.max_frames)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            cfg = SimConfig(frames=args.frames)
            for d in range(1, args.drives + 1):
                simulate_drive(cfg, args.seed, d, tmp)
            sim = collect(find_drives(tmp), True, spec, config, args.max_frames)
    print(table(real, sim))
    return 0


if __name__ == "__main__":
    sys.exit(main())
