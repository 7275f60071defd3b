"""Compare simulated drives with the real KITTI sample, scans and grids side by side.

Both go through the same path: :class:`ogm_datasets.kitti.KittiDrive` reads the files,
:class:`ogm_infer.scan_to_grid.GridBuilder` builds the grids, :func:`ogm_infer.warp.warp_to_frame`
compensates egomotion. The real sample's scans lack the points behind the car (x < -5 m), so
the simulated scans get the same cut first. Prints a Markdown table: per measure the real and
the simulated value (mean ± standard deviation over frames where there is one), their ratio
with a 95 % interval from resampling the simulated drives, and whether the ratio lies within
``--tolerance`` of 1 (the goal applies to measures whose real value exceeds 1, in their units).

    ogm-prepare realism --kitti-root ROOT                 # simulates 3 drives x 60 frames first
    ogm-prepare realism --kitti-root ROOT --sim-root /work/data/synth   # or reads existing drives
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from ogm_infer.geometry import GridSpec
from ogm_datasets.kitti import KittiDrive, find_drives
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig
from ogm_datasets.sim.drive import SIMULATOR_VERSION, SimConfig, simulate_drive
from ogm_infer.warp import NEAREST, warp_to_frame

REAL_CUT_X = -5.0
RANGE_BINS = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, np.inf)
BOOTSTRAP = 2000


@dataclass
class Stats:
    """Per-frame figures; ``drive`` numbers each frame's drive (for resampling drives)."""

    points: list[int] = field(default_factory=list)
    ranges: list[np.ndarray] = field(default_factory=list)       # per frame, points per bin
    occupied: list[float] = field(default_factory=list)
    visible: list[float] = field(default_factory=list)
    occupied_of_visible: list[float] = field(default_factory=list)
    changed: list[float] = field(default_factory=list)
    drive: list[int] = field(default_factory=list)
    changed_drive: list[int] = field(default_factory=list)
    frames: int = 0


def collect(drives: list[Path], cut: bool, spec: GridSpec, config: PreprocessConfig,
            max_frames: int | None, progress: bool = False) -> Stats:
    st = Stats()
    builder = GridBuilder(spec, config)
    for k, path in enumerate(tqdm(drives, desc="grids", unit="drive", disable=not progress)):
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
            st.ranges.append(np.histogram(r, bins=RANGE_BINS)[0])
            g = builder(pts)
            st.occupied.append(float(g.occupied.mean()))
            st.visible.append(float(g.visible.mean()))
            st.occupied_of_visible.append(float(g.occupied.sum() / max(g.visible.sum(), 1)))
            st.drive.append(k)
            if prev is not None:
                p_occ = warp_to_frame(prev[0].occupied, spec, prev[1], poses[i], NEAREST)
                p_vis = warp_to_frame(prev[0].visible, spec, prev[1], poses[i], NEAREST)
                both = p_vis & g.visible
                st.changed.append(float((p_occ != g.occupied)[both].mean()) if both.any() else 0.0)
                st.changed_drive.append(k)
            prev = (g, poses[i])
            st.frames += 1
    return st


@dataclass(frozen=True)
class Measure:
    """One row: ``values`` gives a figure per frame (or per pair of frames) with ``spread`` (shown
    as mean ± sd), or ``None`` for a share pooled over all points; ``mean`` gives the figure
    with each frame weighted (resampled drives weigh their frames by how often they were drawn)."""

    label: str
    scale: float
    digits: int
    values: Callable[[Stats], np.ndarray] | None
    mean: Callable[[Stats, np.ndarray, np.ndarray], float]


def _per_frame(label: str, attr: str, digits: int, pairs: bool = False) -> Measure:
    def mean(st: Stats, w: np.ndarray, w_pairs: np.ndarray) -> float:
        return float(np.average(np.asarray(getattr(st, attr), dtype=np.float64),
                                weights=w_pairs if pairs else w))
    scale = 1.0 if attr == "points" else 100.0
    return Measure(label, scale, digits, lambda st: np.asarray(getattr(st, attr), dtype=np.float64), mean)


def _range_share(k: int) -> Measure:
    lo, hi = RANGE_BINS[k], RANGE_BINS[k + 1]
    label = (f"range {lo:.0f}-{hi:.0f} m (% of points)" if np.isfinite(hi)
             else f"range > {lo:.0f} m (% of points)")

    def mean(st: Stats, w: np.ndarray, w_pairs: np.ndarray) -> float:
        h = (np.asarray(st.ranges, dtype=np.float64) * w[:, None]).sum(axis=0)
        return float(h[k] / max(h.sum(), 1.0))
    return Measure(label, 100.0, 1, None, mean)


MEASURES = ([_per_frame("points per scan (x >= -5 m)", "points", 0)]
            + [_range_share(k) for k in range(len(RANGE_BINS) - 1)]
            + [_per_frame("cells occupied (% of grid)", "occupied", 2),
               _per_frame("cells visible (% of grid)", "visible", 1),
               _per_frame("occupied among visible (%)", "occupied_of_visible", 2),
               _per_frame("cells changing between consecutive warped grids "
                          "(% of cells visible in both)", "changed", 2, pairs=True)])


def _shown(m: Measure, st: Stats) -> str:
    if m.values is None:
        w = np.ones(len(st.drive))
        return f"{m.scale * m.mean(st, w, np.ones(len(st.changed_drive))):.{m.digits}f}"
    a = m.values(st) * m.scale
    return f"{a.mean():.{m.digits}f} ± {a.std():.{m.digits}f}" if len(a) else "n/a"


def table(real: Stats, sim: Stats, tolerance: float = 0.2, seed: int = 0) -> str:
    """The Markdown table. The ratio's interval resamples the simulated drives with replacement
    (:data:`BOOTSTRAP` times): the drives differ far more than the frames of one drive do."""
    rng = np.random.default_rng(seed)
    drive, pair_drive = np.asarray(sim.drive), np.asarray(sim.changed_drive)
    n = int(drive.max()) + 1 if len(drive) else 0
    draws = [np.bincount(rng.integers(0, n, n), minlength=n).astype(np.float64)
             for _ in range(BOOTSTRAP)]
    out = ["| measure | real KITTI sample | simulated | simulated / real (95 % interval) | "
           f"within {100 * tolerance:.0f} % |", "|---|---|---|---|---|",
           f"| frames | {real.frames} | {sim.frames} | | |"]
    for m in MEASURES:
        real_mean = m.mean(real, np.ones(len(real.drive)), np.ones(len(real.changed_drive)))
        ratio = verdict = ""
        if n and real_mean * m.scale >= 0.1:        # no ratio to a real value of about zero
            r = m.mean(sim, np.ones(len(drive)), np.ones(len(pair_drive))) / real_mean
            boot = [m.mean(sim, w[drive], w[pair_drive]) / real_mean for w in draws
                    if w[drive].sum() > 0 and w[pair_drive].sum() > 0]
            lo, hi = np.percentile(boot, [2.5, 97.5])
            ratio = f"{r:.2f} [{lo:.2f}, {hi:.2f}]"
            if real_mean * m.scale > 1.0:
                verdict = "yes" if abs(r - 1.0) <= tolerance else "**no**"
        out.append(f"| {m.label} | {_shown(m, real)} | {_shown(m, sim)} | {ratio} | {verdict} |")
    return "\n".join(out)


def _panel(path: Path, frame: int, cut: bool, spec: GridSpec, config: PreprocessConfig) -> np.ndarray:
    """One frame's grid as an image, forward up: visible free white, unknown grey, occupied
    black; cells that changed since the previous frame (warped) green (appeared) or red (gone)."""
    drive = KittiDrive(path)
    builder = GridBuilder(spec, config)
    poses = drive.poses()
    grids = []
    for i in (frame - 1, frame):
        pts = drive.scan(i)
        grids.append(builder(pts[pts[:, 0] >= REAL_CUT_X] if cut else pts))
    before = warp_to_frame(grids[0].occupied, spec, poses[frame - 1], poses[frame], NEAREST)
    seen = warp_to_frame(grids[0].visible, spec, poses[frame - 1], poses[frame], NEAREST)
    now = grids[1]
    img = np.full(spec.shape + (3,), 90, np.uint8)
    img[now.visible] = 255
    img[now.occupied] = 0
    both = seen & now.visible
    img[both & now.occupied & ~before] = (0, 170, 0)
    img[both & before & ~now.occupied] = (0, 0, 230)
    return img


def write_png(out: Path, real_drive: Path, sim_drives: list[Path], spec: GridSpec,
              config: PreprocessConfig, frame: int = 20) -> None:
    """The real sample's frame beside the same frame of up to three simulated drives."""
    import cv2

    panels = [_panel(real_drive, frame, False, spec, config)]
    panels += [_panel(p, frame, True, spec, config) for p in sim_drives[:3]]
    for p, label in zip(panels, ["real KITTI"] + [f"simulated {k + 1}" for k in range(3)]):
        cv2.rectangle(p, (0, 0), (8 + 8 * len(label), 20), (255, 255, 255), -1)
        cv2.putText(p, label, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    gap = np.full((spec.rows, 6, 3), 255, np.uint8)
    row = np.concatenate([x for p in panels for x in (p, gap)][:-1], axis=1)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), row, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def register(subparsers: argparse._SubParsersAction) -> None:
    ap = subparsers.add_parser("realism", help="simulated drives beside the real KITTI sample",
                               description=__doc__.split("\n\n")[0])
    ap.add_argument("--kitti-root", type=Path, required=True,
                    help="the real sample: folder holding the <date> folders")
    ap.add_argument("--sim-root", type=Path, default=None,
                    help="existing simulated drives (default: simulate --drives x --frames first)")
    ap.add_argument("--drives", type=int, default=3)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-frames", type=int, default=None, help="per drive, for both sides")
    ap.add_argument("--tolerance", type=float, default=0.2, help="relative (default %(default)s)")
    ap.add_argument("--png", type=Path, default=None,
                    help="also write the real sample's frame 20 beside three simulated drives'")
    ap.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:

    spec, config = GridSpec(), PreprocessConfig()
    real = collect(find_drives(args.kitti_root), False, spec, config, args.max_frames)
    if args.sim_root is not None:
        sim = collect(find_drives(args.sim_root), True, spec, config, args.max_frames, progress=True)
        if args.png is not None:
            write_png(args.png, find_drives(args.kitti_root)[0], find_drives(args.sim_root), spec, config)
        source = f"drives in {args.sim_root}"
    else:
        with tempfile.TemporaryDirectory() as tmp:
            cfg = SimConfig(frames=args.frames)
            with tqdm(total=args.drives * args.frames, desc="simulate", unit="frame") as bar:
                for d in range(1, args.drives + 1):
                    simulate_drive(cfg, args.seed, d, tmp, on_frame=lambda _f: bar.update(1))
            sim = collect(find_drives(tmp), True, spec, config, args.max_frames, progress=True)
            if args.png is not None:
                write_png(args.png, find_drives(args.kitti_root)[0], find_drives(tmp), spec, config)
        source = (f"simulator version {SIMULATOR_VERSION}, seed {args.seed}, "
                  f"{args.drives} drives x {args.frames} frames")
    print(f"Simulated: {source}.\n")
    print(table(real, sim, args.tolerance))
    return 0
