"""What a lidar is, as its datasheet gives it: the beam layout, the azimuth sampling, the
horizontal field of view and the range. Where it is mounted is :mod:`ogm_infer.sensor`; the
common sensors are :mod:`ogm_infer.lidar_presets`.

Angles in degrees: a beam's elevation is positive above the sensor's horizontal plane.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .config_dict import DictConfig
from .errors import ConfigError


@dataclass(frozen=True)
class BeamLayout(DictConfig):
    """The lasers' elevations: ``count`` lasers spread evenly from ``highest_deg`` down to
    ``lowest_deg``, or, for a non-uniform layout, one elevation per laser in
    ``elevations_deg`` (top first; ``count``, ``lowest_deg`` and ``highest_deg`` then repeat
    its length and ends, so that every layout is compared and limited by the same fields)."""

    count: int
    lowest_deg: float
    highest_deg: float
    elevations_deg: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ConfigError(f"BeamLayout needs at least one laser, got {self.count}")
        if not (math.isfinite(self.lowest_deg) and math.isfinite(self.highest_deg)
                and -90.0 < self.lowest_deg <= self.highest_deg < 90.0):
            raise ConfigError(f"BeamLayout needs -90 < lowest_deg <= highest_deg < 90, got "
                              f"{self.lowest_deg}, {self.highest_deg}")
        if self.count == 1 and self.lowest_deg != self.highest_deg:
            raise ConfigError("a BeamLayout of one laser has lowest_deg == highest_deg")
        e = self.elevations_deg
        if e:
            if len(e) != self.count:
                raise ConfigError(f"BeamLayout lists {len(e)} elevations for {self.count} lasers")
            if not all(math.isfinite(v) for v in e) or any(a < b for a, b in zip(e, e[1:])):
                raise ConfigError("BeamLayout.elevations_deg must be finite and run top first")
            if (e[0], e[-1]) != (self.highest_deg, self.lowest_deg):
                raise ConfigError(f"BeamLayout.elevations_deg runs from {e[0]} to {e[-1]}, the "
                                  f"layout says {self.highest_deg} to {self.lowest_deg}")

    @classmethod
    def uniform(cls, count: int, lowest_deg: float, highest_deg: float) -> "BeamLayout":
        return cls(count=count, lowest_deg=float(lowest_deg), highest_deg=float(highest_deg))

    @classmethod
    def of(cls, elevations_deg: Sequence[float]) -> "BeamLayout":
        """A layout of one elevation per laser, in any order (a datasheet lists them in
        firing order)."""
        e = tuple(sorted((float(v) for v in elevations_deg), reverse=True))
        if not e:
            raise ConfigError("a BeamLayout needs at least one elevation")
        return cls(count=len(e), lowest_deg=e[-1], highest_deg=e[0], elevations_deg=e)

    def elevations(self) -> np.ndarray:
        """``(count,)`` float64 degrees, top first."""
        if self.elevations_deg:
            return np.asarray(self.elevations_deg, dtype=np.float64)
        return np.linspace(self.highest_deg, self.lowest_deg, self.count)

    @property
    def vertical_fov_deg(self) -> float:
        return self.highest_deg - self.lowest_deg

    def ground_spacing_deg(self) -> float:
        """The typical angle between neighbouring beams that point below the horizontal (the
        median spacing): what sets how far apart their rings lie on the road. A layout with
        fewer than two such beams has its overall mean spacing."""
        below = self.elevations()[self.elevations() < 0.0]
        if len(below) < 2:
            return self.vertical_fov_deg / max(1, self.count - 1) or 1.0
        return float(np.median(-np.diff(below)))


@dataclass(frozen=True)
class LidarSpec(DictConfig):
    """One lidar model: its beam layout, the azimuth step between two firings of one laser at
    the rotation rate the scans are taken at, its horizontal field of view (centred on its +x
    axis; 360 for a spinning sensor) and the range it reports returns to (m)."""

    name: str
    beams: BeamLayout
    azimuth_resolution_deg: float
    max_range: float
    horizontal_fov_deg: float = 360.0

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigError("LidarSpec needs a name")
        if not (math.isfinite(self.azimuth_resolution_deg) and 0 < self.azimuth_resolution_deg <= 10):
            raise ConfigError(f"LidarSpec.azimuth_resolution_deg must be in (0, 10], got "
                              f"{self.azimuth_resolution_deg}")
        if not (math.isfinite(self.max_range) and self.max_range > 0):
            raise ConfigError(f"LidarSpec.max_range must be positive, got {self.max_range}")
        if not (math.isfinite(self.horizontal_fov_deg) and 0 < self.horizontal_fov_deg <= 360):
            raise ConfigError(f"LidarSpec.horizontal_fov_deg must be in (0, 360], got "
                              f"{self.horizontal_fov_deg}")

    @property
    def columns(self) -> int:
        """Firings of one laser per turn (an Ouster's ``lidar_mode`` columns)."""
        return max(1, round(360.0 / self.azimuth_resolution_deg))
