"""Planar paths sampled by arc length: the centre lines of roads and the tracks of agents.

A path is built from constant-curvature pieces (straights and arcs) and sampled densely; every
query interpolates linearly between samples, which at ``ds = 0.25 m`` is far below a grid cell
even on the tightest turns the scenes use (radius 7 m: chord error under 2 mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SAMPLE_STEP_M = 0.25


@dataclass(frozen=True, eq=False)
class Path:
    """Samples ``xy (M, 2)``, unwrapped ``heading (M,)`` and arc length ``s (M,)``, ``s[0] = 0``."""

    xy: np.ndarray
    heading: np.ndarray
    s: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @classmethod
    def from_pieces(cls, x: float, y: float, heading: float,
                    pieces: list[tuple[float, float]]) -> "Path":
        """Integrate ``(length, curvature)`` pieces from a start pose; curvature > 0 turns left."""
        xs, ys, hs, ss = [np.array([x])], [np.array([y])], [np.array([heading])], [np.array([0.0])]
        s0 = 0.0
        for length, kappa in pieces:
            if not length > 0:
                raise ValueError(f"path piece length must be positive, got {length}")
            n = max(1, math.ceil(length / SAMPLE_STEP_M))
            u = np.linspace(length / n, length, n)
            h = heading + kappa * u
            if abs(kappa) < 1e-9:
                px, py = x + u * math.cos(heading), y + u * math.sin(heading)
            else:
                px = x + (np.sin(h) - math.sin(heading)) / kappa
                py = y - (np.cos(h) - math.cos(heading)) / kappa
            xs.append(px)
            ys.append(py)
            hs.append(h)
            ss.append(s0 + u)
            x, y, heading, s0 = float(px[-1]), float(py[-1]), float(h[-1]), s0 + length
        return cls(np.stack([np.concatenate(xs), np.concatenate(ys)], axis=1),
                   np.concatenate(hs), np.concatenate(ss))

    def at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, y, heading)`` at arc lengths ``s`` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, self.heading)
        return x, y, h

    def curvature(self) -> np.ndarray:
        """``(M,)`` signed curvature per sample (finite differences of the heading)."""
        return np.gradient(self.heading, self.s)

    def offset(self, d: float | np.ndarray) -> "Path":
        """The path shifted ``d`` metres to its left (negative: right), re-parameterised by its
        own arc length. ``d`` may vary per sample (a lane change)."""
        d = np.broadcast_to(np.asarray(d, dtype=np.float64), self.s.shape)
        normal = np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=1)
        xy = self.xy + normal * d[:, None]
        return Path.from_samples(xy)

    def reversed(self) -> "Path":
        return Path.from_samples(self.xy[::-1].copy())

    @classmethod
    def from_samples(cls, xy: np.ndarray) -> "Path":
        """A path through the points ``xy (M, 2)``; coincident neighbours are dropped."""
        xy = np.asarray(xy, dtype=np.float64)
        step = np.hypot(*np.diff(xy, axis=0).T)
        keep = np.concatenate([[True], step > 1e-6])
        xy = xy[keep]
        d = np.diff(xy, axis=0)
        if len(d) == 0:
            raise ValueError("a path needs at least two distinct points")
        s = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
        seg_heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        heading = np.concatenate([seg_heading[:1], 0.5 * (seg_heading[:-1] + seg_heading[1:]),
                                  seg_heading[-1:]])
        return cls(xy, heading, s)

    def project(self, x: float, y: float) -> float:
        """Arc length of the sample nearest to ``(x, y)``."""
        d2 = (self.xy[:, 0] - x) ** 2 + (self.xy[:, 1] - y) ** 2
        return float(self.s[int(np.argmin(d2))])

    def distance_to(self, points: np.ndarray) -> np.ndarray:
        """Distance from each of ``points (N, 2)`` to the nearest sample (within ``ds / 2`` of the
        distance to the curve)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.empty(len(points))
        for i in range(0, len(points), 256):
            chunk = points[i:i + 256]
            d2 = ((chunk[:, None, :] - self.xy[None, :, :]) ** 2).sum(-1)
            out[i:i + 256] = np.sqrt(d2.min(axis=1))
        return out
