"""The shapes a scene is made of, in 2.5D: upright oriented boxes and upright cylinders.

Each set stores one array per attribute so that the ray caster can cull all of them at once.
``porosity`` is the chance that a ray passes through (foliage, fences); ``reflectance`` is the
surface's near-infrared albedo in [0, 1]; ``material`` is one of the ``MATERIAL_*`` codes.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

MATERIAL_GROUND = 0
MATERIAL_BUILDING = 1
MATERIAL_WALL = 2
MATERIAL_FENCE = 3
MATERIAL_VEGETATION = 4
MATERIAL_POLE = 5
MATERIAL_VEHICLE = 6
MATERIAL_PERSON = 7


class _ColumnSet:
    """Column-per-attribute sets of shapes: construction, concatenation and selection shared by
    :class:`BoxSet` and :class:`CylinderSet` (their fields end with ``material``, an int code)."""

    def __len__(self) -> int:
        return len(self.cx)

    @classmethod
    def empty(cls):
        return cls(**{f.name: np.zeros(0, dtype=np.int64 if f.name == "material" else np.float64)
                      for f in fields(cls)})

    @classmethod
    def concat(cls, parts: list):
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)})

    @classmethod
    def of(cls, rows: list[tuple]):
        """From rows of the fields' values, in field order."""
        if not rows:
            return cls.empty()
        a = np.array(rows, dtype=np.float64)
        cols = {f.name: a[:, i] for i, f in enumerate(fields(cls))}
        cols["material"] = cols["material"].astype(np.int64)
        return cls(**cols)

    def subset(self, mask: np.ndarray):
        return type(self)(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})


@dataclass(frozen=True, eq=False)
class BoxSet(_ColumnSet):
    """Boxes centred at ``(cx, cy)`` with yaw ``yaw``, ``length`` along their own x axis and
    ``width`` along y, spanning heights ``z0 .. z1`` in the world frame."""

    cx: np.ndarray
    cy: np.ndarray
    yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    porosity: np.ndarray
    reflectance: np.ndarray
    material: np.ndarray

    def corners(self) -> np.ndarray:
        """``(n, 4, 2)`` footprint corners."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        hl, hw = self.length / 2.0, self.width / 2.0
        lx = np.stack([hl, -hl, -hl, hl], 1)
        ly = np.stack([hw, hw, -hw, -hw], 1)
        x = self.cx[:, None] + c[:, None] * lx - s[:, None] * ly
        y = self.cy[:, None] + s[:, None] * lx + c[:, None] * ly
        return np.stack([x, y], -1)

    def contains_xy(self, x: np.ndarray, y: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """``(n_points, n_boxes)`` whether each point lies in each footprint grown by ``margin``."""
        dx = np.asarray(x)[:, None] - self.cx[None]
        dy = np.asarray(y)[:, None] - self.cy[None]
        c, s = np.cos(self.yaw)[None], np.sin(self.yaw)[None]
        u = c * dx + s * dy
        v = -s * dx + c * dy
        return (np.abs(u) <= self.length / 2 + margin) & (np.abs(v) <= self.width / 2 + margin)


@dataclass(frozen=True, eq=False)
class CylinderSet(_ColumnSet):
    """Upright cylinders of ``radius`` centred at ``(cx, cy)`` spanning heights ``z0 .. z1``."""

    cx: np.ndarray
    cy: np.ndarray
    radius: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    porosity: np.ndarray
    reflectance: np.ndarray
    material: np.ndarray
