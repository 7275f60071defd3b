"""The ground's small-scale shape on top of the terrain: camber, kerbs, verges, low vegetation.

The real sample's ground is not a clean plane under the car: a block ground estimate that is
the lowest return per metre puts many real returns 3-25 cm above it (a raised pavement behind
its kerb, a grass verge with bumps and tussocks, the road's camber), and some of them past the
obstacle threshold. That is the ground-segmentation noise real grids carry and a flat simulated
road lacks. :class:`Surface` is a raster of height offsets over the drive's area, added to the
:class:`~ogm_datasets.sim.terrain.Terrain` wherever the lidar meets the ground:

* roads are cambered, falling from the centre line towards the kerbs;
* pavements stand a kerb above the gutter;
* beyond the pavement the verge rolls (ditches and banks) and carries patches of low
  vegetation, a few decimetres tall, that the lidar sees as ground or as low obstacles;
* everything has a millimetre-to-centimetre roughness (asphalt, paving, grass).

Shapes and agents still stand on the terrain: the offsets are decimetres and shapes reach
below the ground anyway.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .roads import RoadNetwork
from .terrain import Terrain

SURFACE_RES_M = 0.2
# Ground farther than this from every sensor position is never met by a beam that returns.
SURFACE_REACH_M = 100.0


@dataclass(frozen=True, eq=False)
class Surface:
    """Height offsets ``offset (H, W)`` (metres) on a raster whose cell ``(0, 0)`` is centred at
    ``(x0, y0)`` (world frame), ``res`` metres per cell, rows along y."""

    x0: float
    y0: float
    res: float
    offset: np.ndarray
    off_road: np.ndarray          # (H, W) uint8, 1 beyond the kerbs (pavements, verges, fields)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear offset at world points (the edge value outside the raster)."""
        return self._sample(self.offset, x, y, cv2.INTER_LINEAR).astype(np.float64)

    def beyond_kerb(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Whether world points lie off the roads."""
        return self._sample(self.off_road, x, y, cv2.INTER_NEAREST).astype(bool)

    def _sample(self, raster: np.ndarray, x: np.ndarray, y: np.ndarray, how: int) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        n = x.size
        # cv2.remap (ten times faster than numpy's gathers) wants 2-D maps of modest width.
        rows = -(-n // 1024)
        u = np.zeros(rows * 1024, np.float32)
        v = np.zeros(rows * 1024, np.float32)
        u[:n] = ((x - self.x0) / self.res).ravel()
        v[:n] = ((y - self.y0) / self.res).ravel()
        out = cv2.remap(raster, u.reshape(rows, 1024), v.reshape(rows, 1024), how,
                        borderMode=cv2.BORDER_REPLICATE)
        return out.ravel()[:n].reshape(x.shape)


@dataclass(frozen=True, eq=False)
class Ground:
    """What the lidar meets: the terrain plus the surface's offsets. Normals are the terrain's
    (they only shade the returns)."""

    terrain: Terrain
    surface: Surface | None = None

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        h = self.terrain.height(x, y)
        return h if self.surface is None else h + self.surface.height(x, y)

    def normal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.terrain.normal(x, y)

    def beyond_kerb(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Off the roads (everywhere is road without a surface)."""
        if self.surface is None:
            return np.zeros(np.broadcast_shapes(np.shape(x), np.shape(y)), dtype=bool)
        return self.surface.beyond_kerb(x, y)


def build_surface(rng: np.random.Generator, net: RoadNetwork, track_xy: np.ndarray,
                  sidewalk: float, camber: float, kerb: float, relief: float, relief_scale: float,
                  cover: float, cover_height: float, cover_band: float, roughness: float) -> Surface:
    """The surface around ``track_xy (N, 2)`` (the ego's path). ``camber`` is the road's cross
    fall (m/m), ``kerb`` the pavement's height above the gutter, ``relief`` the standard
    deviation of the verge's rolling offsets at horizontal scale ``relief_scale``, ``cover``
    the share of the verge's first ``cover_band`` metres under low vegetation up to
    ``cover_height`` tall, ``roughness`` the
    verge's standard deviation at the raster's scale (roads and pavements get a third of it)."""
    res = SURFACE_RES_M
    lo = track_xy.min(axis=0) - SURFACE_REACH_M
    hi = track_xy.max(axis=0) + SURFACE_REACH_M
    W, H = (int(math.ceil(v)) + 1 for v in (hi - lo) / res)
    # Distance to the nearest road centre line; every road of a network has the same width.
    lines = np.full((H, W), 255, np.uint8)
    for road in net.roads:
        pts = np.round((road.center.xy - lo) / res * 16).astype(np.int32)
        cv2.polylines(lines, [pts.reshape(-1, 1, 2)], False, 0, 1, cv2.LINE_8, shift=4)
    d = cv2.distanceTransform(lines, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * res
    half = net.route.half_width
    off = -camber * np.minimum(d, half)
    kerbside = d > half
    off[kerbside] += kerb
    verge = d - half - sidewalk
    ramp = np.clip(verge / 2.0, 0.0, 1.0).astype(np.float32)    # the verge starts at the pavement's edge
    rolling = _smooth_noise(rng, (H, W), relief_scale / res) * relief
    tufts = _smooth_noise(rng, (H, W), 0.8 / res)
    thr = _upper_quantile(tufts, cover)
    band = np.clip((cover_band + 2.0 - verge) / 2.0, 0.0, 1.0)
    veg = (np.clip((tufts - thr) / max(1.0 - thr, 1e-6), 0.0, 1.0) * cover_height * band
           if cover > 0 else 0.0)
    grain = rng.normal(0.0, 1.0, (H, W)).astype(np.float32)
    off += ramp * (np.clip(rolling, -2.5 * relief, 2.5 * relief) + veg)
    off += grain * roughness * (1.0 + 2.0 * ramp) / 3.0
    return Surface(float(lo[0]), float(lo[1]), res, off.astype(np.float32), kerbside.view(np.uint8))


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], scale_cells: float) -> np.ndarray:
    """Unit-variance noise with features about ``scale_cells`` wide (cubic upsampling of a
    coarse Gaussian lattice)."""
    H, W = shape
    step = max(scale_cells, 1.0)
    coarse = rng.normal(0.0, 1.0, (int(H / step) + 3, int(W / step) + 3)).astype(np.float32)
    fine = cv2.resize(coarse, (int((coarse.shape[1] - 1) * step) + 1,
                               int((coarse.shape[0] - 1) * step) + 1), interpolation=cv2.INTER_CUBIC)
    out = fine[:H, :W]
    return out / max(float(out.std()), 1e-6)


def _upper_quantile(a: np.ndarray, share: float) -> float:
    """The value exceeded by ``share`` of ``a`` (on a subsample: the rasters are large)."""
    if share <= 0:
        return float("inf")
    sample = a.ravel()[:: max(1, a.size // 200_000)]
    return float(np.quantile(sample, 1.0 - min(share, 1.0)))
