"""Motion features of the paper's extended architectures, shared by training and the runtime.

Both functions take two consecutive grids already in a common frame, occupancy probabilities in
[0, 1] (observed grids are 0/1, fed-back predictions are floats), and return a ``(2, H, W)``
float32 array. At the first step of a sequence there is no previous grid: use
:func:`zero_features`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .config_dict import DictConfig
KINDS = ("none", "farneback", "diff")


@dataclass(frozen=True)
class FarnebackParams(DictConfig):
    """Arguments of ``cv2.calcOpticalFlowFarneback`` (OpenCV's names), fixed at training time.

    The grids are converted with ``uint8(round(255 * p))`` first. The flow is returned in cells
    per frame, channel 0 along columns (+u, towards the right of the car), channel 1 along rows
    (+v, towards the car).
    """

    pyr_scale: float = 0.5
    levels: int = 3
    winsize: int = 15
    iterations: int = 3
    poly_n: int = 5
    poly_sigma: float = 1.2
    flags: int = 0


def _check_pair(prev: np.ndarray, curr: np.ndarray) -> None:
    if prev.shape != curr.shape or prev.ndim != 2:
        raise ValueError(f"features need two (H, W) grids of one shape, got {prev.shape} and {curr.shape}")


def two_channel_difference(prev: np.ndarray, curr: np.ndarray,
                           out: np.ndarray | None = None) -> np.ndarray:
    """Channel 0: positive part of ``curr - prev`` (cells becoming occupied); channel 1: magnitude
    of its negative part (cells becoming free). Written into ``out`` (``(2, H, W)`` float32)
    when given."""
    _check_pair(prev, curr)
    # In place in the output: three passes over memory instead of seven, the same arithmetic.
    if out is None:
        out = np.empty((2, *curr.shape), dtype=np.float32)
    np.subtract(curr, prev, out=out[0], dtype=np.float32)
    np.negative(out[0], out=out[1])
    np.maximum(out, 0.0, out=out)
    return out


def to_uint8(grid: np.ndarray) -> np.ndarray:
    return np.rint(np.clip(grid, 0.0, 1.0) * 255.0).astype(np.uint8)


def farneback_flow(prev: np.ndarray, curr: np.ndarray,
                   params: FarnebackParams = FarnebackParams()) -> np.ndarray:
    """Dense Farneback optical flow from ``prev`` to ``curr``, ``(2, H, W)`` cells per frame."""
    return np.ascontiguousarray(farneback_flow_hw2(prev, curr, params).transpose(2, 0, 1))


def farneback_flow_hw2(prev: np.ndarray, curr: np.ndarray,
                       params: FarnebackParams = FarnebackParams()) -> np.ndarray:
    """:func:`farneback_flow` in OpenCV's own layout, ``(H, W, 2)`` float32: for a caller that
    reads the flow at a few cells only (constant velocity's occupied cells) and so needs no
    channels-first copy of it."""
    _check_pair(prev, curr)
    return cv2.calcOpticalFlowFarneback(
        to_uint8(prev), to_uint8(curr), None, params.pyr_scale, params.levels, params.winsize,
        params.iterations, params.poly_n, params.poly_sigma, params.flags)


def zero_features(shape: tuple[int, int]) -> np.ndarray:
    return np.zeros((2, *shape), dtype=np.float32)


def batch_motion_features(kind: str, prev: np.ndarray | Sequence[np.ndarray | None] | None,
                          curr: np.ndarray, farneback: FarnebackParams = FarnebackParams()
                          ) -> np.ndarray | None:
    """:func:`motion_features` for a batch: ``curr`` ``(N, H, W)`` -> ``(N, 2, H, W)`` (None for
    ``kind="none"``). ``prev`` is ``(N, H, W)``, None at a sequence start, or one previous grid
    or None per sample (streams at different points of their sequence)."""
    if kind == "none":
        return None
    prevs = [None] * curr.shape[0] if prev is None else prev
    if len(prevs) != curr.shape[0]:
        raise ValueError(f"{len(prevs)} previous grids for a batch of {curr.shape[0]}")
    # Each sample's features straight into the batch: no per-step stack copy of the whole batch.
    out = np.empty((curr.shape[0], 2, *curr.shape[1:]), dtype=np.float32)
    for i in range(curr.shape[0]):
        motion_features(kind, prevs[i], curr[i], farneback, out=out[i])
    return out


def motion_features(kind: str, prev: np.ndarray | None, curr: np.ndarray,
                    farneback: FarnebackParams = FarnebackParams(),
                    out: np.ndarray | None = None) -> np.ndarray | None:
    """The features a model configured with ``kind`` ("none", "farneback", "diff") needs at a step
    whose previous input grid is ``prev`` (None at the first step) and current input is ``curr``;
    written into ``out`` (``(2, H, W)`` float32) when given."""
    if kind == "none":
        return None
    if kind == "diff" and prev is not None:
        return two_channel_difference(prev, curr, out=out)
    if prev is None:
        features = zero_features(curr.shape)
    elif kind == "farneback":
        features = farneback_flow(prev, curr, farneback)
    else:
        raise ValueError(f"unknown motion feature kind {kind!r}; expected one of {KINDS}")
    if out is None:
        return features
    out[...] = features
    return out
