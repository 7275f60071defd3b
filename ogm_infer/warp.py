"""Egomotion compensation: resample a grid from the frame it was built in into another frame.

Each grid is warped once, directly from its own frame into the target frame (never re-warped
through intermediate frames), so interpolation error does not accumulate. The transform is built
from :mod:`ogm_infer.geometry` alone, which puts the rotation centre at the sensor (the middle of
the grid's bottom edge for the default spec), not at the image centre.
"""

from __future__ import annotations

import cv2
import numpy as np

from .geometry import GridSpec, Pose2D, relative_transform
from .scan_to_grid import GridFrame

NEAREST = cv2.INTER_NEAREST
BILINEAR = cv2.INTER_LINEAR


def pixel_map(spec: GridSpec, src_pose: Pose2D, dst_pose: Pose2D) -> np.ndarray:
    """2x3 affine taking a destination pixel (u, v) to the source pixel it samples.

    The destination is the frame of ``dst_pose``; the source grid was built at ``src_pose``.
    """
    T_src_dst = relative_transform(src_pose, dst_pose)
    M = spec.pixel_from_metric() @ T_src_dst @ spec.metric_from_pixel()
    return M[:2].astype(np.float64)


def warp_to_frame(grid: np.ndarray, spec: GridSpec, src_pose: Pose2D, dst_pose: Pose2D,
                  interpolation: int = NEAREST, border_value: float = 0.0) -> np.ndarray:
    """Resample ``grid`` (``(H, W)`` or ``(C, H, W)``) built at ``src_pose`` into ``dst_pose``'s frame.

    Use ``NEAREST`` for occupancy and visibility masks and ``BILINEAR`` for probabilities. Cells that map outside the source grid get ``border_value`` (0: for
    visibility that means unknown).
    """
    if grid.shape[-2:] != spec.shape or grid.ndim not in (2, 3):
        raise ValueError(f"grid shape {grid.shape} does not match GridSpec {spec.shape}")
    M = pixel_map(spec, src_pose, dst_pose)
    if grid.ndim == 2:
        return _warp(grid, M, spec, interpolation, border_value)
    # One channel at a time into one output: OpenCV's interleaved multi-channel path (channels
    # last) rounds bilinear weights differently for more than 4 channels, so it is not used.
    out = np.empty_like(grid)
    for c in range(len(grid)):
        _warp(grid[c], M, spec, interpolation, border_value, out=out[c])
    return out


def _warp(grid: np.ndarray, M: np.ndarray, spec: GridSpec, interpolation: int,
          border_value: float, out: np.ndarray | None = None) -> np.ndarray:
    """One channel; written into ``out`` (a contiguous ``(H, W)`` of the grid's dtype) if given."""
    src = grid.view(np.uint8) if grid.dtype == bool else grid
    dst = None if out is None else (out.view(np.uint8) if out.dtype == bool else out)
    res = cv2.warpAffine(src, M, (spec.cols, spec.rows), dst=dst,
                         flags=interpolation | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=float(border_value))
    if out is not None:
        return out
    return res.view(bool) if grid.dtype == bool else res


def warp_sequence(grids: np.ndarray, spec: GridSpec, poses: list[Pose2D], dst_pose: Pose2D,
                  interpolation: int = NEAREST, border_value: float = 0.0) -> np.ndarray:
    """Warp a ``(T, H, W)`` stack, grid ``t`` built at ``poses[t]``, into ``dst_pose``'s frame."""
    if len(poses) != len(grids):
        raise ValueError(f"{len(grids)} grids but {len(poses)} poses")
    return np.stack([warp_to_frame(g, spec, p, dst_pose, interpolation, border_value)
                     for g, p in zip(grids, poses)])


def frames_to_common_frame(frames: list[GridFrame], poses: list[Pose2D], t0_pose: Pose2D,
                           spec: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """Warp each frame's grid, built at ``poses[t]``, once into ``t0_pose``'s frame.

    Returns ``(occupied, visible)``, each ``(T, H, W)`` bool. Cells that come from outside a
    frame's grid are unknown (not visible, not occupied)."""
    if len(frames) != len(poses):
        raise ValueError(f"{len(frames)} grid frames but {len(poses)} poses")
    if not frames:
        raise ValueError("frames_to_common_frame needs at least one frame")
    # Both masks in one uint8 (bit 0 occupied & visible, bit 1 visible): nearest-neighbour
    # sampling moves whole cells, so one warp per frame gives exactly the two warps' result.
    packed = np.empty((len(frames), *spec.shape), dtype=np.uint8)
    for t, (frame, pose) in enumerate(zip(frames, poses)):
        bits = (frame.occupied & frame.visible).view(np.uint8) | (frame.visible.view(np.uint8) << 1)
        packed[t] = _warp(bits, pixel_map(spec, pose, t0_pose), spec, NEAREST, 0.0)
    return (packed & 1).view(bool), (packed >> 1).view(bool)
