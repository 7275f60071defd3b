"""A spinning lidar model and a vectorised ray caster for 2.5-D scenes.

The sensor, by default: 64 lasers in two blocks like KITTI's HDL-64E (the S2 datasheet's: 32
from +2.0 to -8.33 degrees in 1/3-degree steps, 32 from -8.83 to -24.33 degrees in 1/2-degree
steps); ``elevations_deg`` gives any other layout, one elevation per laser (a preset of
:mod:`ogm_infer.lidar_presets`, drawn per drive by :mod:`.mount`). It spins clockwise seen from above at 10 Hz and firing ``columns`` times per turn. The turn starts facing backwards
and faces forward at the frame's timestamp, as in KITTI, whose scans are not de-skewed: each
column is cast from the sensor pose at its own firing time (``rolling_shutter``), and its points
are written in that column's sensor frame.

Ray casting, all in the world frame:

* **Ground.** Per column, the terrain is sampled along the column's horizontal direction; a
  beam meets the ground at the first sample whose elevation angle seen from the sensor exceeds
  the beam's, refined linearly between samples. All beams of all columns are resolved with one
  ``searchsorted`` on the running maximum of those angles.
* **Boxes and cylinders.** Each shape is culled to the columns its azimuth span covers (padded
  for the sensor's motion during the turn and for its tilt), then intersected with those columns'
  rays by the slab method (boxes, upright so the z slab is axis-aligned) or the quadratic
  (cylinders). Porous shapes (foliage, fences) let rays through their holes, which stay put
  from turn to turn (:func:`_porous_pass`); foliage returns the rays it stops from a depth
  within it (:data:`FOLIAGE_DEPTH_M` on average).

Rays the ego car's own body hides (``self_occlusion``: sectors of the lower beams, KITTI's
car by default) return nothing. Returns: range noise (Gaussian), dropout (a constant rate plus
a falloff with range that comes sooner for dark surfaces and grazing incidence), reflectance
from the surface albedo and the incidence, quantised to 0.01 like KITTI's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ogm_infer.config_dict import DictConfig
from .primitives import MATERIAL_GROUND, MATERIAL_VEGETATION, BoxSet, CylinderSet
from .surface import Ground
from .terrain import Terrain

GroundLike = Terrain | Ground


# Sectors where KITTI's own car hides the ground from the lower beams (the roof, the rack's
# front cross bar, the antenna mount), read off the real sample's per-beam azimuth coverage:
# (azimuth from, azimuth to, highest blocked elevation), degrees in the Velodyne frame.
KITTI_SELF_OCCLUSION = ((-10.0, 10.0, -20.3), (-105.0, -90.0, -15.8), (140.0, 220.0, -19.0),
                        (-147.0, -138.0, -19.5), (118.0, 127.0, -19.5))


@dataclass(frozen=True)
class LidarConfig(DictConfig):
    upper_beams: int = 32
    upper_top_deg: float = 2.0
    upper_bottom_deg: float = -8.33
    lower_beams: int = 32
    lower_top_deg: float = -8.83
    lower_bottom_deg: float = -24.33
    # One elevation per laser, top first, replacing the two blocks above when given.
    elevations_deg: tuple[float, ...] = ()
    columns: int = 2048                 # firings per turn: 0.176 degree azimuth steps
    rate_hz: float = 10.0
    max_range: float = 120.0
    min_range: float = 0.9
    range_noise: float = 0.02           # metres, 1 sigma (HDL-64E: under 2 cm)
    # Calibration residuals, drawn per drive and laser: the elevation a laser really fires at
    # and a range offset, against what the point cloud is computed with. On the real sample
    # the rings of neighbouring lasers on the road ahead sit 1-2 cm apart in height.
    beam_elevation_sigma_deg: float = 0.04
    beam_range_sigma: float = 0.01
    dropout: float = 0.05               # returns lost whatever the range
    # The albedo at which returns reach max_range: the HDL-64E's datasheet gives 120 m for cars
    # and foliage and 50 m for pavement (about 10 %), which reach = max_range * sqrt(albedo /
    # this) meets at 0.6.
    reference_albedo: float = 0.6
    ground_albedo: float = 0.35         # roads
    # Pavements, verges and fields: grass and leaves are bright in the near infrared, where
    # asphalt is dark; the real sample's open field returns out to 40 m and more.
    verge_albedo: float = 0.5
    rolling_shutter: bool = True
    ground_samples: int = 160
    self_occlusion: tuple[tuple[float, float, float], ...] = KITTI_SELF_OCCLUSION

    def __post_init__(self) -> None:
        if self.upper_beams < 1 or self.lower_beams < 0:
            raise ValueError("LidarConfig needs at least one upper beam and no negative counts")
        if not (self.upper_top_deg >= self.upper_bottom_deg > self.lower_top_deg
                >= self.lower_bottom_deg > -90.0) or self.upper_top_deg >= 90.0:
            raise ValueError("LidarConfig elevation angles must decrease from the upper block's "
                             "top to the lower block's bottom, within (-90, 90) degrees")
        if self.columns < 16:
            raise ValueError(f"LidarConfig.columns must be at least 16, got {self.columns}")
        if not self.rate_hz > 0:
            raise ValueError(f"LidarConfig.rate_hz must be positive, got {self.rate_hz}")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError("LidarConfig needs 0 <= min_range < max_range")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"LidarConfig.dropout must be in [0, 1), got {self.dropout}")
        for name in ("range_noise", "beam_elevation_sigma_deg", "beam_range_sigma"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"LidarConfig.{name} must be non-negative, got {getattr(self, name)}")
        if not all(0 < v <= 1 for v in (self.reference_albedo, self.ground_albedo, self.verge_albedo)):
            raise ValueError("LidarConfig albedos must be in (0, 1]")
        if self.ground_samples < 8:
            raise ValueError(f"LidarConfig.ground_samples must be at least 8, got {self.ground_samples}")
        e = self.elevations_deg
        if e and (any(a < b for a, b in zip(e, e[1:])) or not -90.0 < e[-1] <= e[0] < 90.0):
            raise ValueError("LidarConfig.elevations_deg must run top first within (-90, 90)")
        for sector in self.self_occlusion:
            if len(sector) != 3 or not sector[0] < sector[1] <= sector[0] + 360.0:
                raise ValueError("LidarConfig.self_occlusion holds (azimuth from, azimuth to, "
                                 f"highest elevation) with from < to <= from + 360, got {sector}")

    @property
    def beams(self) -> int:
        return len(self.elevations_deg) or self.upper_beams + self.lower_beams

    def elevations(self) -> np.ndarray:
        """``(beams,)`` radians, top beam first."""
        if self.elevations_deg:
            return np.radians(np.asarray(self.elevations_deg, dtype=np.float64))
        up = np.linspace(self.upper_top_deg, self.upper_bottom_deg, self.upper_beams)
        low = np.linspace(self.lower_top_deg, self.lower_bottom_deg, self.lower_beams)
        return np.radians(np.concatenate([up, low]))

    def azimuths(self) -> np.ndarray:
        """``(columns,)`` sensor-frame azimuths in firing order: from straight back (+pi) through
        left, forward (0) and right (clockwise seen from above)."""
        return math.pi - 2.0 * math.pi * (np.arange(self.columns) + 0.5) / self.columns

    def column_times(self) -> np.ndarray:
        """``(columns,)`` firing time of each column relative to the frame's timestamp, at which
        the sensor faces forward."""
        return -self.azimuths() / (2.0 * math.pi) / self.rate_hz

    def blocked(self) -> np.ndarray:
        """``(columns, beams)`` rays the ego car's own body hides (:attr:`self_occlusion`)."""
        az = np.degrees(self.azimuths())[:, None]
        el = np.degrees(self.elevations())[None, :]
        out = np.zeros((self.columns, self.beams), dtype=bool)
        for lo, hi, top in self.self_occlusion:
            inside = ((az - lo) % 360.0) <= (hi - lo)
            out |= inside & (el <= top)
        return out


def _directions(el: np.ndarray, az: np.ndarray) -> np.ndarray:
    """``(columns, beams, 3)`` unit ray directions in the sensor frame."""
    return np.stack([np.cos(el)[None] * np.cos(az)[:, None],
                     np.cos(el)[None] * np.sin(az)[:, None],
                     np.broadcast_to(np.sin(el)[None], (len(az), len(el)))], -1)


class Lidar:
    """The sensor; ``rng`` draws its calibration residuals (none without it)."""

    def __init__(self, cfg: LidarConfig, rng: np.random.Generator | None = None) -> None:
        self.cfg = cfg
        el = cfg.elevations()
        az = cfg.azimuths()
        self.az = az
        # Points are written along the nominal directions; rays fly along the true ones.
        self.dirs = _directions(el, az)
        self.range_bias = np.zeros(cfg.beams)
        self.true_dirs = self.dirs
        if rng is not None:
            el_error = rng.normal(0.0, math.radians(cfg.beam_elevation_sigma_deg), cfg.beams)
            self.range_bias = rng.normal(0.0, cfg.beam_range_sigma, cfg.beams)
            self.true_dirs = _directions(el + el_error, az)
        # Terrain sample radii: dense near the car where the steep beams land, 2.5 m far out.
        k = cfg.ground_samples
        near = np.linspace(1.0, 20.0, k // 3)
        far = np.geomspace(20.0 + 19.0 / (k // 3), cfg.max_range * 1.05, k - k // 3)
        self.radii = np.concatenate([near, far])
        self.blocked = cfg.blocked()

    def scan(self, poses: np.ndarray, boxes: BoxSet, cylinders: CylinderSet, ground: GroundLike,
             rng: np.random.Generator,
             timed: tuple[tuple[int, int, BoxSet, CylinderSet], ...] = ()) -> np.ndarray:
        """``(N, 4)`` float32 points of one turn; ``poses (columns, 4, 4)`` is ``T_world_velo``
        at each column's firing time. ``boxes`` and ``cylinders`` stand still; each entry
        ``(j0, j1, boxes, cylinders)`` of ``timed`` holds shapes (moving traffic) as they are
        while columns ``j0 .. j1 - 1`` fire. Points are ordered by beam (top first), then
        firing time."""
        cfg = self.cfg
        if poses.shape != (cfg.columns, 4, 4):
            raise ValueError(f"scan needs ({cfg.columns}, 4, 4) column poses, got {poses.shape}")
        R, o = poses[:, :3, :3], poses[:, :3, 3]
        if isinstance(ground, Terrain):
            ground = Ground(ground)
        d = self.true_dirs @ R.transpose(0, 2, 1)       # (columns, beams, 3) in the world frame
        t, cos_inc, verge = self._ground(o, R, d, ground)
        albedo = np.where(verge, cfg.verge_albedo, cfg.ground_albedo)
        material = np.full(t.shape, MATERIAL_GROUND, dtype=np.int8)

        heading = R[:, :2, 0] * np.cos(self.az)[:, None] + R[:, :2, 1] * np.sin(self.az)[:, None]
        f = -np.unwrap(np.arctan2(heading[:, 1], heading[:, 0]))   # increasing with the column
        mid = o[cfg.columns // 2]
        shift = float(np.hypot(*(o[:, :2] - mid[:2]).T).max())
        groups = [(0, cfg.columns, boxes, cylinders)] + list(timed)
        for first, last, group_boxes, group_cylinders in groups:
            for kind, shapes in (("box", group_boxes), ("cylinder", group_cylinders)):
                if not len(shapes):
                    continue
                lo, hi, near = _azimuth_spans(kind, shapes, mid)
                keep = near < cfg.max_range
                pad = np.arcsin(np.clip(shift / np.maximum(near, 0.5), 0.0, 1.0)) + 0.04
                for i in np.flatnonzero(keep):
                    for j0, j1 in _column_ranges(f, lo[i] - pad[i], hi[i] + pad[i]):
                        j0, j1 = max(j0, first), min(j1, last)
                        if j1 > j0:
                            self._cast(kind, shapes, i, o[j0:j1], d[j0:j1], t[j0:j1],
                                       albedo[j0:j1], material[j0:j1], cos_inc[j0:j1])

        valid = np.isfinite(t) & (t > cfg.min_range) & (t < cfg.max_range) & ~self.blocked
        t = t + self.range_bias[None]
        if cfg.range_noise > 0:
            t = t + rng.normal(0.0, cfg.range_noise, t.shape)
        effective = albedo * (0.6 + 0.4 * cos_inc)
        reach = cfg.max_range * np.sqrt(np.clip(effective / cfg.reference_albedo, 1e-4, 1.0))
        with np.errstate(over="ignore", invalid="ignore"):
            p_return = (1.0 - cfg.dropout) / (1.0 + (t / reach) ** 8)
        valid &= rng.random(t.shape) < np.nan_to_num(p_return)
        intensity = np.clip(albedo * (0.4 + 0.6 * cos_inc) + rng.normal(0.0, 0.03, t.shape), 0, 1)
        intensity = np.round(intensity, 2)

        # Beam-major order like KITTI's files.
        valid_t, t_t = valid.T, t.T
        pts = self.dirs.transpose(1, 0, 2)[valid_t] * t_t[valid_t][:, None]
        out = np.empty((len(pts), 4), dtype=np.float32)
        out[:, :3] = pts
        out[:, 3] = intensity.T[valid_t]
        return out

    # --- ground ---------------------------------------------------------------------------------
    def _ground(self, o: np.ndarray, R: np.ndarray, d: np.ndarray,
                ground: Ground) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Range to the ground per ray (inf where it is not met within the samples), the
        cosine of the incidence angle, and whether the ray meets the ground off the roads."""
        A, B = d.shape[:2]
        r = self.radii
        K = len(r)
        heading = R[:, :2, 0] * np.cos(self.az)[:, None] + R[:, :2, 1] * np.sin(self.az)[:, None]
        psi = np.arctan2(heading[:, 1], heading[:, 0])
        px = o[:, 0, None] + r[None] * np.cos(psi)[:, None]
        py = o[:, 1, None] + r[None] * np.sin(psi)[:, None]
        h = ground.height(px, py)
        phi = np.arctan2(h - o[:, 2, None], r[None])
        rising = np.maximum.accumulate(phi, axis=1)
        elev = np.arcsin(np.clip(d[..., 2], -1.0, 1.0))
        # One searchsorted for all columns: angles lie within (-pi/2, pi/2), so an offset of 4
        # per column keeps the concatenated running maxima sorted.
        offset = 4.0 * np.arange(A)
        idx = np.searchsorted((rising + offset[:, None]).ravel(), (elev + offset[:, None]).ravel())
        idx = idx.reshape(A, B) - (np.arange(A) * K)[:, None]
        hit = idx < K
        k = np.clip(idx, 1, K - 1)
        rows = np.arange(A)[:, None]
        r0, r1 = r[k - 1], r[k]
        h0, h1 = h[rows, k - 1], h[rows, k]
        slope = (h1 - h0) / (r1 - r0)
        tan_e = np.tan(elev)
        with np.errstate(divide="ignore", invalid="ignore"):
            rr = (h0 - r0 * slope - o[:, 2, None]) / (tan_e - slope)
        rr = np.clip(np.nan_to_num(rr, nan=r1), r0, r1)
        rr = np.where(idx == 0, r[0], rr)
        t = np.where(hit, rr / np.cos(elev), np.inf)
        hx = o[:, 0, None] + t * d[..., 0]
        hy = o[:, 1, None] + t * d[..., 1]
        hx, hy = np.where(hit, hx, 0.0), np.where(hit, hy, 0.0)
        n = ground.normal(hx, hy)
        cos_inc = np.abs((n * d).sum(-1))
        return t, cos_inc, ground.beyond_kerb(hx, hy)

    # --- shapes ---------------------------------------------------------------------------------
    def _cast(self, kind: str, shapes, i: int, o: np.ndarray, d: np.ndarray, t: np.ndarray,
              albedo: np.ndarray, material: np.ndarray, cos_inc: np.ndarray) -> None:
        """Intersect shape ``i`` with the rays of a slice of columns; update the slices in place."""
        if kind == "box":
            t_new, cos_new, t_out = _box_hits(shapes, i, o, d)
        else:
            t_new, cos_new, t_out = _cylinder_hits(shapes, i, o, d)
        closer = t_new < t
        if shapes.porosity[i] > 0 and closer.any():
            cols, _ = np.nonzero(closer)
            hit = o[cols] + t_new[closer][:, None] * d[closer]
            hit[:, 0] -= shapes.cx[i]
            hit[:, 1] -= shapes.cy[i]
            salt = int(round(shapes.cx[i] * 100.0)) * 1_000_003 + int(round(shapes.cy[i] * 100.0))
            stopped = _porous_pass(hit, salt) >= shapes.porosity[i]
            if shapes.material[i] == MATERIAL_VEGETATION:
                # Foliage returns from within its volume, not from a skin: the real sample's
                # shrubs fill several cells in depth.
                depth = -FOLIAGE_DEPTH_M * np.log1p(-_porous_pass(hit, salt + 1) * (1 - 1e-12))
                deep = np.minimum(t_new[closer] + depth, t_out[closer])
                t_new = t_new.copy()
                t_new[closer] = np.where(stopped, deep, t_new[closer])
                stopped &= t_new[closer] < t[closer]
            closer[closer] = stopped
        t[closer] = t_new[closer]
        albedo[closer] = shapes.reflectance[i]
        material[closer] = shapes.material[i]
        cos_inc[closer] = cos_new[closer]


FOLIAGE_DEPTH_M = 0.4      # mean depth inside foliage at which a stopped ray returns
# Foliage and fences let rays through where they have holes, and the holes stay put: whether a
# ray passes is a hash of where it meets the shape (in cells of this size, relative to the
# shape's centre so that the pattern travels with a moving shape, and salted with that centre),
# not a fresh draw per scan, which would make far hedges flicker from turn to turn as real ones
# do not.
POROSITY_CELL_M = 0.1


def _porous_pass(hit: np.ndarray, salt: int) -> np.ndarray:
    """``(n,)`` uniform [0, 1) numbers, a fixed function of the hit cells and ``salt``."""
    q = np.floor(hit / POROSITY_CELL_M).astype(np.int64).astype(np.uint64)
    h = (q[:, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (q[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)) \
        ^ (q[:, 2] * np.uint64(0x165667B19E3779F9)) ^ np.uint64(salt * 0x27D4EB2F165667C5 % 2**64)
    # splitmix64's finaliser: neighbouring cells get unrelated values.
    h ^= h >> np.uint64(30)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    return (h >> np.uint64(11)).astype(np.float64) / float(2 ** 53)


def _box_hits(b: BoxSet, i: int, o: np.ndarray,
              d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entry range (inf on a miss), the entry face's incidence cosine, and the exit range."""
    c, s = math.cos(b.yaw[i]), math.sin(b.yaw[i])
    ox, oy = o[:, 0] - b.cx[i], o[:, 1] - b.cy[i]
    lx = (c * ox + s * oy)[:, None]
    ly = (-s * ox + c * oy)[:, None]
    lz = o[:, 2, None]
    dx = c * d[..., 0] + s * d[..., 1]
    dy = -s * d[..., 0] + c * d[..., 1]
    dz = d[..., 2]
    hl, hw = b.length[i] / 2.0, b.width[i] / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ix, iy, iz = 1.0 / dx, 1.0 / dy, 1.0 / dz
        ax, bx = (-hl - lx) * ix, (hl - lx) * ix
        ay, by = (-hw - ly) * iy, (hw - ly) * iy
        az, bz = (b.z0[i] - lz) * iz, (b.z1[i] - lz) * iz
    nx, ny, nz = np.minimum(ax, bx), np.minimum(ay, by), np.minimum(az, bz)
    t_in = np.maximum(np.maximum(nx, ny), nz)
    t_out = np.minimum(np.minimum(np.maximum(ax, bx), np.maximum(ay, by)), np.maximum(az, bz))
    hit = (t_out >= t_in) & (t_in > 0)
    # The entry face is the slab that was entered last.
    cos_inc = np.where(t_in == nx, np.abs(dx), np.where(t_in == ny, np.abs(dy), np.abs(dz)))
    return np.where(hit, t_in, np.inf), cos_inc, t_out


def _cylinder_hits(cy: CylinderSet, i: int, o: np.ndarray,
                   d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """As :func:`_box_hits`."""
    ox = (o[:, 0] - cy.cx[i])[:, None]
    oy = (o[:, 1] - cy.cy[i])[:, None]
    lz = o[:, 2, None]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a = dx * dx + dy * dy
    bq = 2.0 * (ox * dx + oy * dy)
    cq = ox * ox + oy * oy - cy.radius[i] ** 2
    disc = bq * bq - 4.0 * a * cq
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (-bq - sq) / (2.0 * a)
        t1 = (-bq + sq) / (2.0 * a)
        az, bz = (cy.z0[i] - lz) / dz, (cy.z1[i] - lz) / dz
    t_in = np.maximum(t0, np.minimum(az, bz))
    t_out = np.minimum(t1, np.maximum(az, bz))
    hit = (disc > 0) & (t_out >= t_in) & (t_in > 0)
    # Side hits: the radial normal at the entry point; cap hits: the vertical.
    ex, ey = ox + t_in * dx, oy + t_in * dy
    side = t_in == t0
    radial = np.abs(ex * dx + ey * dy) / cy.radius[i]
    cos_inc = np.where(side, np.clip(np.nan_to_num(radial), 0.0, 1.0), np.abs(dz))
    return np.where(hit, t_in, np.inf), cos_inc, t_out


def _azimuth_spans(kind: str, shapes, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World azimuth interval ``[lo, hi]`` each shape covers seen from ``origin`` and the
    distance to its nearest point (about). A shape around the sensor spans the full turn."""
    ox, oy = origin[0], origin[1]
    if kind == "box":
        pts = shapes.corners()                                     # (n, 4, 2)
        radius = 0.5 * np.hypot(shapes.length, shapes.width)
    else:
        radius = shapes.radius
        ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        pts = np.stack([shapes.cx[:, None] + radius[:, None] * np.cos(ang) / np.cos(np.pi / 8),
                        shapes.cy[:, None] + radius[:, None] * np.sin(ang) / np.cos(np.pi / 8)], -1)
    cx, cy = shapes.cx - ox, shapes.cy - oy
    centre = np.arctan2(cy, cx)
    rel = np.arctan2(pts[..., 1] - oy, pts[..., 0] - ox) - centre[:, None]
    rel = (rel + np.pi) % (2 * np.pi) - np.pi
    lo, hi = centre + rel.min(1), centre + rel.max(1)
    dist = np.hypot(cx, cy)
    near = np.maximum(dist - radius, 0.0)
    around = dist < radius + 0.5
    lo = np.where(around, -np.pi, lo)
    hi = np.where(around, np.pi + 1e-6, hi)
    return lo, hi, near


def _column_ranges(f: np.ndarray, lo: float, hi: float) -> list[tuple[int, int]]:
    """Column slices whose world azimuth ``psi = -f`` lies in ``[lo, hi]`` modulo 2 pi;
    ``f`` increases with the column index."""
    if hi - lo >= 2 * np.pi:
        return [(0, len(f))]
    out = []
    m_lo = math.floor((f[0] + lo) / (2 * np.pi))
    m_hi = math.ceil((f[-1] + hi) / (2 * np.pi))
    for m in range(m_lo, m_hi + 1):
        a, b = -hi + 2 * np.pi * m, -lo + 2 * np.pi * m
        j0 = int(np.searchsorted(f, a, "left"))
        j1 = int(np.searchsorted(f, b, "right"))
        if j1 > j0:
            out.append((j0, j1))
    return out
