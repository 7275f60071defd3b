"""Non-learned predictors that every model is scored against (numpy and OpenCV only).

Both take only the observed grids ``x_1..x_tau_I`` (the model input encoding, ``occupied &
visible`` as float, in the frame of ``t0``), so they cannot see the future, and return what a
rollout returns: probabilities for target frames ``2..tau_I + tau_P``, the prediction of frame
``k + 1`` being made from grids up to ``x_k`` (init-phase: one step ahead of each observed grid;
prediction phase: ``n = k + 1 - tau_I`` steps ahead of the last observed grid).
"""

from __future__ import annotations

import numpy as np

from ogm_infer.advection import ConstantVelocity
from ogm_infer.features import FarnebackParams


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
    cv = ConstantVelocity(observed[0], None, params)
    for k in range(1, len(observed)):
        cv = ConstantVelocity(observed[k], observed[k - 1], params)
        out.append(cv.grid(1))
    out.extend(cv.grid(n) for n in range(2, tau_p + 1))
    return np.ascontiguousarray(np.stack(out), dtype=np.float32)
