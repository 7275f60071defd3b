"""Cheap proxies for choosing the streaming design: rolling heading-anchored frame
(whole-cell state shifts) against a trained-in state warp (bilinear resampling of the state).

    python scripts/measure_streaming_designs.py [--kitti-root ROOT] [--repeats 5] [--carry 20]

Measured on the real sample, one thread, CPU time (``time.process_time``) and wall time of the
median repeat:

1. **Grid building.** ``GridBuilder(points)`` (per-cell polar geometry cached, the sensor at the
   bottom middle) against ``GridBuilder.build(points, placement)`` into a rolling frame (the
   geometry recomputed for each scan's sensor pose), and that per-scan geometry alone, at
   256 x 0.2 m and 128 x 0.4 m.
2. **Carrying the state** from one scan to the next: the bilinear warp of every state tensor
   (:func:`warp_state` below, OpenCV, what the removed incremental mode did) against the whole-cell shift
   (``rolling.shift_state``), for the paper-size Diff.2 and the reduced one.
3. **What the carry does to the state.** The shipped model's real state after an init-phase
   over frames 0..9 is carried along the drive's true egomotion for up to ``--carry`` scans:
   resampled every scan (a chain of bilinear warps, what a trained-in warp would carry), against
   one bilinear warp straight to the last frame, and against whole-cell shifts in a rolling frame
   (whose chain is exact by construction: checked). Printed: relative RMS difference of the
   chain to the single warp, the chain's energy relative to it (blur loses energy), and a
   forward-and-back round trip against the original state.
4. **Sharing one warp between training and the runtime.** OpenCV's bilinear warp (fixed-point
   weights, 1/32 pixel) against torch's ``grid_sample`` (float weights, differentiable, what a
   training rollout would use) on the same state and transform: the largest difference, i.e.
   what "bit for bit" would have to close.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from ogm_datasets.kitti import KittiDrive
from ogm_infer.exported_model import ExportedModel
from ogm_infer.formulation import RollingConfig
from ogm_infer.geometry import GridSpec, Pose2D
from ogm_infer.rolling import cell_shift, make_anchor, shift_state
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig
from ogm_infer.step_loop import observe
from ogm_infer.warp import BILINEAR, frames_to_common_frame, pixel_map, warp_to_frame

REPO = Path(__file__).resolve().parents[1]


# The alternative measured here, the state warp the runtime no longer has (incremental mode).
def state_spec(spec: GridSpec, shape: tuple[int, int]) -> GridSpec:
    """The grid spec of a state tensor of ``shape``: the same area, coarser cells."""
    h, w = shape
    if spec.rows * w != spec.cols * h:
        raise ValueError(f"state {h}x{w} is not a uniform scaling of the {spec.rows}x{spec.cols} grid")
    return replace(spec, rows=h, cols=w, resolution=spec.resolution * spec.rows / h)


def warp_state(state: dict[str, np.ndarray], spec: GridSpec, src: Pose2D,
               dst: Pose2D) -> dict[str, np.ndarray]:
    """Bilinear warp of every ``(1, C, h, w)`` state tensor from ``src``'s frame into ``dst``'s,
    each at its own resolution; cells from outside the old grid get 0 (the zero state)."""
    return {k: warp_to_frame(a[0], state_spec(spec, a.shape[-2:]), src, dst, BILINEAR, 0.0)[None]
            for k, a in state.items()}


def timed(fn, repeats: int) -> tuple[float, float]:
    """Median (CPU ms, wall ms) of ``repeats`` calls."""
    cpu, wall = [], []
    for _ in range(repeats):
        c, w = time.process_time(), time.perf_counter()
        fn()
        cpu.append(1e3 * (time.process_time() - c))
        wall.append(1e3 * (time.perf_counter() - w))
    return statistics.median(cpu), statistics.median(wall)


def grid_building(drive: KittiDrive, repeats: int) -> None:
    print("1. grid building per scan (median CPU / wall ms, one thread)")
    poses = drive.poses()
    for spec in (GridSpec(), GridSpec.centered(128, 128, 0.4)):
        b = GridBuilder(spec, PreprocessConfig())
        rolling = RollingConfig()
        rows = []
        for j in (10, 30, 50):
            points, sensor = drive.scan(j), poses[j]
            # An anchor 8 degrees and a few metres off, as between re-anchors.
            a = make_anchor(Pose2D(poses[j - 5].x, poses[j - 5].y, poses[j - 5].yaw +
                                   math.radians(8)), spec, rolling)
            pl = a.placement(sensor, a.cell_of(sensor), rolling.stride_cells)
            rows.append((timed(lambda: b(points), repeats), timed(lambda: b.build(points, pl), repeats),
                         timed(lambda: b.geometry(pl), repeats)))
        med = [tuple(statistics.median(r[k][i] for r in rows) for i in (0, 1)) for k in range(3)]
        print(f"   {spec.rows}x{spec.cols} @ {spec.resolution} m: cached geometry "
              f"{med[0][0]:.1f} / {med[0][1]:.1f}; rolling frame {med[1][0]:.1f} / {med[1][1]:.1f}; "
              f"of which per-scan geometry {med[2][0]:.1f} / {med[2][1]:.1f}")


def state_carry_cost(repeats: int) -> None:
    print("2. carrying the state one scan (median CPU / wall ms)")
    rng = np.random.default_rng(0)
    for label, spec, core, cls in (("paper Diff.2 256x256", GridSpec(), 32, 16),
                                   ("reduced Diff.2 128x128", GridSpec.centered(128, 128, 0.4), 16, 8)):
        H, W = spec.shape
        state = {f"diff_learner/{p}_{k}": rng.normal(size=(1, core, H // 4, W // 4)).astype(np.float32)
                 for k in range(4) for p in "hc"}
        state.update({f"classifier/{p}_0": rng.normal(size=(1, cls, H, W)).astype(np.float32)
                      for p in "hc"})
        src, dst = Pose2D(0, 0, 0), Pose2D(1.1, 0.05, math.radians(1.5))
        w = timed(lambda: warp_state(state, spec, src, dst), repeats)
        s = timed(lambda: shift_state(state, spec.shape, 4, 0), repeats)
        print(f"   {label}: bilinear warp {w[0]:.2f} / {w[1]:.2f}; whole-cell shift "
              f"{s[0]:.2f} / {s[1]:.2f}")


def carried_state(drive: KittiDrive, carry: int) -> dict[str, np.ndarray]:
    print("3. the shipped model's state carried along the real drive's egomotion")
    model = ExportedModel.load(None)
    spec = model.spec
    b = GridBuilder(spec, model.preprocess)
    poses = drive.poses()
    frames = [b(drive.scan(j)) for j in range(10)]
    occ, vis = frames_to_common_frame(frames, poses[:10], poses[9], spec)
    last, _ = observe(model, (occ & vis).astype(np.float32)[None], model.zero_state(1))
    state0 = last.state
    rolling = RollingConfig()
    anchor = make_anchor(poses[9], spec, rolling)
    c0 = anchor.cell_of(poses[9])

    def rel(a: dict, ref: dict, mask_of) -> tuple[float, float]:
        num = den = ea = 0.0
        for k in ref:
            m = mask_of(k)
            num += float(((a[k] - ref[k]) ** 2 * m).sum())
            den += float((ref[k] ** 2 * m).sum())
            ea += float((a[k] ** 2 * m).sum())
        return math.sqrt(num / den), ea / den

    def inside(src: Pose2D, dst: Pose2D):
        """Per tensor: cells of dst whose bilinear footprint lies inside src's grid."""
        def mask(k: str) -> np.ndarray:
            s = state_spec(spec, state0[k].shape[-2:])
            ones = np.ones(s.shape, np.float32)
            M = pixel_map(s, src, dst)
            w = cv2.warpAffine(ones, M, (s.cols, s.rows), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            return (w > 0.999).astype(np.float32)
        return mask

    out = {}
    for k_scans in sorted({5, 10, carry}):
        chain = state0
        for j in range(10, 10 + k_scans):
            chain = warp_state(chain, spec, poses[j - 1], poses[j])
        end = poses[9 + k_scans]
        single = warp_state(state0, spec, poses[9], end)
        err, energy = rel(chain, single, inside(poses[9], end))
        back = chain
        for j in range(9 + k_scans, 9, -1):
            back = warp_state(back, spec, poses[j], poses[j - 1])
        trip, _ = rel(back, state0, inside(end, poses[9]))
        # Rolling frame: shifts scan by scan against one shift straight to the last cell.
        s_chain, cell = state0, c0
        for j in range(10, 10 + k_scans):
            nxt = anchor.cell_of(poses[j])
            s_chain = shift_state(s_chain, spec.shape, *cell_shift(cell, nxt, rolling.stride_cells))
            cell = nxt
        s_one = shift_state(state0, spec.shape, *cell_shift(c0, cell, rolling.stride_cells))
        exact = all(np.array_equal(s_chain[k], s_one[k]) for k in s_one)
        moved = math.hypot(end.x - poses[9].x, end.y - poses[9].y)
        print(f"   {k_scans:2d} scans ({moved:5.1f} m, {math.degrees(end.yaw - poses[9].yaw):+.1f} deg): "
              f"bilinear chain vs one warp: rel. RMS diff {err:.3f}, energy {energy:.3f}; round "
              f"trip vs start: rel. RMS diff {trip:.3f}; whole-cell chain == one shift: {exact}")
        out[k_scans] = {"chain_vs_single": err, "energy": energy, "round_trip": trip,
                        "shift_chain_exact": exact}
    return state0


def shared_warp(state: dict[str, np.ndarray]) -> None:
    print("4. OpenCV bilinear warp vs torch grid_sample on the same state and transform")
    try:
        import torch
        import torch.nn.functional as F
    except ImportError:
        print("   (torch not installed)")
        return
    spec = GridSpec()
    src, dst = Pose2D(0, 0, 0), Pose2D(1.13, 0.07, math.radians(1.7))
    worst = 0.0
    scale = 0.0
    for k, a in state.items():
        s = state_spec(spec, a.shape[-2:])
        cv = warp_state({k: a}, spec, src, dst)[k]
        M = pixel_map(s, src, dst)       # destination pixel -> source pixel
        v, u = np.meshgrid(np.arange(s.rows), np.arange(s.cols), indexing="ij")
        su = M[0, 0] * u + M[0, 1] * v + M[0, 2]
        sv = M[1, 0] * u + M[1, 1] * v + M[1, 2]
        grid = np.stack([(su + 0.5) / s.cols * 2 - 1, (sv + 0.5) / s.rows * 2 - 1], -1)
        ts = F.grid_sample(torch.from_numpy(a), torch.from_numpy(grid[None]).float(),
                           mode="bilinear", padding_mode="zeros", align_corners=False).numpy()
        worst = max(worst, float(np.abs(cv - ts).max()))
        scale = max(scale, float(np.abs(a).max()))
    print(f"   largest |difference| {worst:.2e} for states up to {scale:.2f} in magnitude")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "data" / "kitti_raw")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--carry", type=int, default=20)
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    drive = KittiDrive.open(a.kitti_root, "2011_09_26", "0013")
    grid_building(drive, a.repeats)
    state_carry_cost(a.repeats)
    state = carried_state(drive, a.carry)
    shared_warp(state)
    return 0


if __name__ == "__main__":
    sys.exit(main())
