"""Speed along a path: cruise speeds, curve speed limits, braking and stops.

Shared by the ego and by every agent: a vehicle tracks the lower of its cruise speed and the
curve limit ``sqrt(a_lat / |curvature|)``, brakes in time for curves and stop points (the limit
is propagated backwards at the comfortable deceleration), waits at a stop point for its dwell
time and pulls away with bounded acceleration. Integrated at a fixed small step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .paths import Path


@dataclass(frozen=True)
class Stop:
    s: float          # arc length of the stop point
    dwell: float      # seconds standing still


@dataclass(frozen=True, eq=False)
class Motion:
    """Arc length ``s`` and speed ``v`` at times ``t`` (uniform steps, ``t[0] = 0``)."""

    t: np.ndarray
    s: np.ndarray
    v: np.ndarray

    def s_at(self, t: np.ndarray | float) -> np.ndarray:
        return np.interp(t, self.t, self.s)

    def v_at(self, t: np.ndarray | float) -> np.ndarray:
        return np.interp(t, self.t, self.v)


def speed_cap(path: Path, cruise: np.ndarray, a_lat: float, decel: float) -> np.ndarray:
    """``(M,)`` highest speed per path sample from which the vehicle can still honour every curve
    ahead: the cruise speed, the curve limit, then braking distance backwards."""
    kappa = np.abs(path.curvature())
    # A curve is felt before its first sample: widen the curvature over a few metres.
    k = max(1, int(round(4.0 / max(path.s[1] - path.s[0], 1e-6))))
    if len(kappa) > 2 * k:
        kappa = np.maximum.reduce([np.roll(kappa, i) for i in range(-k, k + 1)])
    cap = np.minimum(cruise, np.sqrt(a_lat / np.maximum(kappa, 1e-9)))
    ds = np.diff(path.s)
    for i in range(len(cap) - 2, -1, -1):
        cap[i] = min(cap[i], math.sqrt(cap[i + 1] ** 2 + 2.0 * decel * ds[i]))
    return cap


def integrate(path: Path, cap: np.ndarray, duration: float, s0: float, v0: float,
              stops: list[Stop], accel: float, decel: float, dt: float = 0.02) -> Motion:
    """Drive along ``path`` for ``duration`` seconds from ``(s0, v0)``; stops in order of ``s``.
    Past the end of the path the vehicle keeps going at its speed (``s`` beyond the length
    means it has left the scene)."""
    n = int(math.ceil(duration / dt)) + 1
    t = np.arange(n) * dt
    s_out = np.empty(n)
    v_out = np.empty(n)
    s, v = s0, v0
    pending = sorted((st for st in stops if st.s > s0), key=lambda st: st.s)
    waited = 0.0
    length = path.length
    gain = 1.5      # 1/s: speed error closed in under a second, like a relaxed driver
    for i in range(n):
        s_out[i], v_out[i] = s, v
        target = float(np.interp(s, path.s, cap)) if s < length else v
        if pending:
            gap = pending[0].s - s
            if gap < 0.8 and v < 0.3:
                target, v = 0.0, 0.0
                waited += dt
                if waited >= pending[0].dwell:
                    pending.pop(0)
                    waited = 0.0
            else:
                target = min(target, math.sqrt(2.0 * decel * max(gap - 0.5, 0.0)))
        a = min(max(gain * (target - v), -1.6 * decel), accel)
        v = max(0.0, v + a * dt)
        s += v * dt
    return Motion(t, s_out, v_out)
