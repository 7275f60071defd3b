"""Non-learned predictors that every model is scored against (numpy and OpenCV only).

Both take only the observed grids ``x_1..x_tau_I`` (the model input encoding, ``occupied &
visible`` as float, in the frame of ``t0``), so they cannot see the future, and return what a
rollout returns: probabilities for target frames ``2..tau_I + tau_P``, the prediction of frame
``k + 1`` being made from grids up to ``x_k`` (init-phase: one step ahead of each observed grid;
prediction phase: ``n = k + 1 - tau_I`` steps ahead of the last observed grid).
"""

from __future__ import annotations

import numpy as np

from ..features import FarnebackParams, farneback_flow


def _check_observed(observed: np.ndarray, tau_p: int) -> np.ndarray:
    observed = np.asarray(observed, dtype=np.float32)
    if observed.ndim != 3 or len(observed) < 1:
        raise ValueError(f"observed grids must be (tau_I >= 1, H, W), got shape {observed.shape}")
    if tau_p < 1:
        raise ValueError(f"tau_p must be at least 1, got {tau_p}")
    return observed


def persistence(observed: np.ndarray, tau_p: int) -> np.ndarray:
    """The last observed grid held constant: frame ``k + 1`` is predicted as ``x_min(k, tau_I)``.

    Returns ``(tau_I + tau_p - 1, H, W)`` float32 grids for frames ``2..tau_I + tau_p``."""
    observed = _check_observed(observed, tau_p)
    held = np.repeat(observed[-1:], tau_p - 1, axis=0)
    return np.ascontiguousarray(np.concatenate([observed, held]), dtype=np.float32)


def advect(grid: np.ndarray, flow: np.ndarray, steps: float) -> np.ndarray:
    """Move every cell of ``grid`` forward by ``steps`` frames of its own per-frame velocity
    ``flow`` ((2, H, W), cells, channel 0 along columns), splatting its value bilinearly onto the
    four cells around its destination; overlapping contributions add up to at most 1, and cells
    nothing lands on are 0 (free or unknown, like the model input encoding).

    Forward splatting, not backward sampling (``cv2.remap``): backward sampling looks up the
    flow where a cell lands, and the Farneback flow of a sparse grid is zero a few cells ahead
    of a moving object, so a remapped object stops (and fades) once it has moved past the flow's
    support, typically after 4 to 6 frames."""
    if steps < 0:
        raise ValueError(f"advect needs a non-negative number of steps, got {steps}")
    H, W = grid.shape
    rows, cols = np.nonzero(grid > 0)
    value = grid[rows, cols].astype(np.float64)
    tu = cols + steps * flow[0, rows, cols].astype(np.float64)
    tv = rows + steps * flow[1, rows, cols].astype(np.float64)
    u0, v0 = np.floor(tu), np.floor(tv)
    a, b = tu - u0, tv - v0
    u0, v0 = u0.astype(np.int64), v0.astype(np.int64)
    out = np.zeros(H * W)
    for du, dv, weight in ((0, 0, (1 - a) * (1 - b)), (1, 0, a * (1 - b)),
                           (0, 1, (1 - a) * b), (1, 1, a * b)):
        uu, vv = u0 + du, v0 + dv
        inside = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
        out += np.bincount(vv[inside] * W + uu[inside], weights=(value * weight)[inside],
                           minlength=H * W)
    return np.clip(out.reshape(H, W), 0.0, 1.0).astype(np.float32)


def constant_velocity(observed: np.ndarray, tau_p: int,
                      params: FarnebackParams = FarnebackParams()) -> np.ndarray:
    """Constant-velocity extrapolation of the last Farneback flow.

    Frame ``k + 1`` (init-phase) is ``x_k`` advected one step by the flow from ``x_{k-1}`` to
    ``x_k`` (zero flow at ``k = 1``, i.e. persistence); prediction frame ``tau_I + n`` is
    ``x_tau_I`` moved ``n`` frames by the flow from ``x_{tau_I - 1}`` to ``x_tau_I``, in one
    displacement (not ``n`` chained ones, whose interpolation would blur the grid away).

    Returns ``(tau_I + tau_p - 1, H, W)`` float32 grids for frames ``2..tau_I + tau_p``."""
    observed = _check_observed(observed, tau_p)
    out = [observed[0]]
    flow = None
    for k in range(1, len(observed)):
        flow = farneback_flow(observed[k - 1], observed[k], params)
        out.append(advect(observed[k], flow, 1))
    last = observed[-1]
    for n in range(2, tau_p + 1):
        out.append(last if flow is None else advect(last, flow, n))
    return np.ascontiguousarray(np.stack(out), dtype=np.float32)
