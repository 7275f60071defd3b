"""The ground surface: a smooth height field ``z = g(x, y)`` in the world frame.

Streets are not flat: they climb, dip and bank gently. The field is a sum of a few long plane
waves (wavelengths of hundreds of metres) whose amplitudes keep the slope under
``max_slope``, so the car pitches and rolls like on a real road and the ground seen 40 m away
sits decimetres off the plane under the car, as on the real KITTI sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ogm_infer.config_dict import DictConfig


@dataclass(frozen=True)
class TerrainConfig(DictConfig):
    p_flat: float = 0.25            # share of drives on exactly flat ground
    waves: int = 3
    wavelength_min: float = 150.0
    wavelength_max: float = 600.0
    max_slope: float = 0.04         # the sum of all waves' slopes stays below this

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_flat <= 1.0:
            raise ValueError(f"TerrainConfig.p_flat must be a probability, got {self.p_flat}")
        if self.waves < 0:
            raise ValueError(f"TerrainConfig.waves must be non-negative, got {self.waves}")
        if not 0 < self.wavelength_min <= self.wavelength_max:
            raise ValueError("TerrainConfig needs 0 < wavelength_min <= wavelength_max")
        if not 0.0 <= self.max_slope < 0.3:
            raise ValueError(f"TerrainConfig.max_slope must be in [0, 0.3), got {self.max_slope}")


@dataclass(frozen=True, eq=False)
class Terrain:
    """``g(x, y) = sum_i a_i sin(k_i . (x, y) + phi_i)``; no waves means flat at z = 0."""

    wave_vectors: np.ndarray   # (n, 2) rad/m
    amplitudes: np.ndarray     # (n,) m
    phases: np.ndarray         # (n,) rad

    @classmethod
    def random(cls, rng: np.random.Generator, cfg: TerrainConfig) -> "Terrain":
        if cfg.waves == 0 or rng.random() < cfg.p_flat:
            return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        n = cfg.waves
        lam = rng.uniform(cfg.wavelength_min, cfg.wavelength_max, n)
        direction = rng.uniform(0.0, 2.0 * math.pi, n)
        k = (2.0 * math.pi / lam)[:, None] * np.stack([np.cos(direction), np.sin(direction)], 1)
        # Split the slope budget randomly between the waves; slope of a wave is a * |k|.
        share = rng.dirichlet(np.ones(n)) * cfg.max_slope * rng.uniform(0.4, 1.0)
        amplitudes = share / np.linalg.norm(k, axis=1)
        return cls(k, amplitudes, rng.uniform(0.0, 2.0 * math.pi, n))

    @property
    def flat(self) -> bool:
        return len(self.amplitudes) == 0

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        z = np.zeros(np.broadcast_shapes(x.shape, y.shape))
        for (kx, ky), a, p in zip(self.wave_vectors, self.amplitudes, self.phases):
            z += a * np.sin(kx * x + ky * y + p)
        return z

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dg/dx, dg/dy)``."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        shape = np.broadcast_shapes(x.shape, y.shape)
        gx, gy = np.zeros(shape), np.zeros(shape)
        for (kx, ky), a, p in zip(self.wave_vectors, self.amplitudes, self.phases):
            c = a * np.cos(kx * x + ky * y + p)
            gx += c * kx
            gy += c * ky
        return gx, gy

    def normal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``(..., 3)`` unit surface normals."""
        gx, gy = self.gradient(x, y)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)
