"""One lidar scan to an occupancy grid and its visibility mask, in that scan's sensor frame
(the vehicle frame, for a sensor with an extrinsic: :mod:`ogm_infer.sensor`).

Steps (every knob is a field of :class:`PreprocessConfig`; grid layout from
:mod:`ogm_infer.geometry`):

0. **Mount.** A sensor with an extrinsic other than the identity has its points rotated into
   the vehicle's axes and raised by the extrinsic's z; the grid is laid out in the vehicle
   frame and every range, azimuth and ray below is taken from the sensor's own position.
1. **Crop.** Points inside the rectangle spanned by the grid and the sensor, widened by
   ``ground_margin`` so that ground blocks at the grid's edges have neighbours and obstacles a
   little beyond the far edge still end rays; points nearer than ``blind_radius`` (the car's own
   body and the ring the lowest beam cannot reach) or farther than ``max_range`` are dropped.
2. **Local ground.** A flat height threshold fails on real streets: on the KITTI sample the road
   climbs to the left and a flat plane at ``-sensor_height`` turns the far ground into rings of
   "obstacles". Instead the ground height is estimated per square block of ``ground_block_size``
   metres as the lowest return in it, then made robust: blocks without returns take the lowest
   measured block within ``ground_fill_radius`` blocks (a sparse sensor's rings lie far apart on
   the road, and a block between them seen only on a car's flank must not lend the car's height
   to its empty neighbours), or else their nearest measured neighbour's value, a median filter over blocks removes single-block outliers (a stray
   return below the road, a block seen only on a car's flank), and no block may rise more than
   ``ground_max_step`` above its lowest neighbour, repeated ``ground_step_passes`` times (blocks
   covered by a vehicle or a hedge that hides the road under it). Each point's ground is the
   bilinear interpolation of the block map at its position, so slopes do not step at block edges.
   ``ground_method="flat"`` is the naive ground plane at ``-sensor_height``, kept for comparison.
3. **Occupancy.** Points between ``height_min`` and ``height_max`` above their local ground are
   obstacles; a cell with at least ``min_points_per_cell`` of them is occupied.
4. **Visibility by ray casting.** Azimuth is split into ``azimuth_bins`` bins around the sensor.
   Per bin, the range of the first obstacle return (after a min-filter over
   ``ray_dilation_bins`` neighbouring bins, so that a thin pole or a sparsely sampled flank still
   blocks the rays beside it) ends the ray: cells up to it are free, cells behind it unknown. In a
   bin without obstacle returns, cells are free up to the farthest ground return and unknown
   beyond; returns past the crop (not classified: no ground is estimated there) count like
   ground returns, since the beam crossed the whole grid to reach them. A cell that holds obstacle returns was observed and is visible even when a nearer hit
   in its bin (or a dilated neighbour's) shadows its centre. The blind ring and cells beyond
   ``max_range`` are unknown.
5. **Camera field of view.** As in the paper, a constant occlusion pattern: cells whose centre
   lies outside the front camera's horizontal field of view (``fov_center_deg`` +-
   ``fov_width_deg / 2``, azimuth counter-clockwise from the sensor's +x) are unknown and their
   occupancy is removed. Without ``camera_crop`` the wedge is the lidar's own horizontal field
   of view (all around for a spinning sensor); with both, their overlap.

The per-cell polar coordinates and masks depend only on the ``GridSpec`` and the configuration,
so :class:`GridBuilder` computes them once; :func:`scan_to_grid` is a convenience wrapper for a
single scan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import cv2
import numpy as np

from .config_dict import DictConfig
from .errors import ConfigError, InvalidScan
from .geometry import GridSpec, Pose2D
from .lidar_presets import HDL_64E
from .lidar_spec import LidarSpec
# SensorLimits is imported from here by callers that read a model's setup with its limits.
from .sensor import Extrinsic, SensorLimits, SensorSetup  # noqa: F401

GROUND_METHODS = ("blocks", "flat")


# Cell coordinates beyond this are clipped before the integer cast (any grid is far smaller).
# A block without returns, for the minimum filter of the ground fill (finite: OpenCV's erode).
_NO_GROUND = np.float32(1e6)
_FAR_CELLS = float(2 ** 30)

# cv2.phase is some 35x faster than numpy's arctan2 on float32 (numpy has no SIMD atan2 without
# AVX-512), but approximate: OpenCV's 7th-order polynomial is off by at most about 0.0095 degrees
# (1.66e-4 rad measured over 2e5 random directions). Points whose approximate angle lies farther
# than the margin from a bin edge get the exact angle's bin; the rest (about 10 % at 0.25 degree
# bins) are recomputed with arctan2, so the bins are bit-identical to arctan2's.
_PHASE_MARGIN_RAD = 2.5e-4


def azimuth_bins(x: np.ndarray, y: np.ndarray, bins: int) -> np.ndarray:
    """Azimuth bin of each direction ``(x, y)``: ``floor((arctan2(y, x) + pi) * bins / 2 pi)``
    in the inputs' precision, with ``arctan2(y, x) == pi`` in bin 0 (the same direction as
    ``-pi``). Bit-identical to that formula; float32 inputs take a fast path."""
    x, y = np.asarray(x), np.asarray(y)
    # The fast path is float32's; for a handful of directions its extra passes cost more than
    # arctan2 saves.
    if x.dtype != np.float32 or y.dtype != np.float32 or x.size < 64:
        return _angle_bins(np.arctan2(y, x), bins)
    scale = bins / (2.0 * math.pi)
    # In place: fresh temporaries of a whole scan cost more in page faults than the arithmetic.
    u = cv2.phase(np.ascontiguousarray(x.ravel()), np.ascontiguousarray(y.ravel()))
    u = u.reshape(x.shape)                       # approximate angle in [0, 2 pi)
    u *= np.float32(scale)
    u += np.float32(bins / 2)                    # in bins from -pi: [bins / 2, 3 bins / 2)
    u[u >= bins] -= np.float32(bins)
    edge = np.rint(u)
    np.subtract(u, edge, out=edge)
    np.abs(edge, out=edge)
    near = edge < np.float32(_PHASE_MARGIN_RAD * scale)
    u[near] = (np.arctan2(y[near], x[near]) + math.pi) * scale
    return _wrap_bins(u.astype(np.intp), bins)


def _cell_directions(xc: np.ndarray, yc: np.ndarray, config: "PreprocessConfig"
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Each cell centre's azimuth bin and whether it lies in the camera's field of view, from
    float64 coordinates in the sensor frame: bit-identical to computing them from
    ``arctan2(yc, xc)`` for every cell in the field of view (the others' bins are never read:
    no such cell is observable). The approximate phase decides the rest; ``arctan2`` is computed
    only for the cells near the field of view's edge, where it decides whether they are in it,
    and for the cells near a bin edge that may be in it (in streaming mode this runs for every
    scan)."""
    bins = config.azimuth_bins
    scale = bins / (2.0 * math.pi)
    centre_deg, width_deg = config.observed_wedge()
    centre, half = math.radians(centre_deg), math.radians(width_deg) / 2.0
    approx = cv2.phase(xc, yc)                                     # [0, 2 pi), approximate
    approx[approx > math.pi] -= 2.0 * math.pi                      # (-pi, pi]
    u = (approx + math.pi) * scale
    off = approx - centre
    off -= (2.0 * math.pi) * np.rint(off / (2.0 * math.pi))        # about [-pi, pi]
    np.abs(off, out=off)
    edge = np.abs(off - half) < _PHASE_MARGIN_RAD
    cell_bin = _wrap_bins(u.astype(np.intp), bins)
    in_fov = off <= half
    np.subtract(u, np.rint(u), out=u)
    near = np.abs(u, out=u) < _PHASE_MARGIN_RAD * scale
    near &= in_fov | edge
    near |= edge
    az = np.arctan2(yc[near], xc[near])
    cell_bin[near] = _angle_bins(az, bins)
    az = az[edge[near]]
    in_fov[edge] = np.abs((az - centre + math.pi) % (2.0 * math.pi) - math.pi) <= half
    return cell_bin, in_fov


def _angle_bins(az: np.ndarray, bins: int) -> np.ndarray:
    return _wrap_bins(((az + math.pi) * (bins / (2.0 * math.pi))).astype(np.intp), bins)


def _wrap_bins(b: np.ndarray, bins: int) -> np.ndarray:
    # An angle of exactly pi lands one past the last bin; it is the same direction as bin 0.
    b[b >= bins] = 0
    return b


@dataclass(frozen=True)
class PreprocessConfig(DictConfig):
    """Every knob of scan -> grid. Defaults are KITTI's (Velodyne HDL-64E on the roof, camera 2).

    Lengths in metres in the sensor frame, angles in degrees. Written into the dataset manifest
    and every exported graph's metadata; the runtime refuses a model whose configuration differs.
    """

    sensor_height: float = 1.73         # lidar above the road; the flat ground plane's depth
    ground_method: str = "blocks"       # "blocks" (local ground, see module doc) or "flat"
    ground_block_size: float = 1.0
    ground_margin: float = 6.0          # ground blocks (and obstacles) kept beyond the grid edges
    ground_median_size: int = 3         # median filter over blocks, 1 = off (OpenCV allows 3, 5)
    ground_max_step: float = 0.3        # most a block's ground may rise above its lowest neighbour
    ground_step_passes: int = 4         # how many blocks into a region seen only from above
    ground_fill_radius: int = 0         # empty blocks: lowest measured within; 0 = nearest
    height_min: float = 0.25            # obstacle band above local ground: kerbs stay ground ...
    height_max: float = 2.5             # ... tree canopies and overhangs above a car are ignored
    min_points_per_cell: int = 1
    blind_radius: float = 3.5           # HDL-64E's lowest beam meets the road about 3.7 m out
    max_range: float = 80.0
    fov_center_deg: float = -0.49       # KITTI cam 2 on the sample (KittiCalib.camera_fov)
    fov_width_deg: float = 81.43
    azimuth_bins: int = 1440            # 0.25 deg: about one cell wide at 45 m
    ray_dilation_bins: int = 1
    # The rest of the sensor setup (export format 1.5, ogm_infer.sensor): whether the camera's
    # field of view bounds the grids, the lidar, and the sensor's pose in the vehicle frame.
    camera_crop: bool = True
    lidar: LidarSpec = HDL_64E
    extrinsic: Extrinsic = Extrinsic()

    def __post_init__(self) -> None:
        problems = []
        if self.ground_method not in GROUND_METHODS:
            problems.append(f"ground_method must be one of {GROUND_METHODS}, "
                            f"got {self.ground_method!r}")
        for name in ("sensor_height", "ground_block_size", "ground_max_step", "max_range",
                     "fov_width_deg"):
            if not getattr(self, name) > 0:
                problems.append(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("ground_margin", "blind_radius", "height_min", "ground_step_passes",
                     "ray_dilation_bins", "ground_fill_radius"):
            if not getattr(self, name) >= 0:
                problems.append(f"{name} must be non-negative, got {getattr(self, name)}")
        if self.ground_median_size not in (1, 3, 5):
            problems.append(f"ground_median_size must be 1, 3 or 5, got {self.ground_median_size}")
        if not self.height_max > self.height_min:
            problems.append(f"height_max ({self.height_max}) must exceed "
                            f"height_min ({self.height_min})")
        if not self.max_range > self.blind_radius:
            problems.append(f"max_range ({self.max_range}) must exceed "
                            f"blind_radius ({self.blind_radius})")
        if self.fov_width_deg > 360:
            problems.append(f"fov_width_deg must be at most 360, got {self.fov_width_deg}")
        if self.min_points_per_cell < 1:
            problems.append(f"min_points_per_cell must be at least 1, "
                            f"got {self.min_points_per_cell}")
        if self.azimuth_bins < 8:
            problems.append(f"azimuth_bins must be at least 8, got {self.azimuth_bins}")
        if not all(math.isfinite(float(getattr(self, f.name))) for f in fields(self)
                   if f.type in ("float", "int")):
            problems.append("every numeric field must be finite")
        if not isinstance(self.lidar, LidarSpec) or not isinstance(self.extrinsic, Extrinsic):
            problems.append("lidar must be a LidarSpec and extrinsic an Extrinsic")
        if problems:
            raise ConfigError("invalid PreprocessConfig: " + "; ".join(problems))
        self.observed_wedge()

    def to_dict(self) -> dict[str, Any]:
        # The fields of format 1.5 are written only where they differ from KITTI's: the records
        # of KITTI setups (dataset manifests, export metadata) stay as they were, and older
        # readers still read them.
        d = super().to_dict()
        for name in _LATER_FIELDS:
            if getattr(self, name) == _KITTI_DEFAULTS[name]:
                del d[name]
        return d

    @property
    def road_z(self) -> float:
        """The flat road's height in the grid's frame (``ground_method="flat"``)."""
        return self.extrinsic.z - self.sensor_height

    def observed_wedge(self) -> tuple[float, float]:
        """``(centre_deg, width_deg)``: the azimuths the grids observe, in the vehicle frame:
        the camera's field of view (when ``camera_crop``) within the lidar's own horizontal
        field of view, which is centred on the sensor's +x axis."""
        lidar_width = self.lidar.horizontal_fov_deg
        if lidar_width >= 360.0:
            return (self.fov_center_deg, self.fov_width_deg) if self.camera_crop else (0.0, 360.0)
        lidar_centre = self.extrinsic.yaw_deg
        if not self.camera_crop:
            return (lidar_centre, lidar_width)
        return _arc_overlap(self.fov_center_deg, self.fov_width_deg, lidar_centre, lidar_width)

    def sensor_setup(self) -> SensorSetup:
        """The part of this configuration that describes the sensor rather than the method."""
        return SensorSetup(**{name: getattr(self, name) for name in SENSOR_FIELDS})

    def with_sensor(self, setup: SensorSetup) -> "PreprocessConfig":
        """This configuration for another sensor setup, every other knob unchanged (the knobs
        the setup decides are :func:`ogm_infer.sensor_preprocess.preprocess_for_setup`'s)."""
        return replace(self, **{name: getattr(setup, name) for name in SENSOR_FIELDS})


# PreprocessConfig's fields that are the sensor setup's (SensorSetup's fields, in its order).
SENSOR_FIELDS = tuple(f.name for f in fields(SensorSetup))
# Fields added in export format 1.5, and the values every earlier record meant.
_LATER_FIELDS = ("ground_fill_radius", "camera_crop", "lidar", "extrinsic")
_KITTI_DEFAULTS = {f.name: f.default for f in fields(PreprocessConfig)}


def _arc_overlap(c1: float, w1: float, c2: float, w2: float) -> tuple[float, float]:
    """The one arc two azimuth arcs ``(centre, width)`` (degrees, widths under 360) share."""
    d = (c1 - c2 + 180.0) % 360.0 - 180.0          # arc 1's centre from arc 2's
    lo, hi = max(d - w1 / 2, -w2 / 2), min(d + w1 / 2, w2 / 2)
    # Arc 1 may also reach round the back into arc 2 from the other side.
    other = [max(d + s - w1 / 2, -w2 / 2) < min(d + s + w1 / 2, w2 / 2) for s in (-360.0, 360.0)]
    if hi <= lo or any(other):
        raise ConfigError(f"the camera's field of view ({c1:g} +- {w1 / 2:g} deg) and the "
                          f"lidar's ({c2:g} +- {w2 / 2:g} deg) do not overlap in one arc")
    return (c2 + (lo + hi) / 2, hi - lo)


@dataclass(frozen=True)
class _RayWedge:
    """The directions whose azimuth bins an observable cell can use: the camera's field of view,
    widened by the ray dilation and two more bins (a return's bin, not its exact azimuth,
    decides). A direction ``(x, y)`` with range ``r`` is in it when its cosine to the wedge's
    axis is at least ``cos_half``: ``x cx + y cy >= 0`` and ``(x cx + y cy)^2 >= cos_half^2 r^2``."""

    cx: np.float32
    cy: np.float32
    cos_half_sq: np.float32

    @classmethod
    def of(cls, config: "PreprocessConfig") -> "_RayWedge | None":
        centre_deg, width_deg = config.observed_wedge()
        bin_width = 2.0 * math.pi / config.azimuth_bins
        half = math.radians(width_deg) / 2.0 + (config.ray_dilation_bins + 2) * bin_width
        if half >= math.pi / 2:     # a wedge of half a turn or more: every return may count
            return None
        c = math.radians(centre_deg)
        return cls(np.float32(math.cos(c)), np.float32(math.sin(c)), np.float32(math.cos(half) ** 2))

    def contains(self, x: np.ndarray, y: np.ndarray, r2: np.ndarray) -> np.ndarray:
        d = x * self.cx + y * self.cy
        return (d >= 0) & (d * d >= self.cos_half_sq * r2)


@dataclass
class GridFrame:
    """One scan's grid in its own sensor frame: ``occupied`` and ``visible``, ``(H, W)`` bool.

    :class:`GridBuilder` marks a cell occupied only where it is also visible."""

    occupied: np.ndarray
    visible: np.ndarray

    def __post_init__(self) -> None:
        for name in ("occupied", "visible"):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != bool or a.ndim != 2:
                raise ValueError(f"GridFrame.{name} must be a 2-D bool array, got "
                                 f"{getattr(a, 'dtype', type(a))} {getattr(a, 'shape', '')}")
        if self.occupied.shape != self.visible.shape:
            raise ValueError(f"GridFrame occupied {self.occupied.shape} and visible "
                             f"{self.visible.shape} differ in shape")

    def input_grid(self) -> np.ndarray:
        """The model's input encoding: ``float32(occupied & visible)`` (unknown encoded as free)."""
        return (self.occupied & self.visible).astype(np.float32)


def validate_scan(points: Any) -> np.ndarray:
    """``points`` if it is a finite ``(N, 4)`` float32 array, else :class:`InvalidScan`."""
    if not isinstance(points, np.ndarray):
        raise InvalidScan(f"a scan must be a numpy array, got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] != 4:
        raise InvalidScan(f"a scan must have shape (N, 4) (x, y, z, reflectance), "
                          f"got {points.shape}")
    if points.dtype != np.float32:
        raise InvalidScan(f"a scan must be float32, got {points.dtype} "
                          "(use points.astype(np.float32))")
    # Any NaN or inf makes the sum non-finite (and rarely an overflow of finite values does):
    # only then is each value checked.
    with np.errstate(over="ignore", invalid="ignore"):
        total = np.sum(points, dtype=np.float32)
    if not np.isfinite(total) and not np.isfinite(points).all():
        bad = int((~np.isfinite(points)).any(axis=1).sum())
        raise InvalidScan(f"a scan must be finite: {bad} of {len(points)} points hold NaN or inf")
    return points


@dataclass(frozen=True)
class GridPlacement:
    """Where a grid lies relative to the scan's sensor, for grids not in the sensor's own frame.

    The grid is the :class:`GridSpec` laid out in a *lattice frame* whose pose in the sensor frame
    is ``lattice_in_sensor``, shifted by whole cells: its cell ``(row, col)`` is the lattice
    frame's cell ``(row - row_offset, col - col_offset)``. The scan is classified (crop, ground,
    obstacles, rays) on the raster around the lattice grid at ``raster_row_offset,
    raster_col_offset`` (default: the grid's own offsets), and the grid is a window of that, so
    rasterising a scan at two offsets of one lattice frame gives grids that are exact whole-cell
    shifts of each other, which is what the rolling frame (:mod:`ogm_infer.rolling`) needs.
    The identity placement is the sensor's own grid."""

    lattice_in_sensor: Pose2D = Pose2D(0.0, 0.0, 0.0)
    row_offset: int = 0
    col_offset: int = 0
    raster_row_offset: int | None = None
    raster_col_offset: int | None = None

    @property
    def raster_offsets(self) -> tuple[int, int]:
        return (self.row_offset if self.raster_row_offset is None else self.raster_row_offset,
                self.col_offset if self.raster_col_offset is None else self.raster_col_offset)


@dataclass(frozen=True)
class PlacementGeometry:
    """The per-placement geometry of one grid: per-cell range, azimuth bin and observability
    from the sensor, and the ground blocks tiling the raster."""

    cell_range: np.ndarray      # (H * W,) float32
    cell_bin: np.ndarray        # (H * W,) intp
    observable: np.ndarray      # (H, W) bool
    blocks: tuple[int, int]
    block_of_cell: np.ndarray   # (raster rows * raster cols,) intp
    block_map: tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True, eq=False)
class ScanPoints:
    """One validated scan as :class:`GridBuilder` reads it, made once
    (:meth:`GridBuilder.points`) for every grid built from it: the coordinates as contiguous
    rows (in the vehicle's axes for a mounted sensor, from the sensor's position), and what does
    not depend on where a grid lies: the returns within range, those that may bound a ray (in
    range and inside the camera's wedge, :class:`_RayWedge`) and their range and azimuth bin.
    Streaming mode builds several grids of one scan: its frame's and each re-anchor's."""

    x: np.ndarray           # (N,) float32
    y: np.ndarray
    z: np.ndarray
    in_range: np.ndarray    # (N,) bool: blind_radius <= range <= max_range
    ray: np.ndarray         # (N,) bool: in range and in the wedge (all in range without one)
    ray_range: np.ndarray   # (N,) float32 range from the sensor
    ray_bin: np.ndarray     # (N,) int32 azimuth bin where ``ray``, 0 elsewhere
    reader: tuple[Any, ...]  # what read them: the configuration and the wedge

    def __len__(self) -> int:
        return len(self.x)


@dataclass(frozen=True)
class _Mount:
    """A sensor that is not the grid's frame (an extrinsic other than the identity). Points are
    rotated into the vehicle's axes about the sensor and raised by the extrinsic's z, so the
    sensor stays at their origin for ranges and azimuths; the grid is the vehicle frame, whose
    pose seen from there is ``-(x, y)``."""

    rotation: np.ndarray            # (3, 3) float32 R_vehicle_sensor
    z: np.float32
    vehicle_in_sensor: Pose2D

    @classmethod
    def of(cls, extrinsic: Extrinsic) -> "_Mount | None":
        if extrinsic.is_identity:
            return None
        return cls(extrinsic.rotation().astype(np.float32), np.float32(extrinsic.z),
                   Pose2D(-extrinsic.x, -extrinsic.y, 0.0))

    def level(self, points: np.ndarray) -> np.ndarray:
        out = np.empty_like(points)
        out[:, :3] = points[:, :3] @ self.rotation.T
        out[:, 2] += self.z
        out[:, 3] = points[:, 3]
        return out

    def placement(self, placement: GridPlacement) -> GridPlacement:
        """``placement`` (relative to the vehicle frame) as seen from the levelled sensor."""
        return replace(placement,
                       lattice_in_sensor=self.vehicle_in_sensor.compose(placement.lattice_in_sensor))


class GridBuilder:
    """Scan -> :class:`GridFrame` for one ``GridSpec`` and configuration; reuse it across scans.

    Points are binned once into a *raster*: the grid's own cells, extended by the ground margin
    (and to the sensor, if the grid does not contain it). Ground blocks, the per-cell ground
    height and occupancy all live on that raster, so each point needs one cell index.

    ``builder(points)`` builds the grid in the sensor's frame with the geometry computed once
    here; ``builder.build(points, placement)`` builds it in another frame (a
    :class:`GridPlacement`), computing that placement's geometry for the scan. Both take the
    points as an ``(N, 4)`` array or as the :class:`ScanPoints` ``builder.points(points)`` made
    of it, which a caller building several grids of one scan reads once."""

    def __init__(self, spec: GridSpec, config: PreprocessConfig | None = None,
                 rays_in_view_only: bool = True) -> None:
        """``rays_in_view_only=False`` casts the rays of every return, not only of those in the
        camera's wedge: the same grids, slower (the reference the speed-up is tested against)."""
        self.spec = spec
        self.config = config = config if config is not None else PreprocessConfig()
        r = spec.resolution

        # Raster padding in cells: the margin, plus whatever reaches the sensor (x = y = 0).
        m = math.ceil(config.ground_margin / r - 1e-9)
        self._pad_top = m + max(0, math.ceil(-spec.x_max / r))
        self._pad_left = m + max(0, math.ceil(-spec.y_max / r))
        pad_bottom = m + max(0, math.ceil(spec.x_min / r))
        pad_right = m + max(0, math.ceil(spec.y_min / r))
        self._raster = (self._pad_top + spec.rows + pad_bottom,
                        self._pad_left + spec.cols + pad_right)
        self._hi_x = spec.x_max + self._pad_top * r
        self._hi_y = spec.y_max + self._pad_left * r
        self._mount = _Mount.of(config.extrinsic)
        # The grid's own placement seen from the sensor: the identity, or the vehicle frame.
        self._own_placement = GridPlacement() if self._mount is None else \
            self._mount.placement(GridPlacement())
        self._identity = self.geometry(self._own_placement)
        self._wedge = _RayWedge.of(config) if rays_in_view_only else None
        self._reader = (config, self._wedge)

    # --- per-placement geometry -----------------------------------------------------------------
    def geometry(self, placement: GridPlacement) -> PlacementGeometry:
        """The geometry of the grid laid out as ``placement`` says (:meth:`build` computes it
        for every scan placed away from the sensor frame)."""
        spec, config = self.spec, self.config
        r = spec.resolution
        # Cell centres from the lattice frame's integer cell indices, so that one lattice cell
        # gets bit-identical geometry at every offset.
        # x is a row's and y a column's: an (H, 1) and a (1, W) array, broadcast.
        xl, yl = spec.cell_to_metric((np.arange(spec.rows) - placement.row_offset)[:, None],
                                     (np.arange(spec.cols) - placement.col_offset)[None, :])
        p = placement.lattice_in_sensor
        if p == Pose2D(0.0, 0.0, 0.0):
            xc, yc = np.broadcast_arrays(xl, yl)
            xc, yc = xc.copy(), yc.copy()
        else:
            c, s = math.cos(p.yaw), math.sin(p.yaw)
            xc = c * xl - s * yl
            xc += p.x
            yc = s * xl + c * yl
            yc += p.y
        # cv2.magnitude is 20x faster than np.hypot and differs from it by at most an ulp of
        # float64, which no float32 range kept here has shown (0 of 2e7 placed cells).
        cell_range = cv2.magnitude(xc, yc)
        cell_bin, in_fov = _cell_directions(xc, yc, config)
        observable = (in_fov & (cell_range >= config.blind_radius)
                      & (cell_range <= config.max_range))

        # Ground blocks tile the lattice frame from its raster's far/left corner (so one lattice
        # cell belongs to the same block at every raster offset); each raster cell belongs to the block
        # holding its centre and samples the block map bilinearly (block centres at integers).
        b = config.ground_block_size
        per = r / b
        axes = []
        for n, off in zip(self._raster, placement.raster_offsets):
            first = math.floor(-off * per + 1e-9)
            count = max(2, math.ceil((n - off) * per - 1e-9) - first)
            u = (np.arange(n) - off + 0.5) * per
            bu = np.minimum(np.floor(u).astype(np.int64) - first, count - 1)
            axes.append((count, bu, (u - 0.5 - first).astype(np.float32)))
        (nb0, bu, mu), (nb1, bv, mv) = axes
        block_of_cell = (bu[:, None] * nb1 + bv[None, :]).astype(np.intp).ravel()
        map_v, map_u = np.meshgrid(mv, mu)
        return PlacementGeometry(cell_range.astype(np.float32).ravel(), cell_bin.ravel(),
                       observable, (nb0, nb1), block_of_cell, (map_v, map_u))

    # --- building -------------------------------------------------------------------------------
    def points(self, points: np.ndarray | ScanPoints) -> ScanPoints:
        """The scan ``points`` (``(N, 4)`` float32 in the sensor frame, validated here) as every
        grid of it reads them: made once, it serves any number of :meth:`build` calls."""
        if isinstance(points, ScanPoints):
            if points.reader is not self._reader and points.reader != self._reader:
                raise ValueError("these ScanPoints were read by a builder of another "
                                 "configuration")
            return points
        validate_scan(points)
        if self._mount is not None:
            points = self._mount.level(points)
        cfg = self.config
        # Contiguous coordinate rows (a copy: the caller may reuse its buffer): numpy runs
        # several times faster on them than on columns.
        x, y, z = np.ascontiguousarray(points[:, :3].T)
        # Huge finite coordinates (validate_scan lets them through) overflow to inf here and
        # fall out of range: no warning for them.
        with np.errstate(over="ignore", invalid="ignore"):
            r2 = x * x + y * y
            in_range = (r2 >= cfg.blind_radius ** 2) & (r2 <= cfg.max_range ** 2)
            # Rays are cast only where the camera looks: returns outside its wedge end no ray
            # that an observable cell lies on, and skipping them saves most of the azimuth work.
            wedge = self._wedge
            ray = in_range if wedge is None else in_range & wedge.contains(x, y, r2)
        rays = np.flatnonzero(ray)
        ray_bin = np.zeros(len(x), np.int32)
        ray_bin[rays] = azimuth_bins(x[rays], y[rays], cfg.azimuth_bins)
        return ScanPoints(x, y, z, in_range, ray, np.sqrt(r2), ray_bin, self._reader)

    def __call__(self, points: np.ndarray | ScanPoints) -> GridFrame:
        if self._mount is not None:
            return self.build(points, GridPlacement())
        pts = self.points(points)
        return self._rasterise(pts, pts.x, pts.y, (0, 0), (0, 0), self._identity)

    def build(self, points: np.ndarray | ScanPoints, placement: GridPlacement) -> GridFrame:
        """The grid of ``points`` (in the sensor frame) laid out as ``placement`` says. Its
        per-cell polar geometry is computed for this scan (the sensor is no longer at the grid's
        bottom middle, nor aligned with it)."""
        pts = self.points(points)
        if self._mount is not None:
            placement = self._mount.placement(placement)
        elif placement == GridPlacement():
            return self(pts)
        x, y = pts.x, pts.y
        # Points in the lattice frame: p_lattice = T_lattice_sensor p_sensor (float32, as above).
        inv = placement.lattice_in_sensor.inverse()
        c, s = np.float32(math.cos(inv.yaw)), np.float32(math.sin(inv.yaw))
        gx, gy = c * x, s * x
        gx -= s * y
        gx += np.float32(inv.x)
        gy += c * y
        gy += np.float32(inv.y)
        ro = placement.raster_offsets
        return self._rasterise(pts, gx, gy, ro,
                               (placement.row_offset - ro[0], placement.col_offset - ro[1]),
                               self._identity if placement == self._own_placement
                               else self.geometry(placement))

    def _rasterise(self, pts: ScanPoints, gx: np.ndarray, gy: np.ndarray,
                   raster_offset: tuple[int, int], window: tuple[int, int],
                   layout: PlacementGeometry) -> GridFrame:
        """The pipeline of the module docstring. ``pts``: the points in the sensor frame (range
        and azimuth); ``gx, gy``: in the lattice frame, whose raster cell ``(i, j)`` is the
        classification raster's cell ``(i, j) + raster_offset``; the grid is that raster's
        window moved by ``window`` cells from the usual one."""
        cfg, spec = self.config, self.spec
        inv_r = 1.0 / spec.resolution
        # Raster cells as integers first, cropped as integers: a whole-cell offset moves every
        # point by exactly that many cells, and no rounding can index past the raster. The
        # clip keeps the cast defined for far points (they stay outside the crop).
        row = self._raster_index(self._hi_x, gx, inv_r, raster_offset[0])
        col = self._raster_index(self._hi_y, gy, inv_r, raster_offset[1])
        # Negative indices read as unsigned are past the raster too: one comparison per axis.
        in_crop = row.view(np.uintp) < self._raster[0]
        in_crop &= col.view(np.uintp) < self._raster[1]
        kept = np.flatnonzero(in_crop & pts.in_range)
        z = pts.z[kept]
        cell = row[kept]
        cell *= self._raster[1]
        cell += col[kept]

        above = z - self._ground_height(cell, z, layout)
        obstacle = (above >= cfg.height_min) & (above <= cfg.height_max)
        ground = above < cfg.height_min

        occupied = self._occupied_cells(cell[obstacle], layout, window)
        # Returns past the crop bound rays too (ScanPoints.ray: in range and in the wedge).
        ray = pts.ray[kept]
        beyond = np.flatnonzero(pts.ray & ~in_crop)
        reach = self._ray_reach(pts, kept[obstacle & ray],
                                np.concatenate([kept[ground & ray], beyond]))
        visible = (layout.cell_range <= reach[layout.cell_bin]).reshape(spec.shape)
        visible &= layout.observable
        visible |= occupied
        return GridFrame(occupied, visible)

    @staticmethod
    def _raster_index(hi: float, g: np.ndarray, inv_r: float, offset: int) -> np.ndarray:
        """``floor(clip((hi - g) / r)) + offset`` as integers, in place in one temporary."""
        t = np.subtract(hi, g)
        t *= inv_r
        np.clip(t, -_FAR_CELLS, _FAR_CELLS, out=t)
        index = np.floor(t, out=t).astype(np.intp)
        index += offset
        return index

    # --- ground -------------------------------------------------------------------------------
    def _ground_height(self, cell: np.ndarray, z: np.ndarray,
                       layout: PlacementGeometry) -> np.ndarray | float:
        """Local ground height under each point (``cell``: raster indices)."""
        cfg = self.config
        if cfg.ground_method == "flat":
            return cfg.road_z
        lowest = np.full(layout.blocks[0] * layout.blocks[1], np.inf, dtype=np.float32)
        np.minimum.at(lowest, layout.block_of_cell[cell], z)
        blocks = self._smooth_ground(lowest.reshape(layout.blocks))
        per_cell = cv2.remap(blocks, *layout.block_map, interpolation=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE)
        return per_cell.ravel()[cell]

    def _smooth_ground(self, lowest: np.ndarray) -> np.ndarray:
        cfg = self.config
        measured = np.isfinite(lowest)
        if not measured.any():
            return np.full(lowest.shape, cfg.road_z, dtype=np.float32)
        if cfg.ground_fill_radius > 0:
            r = cfg.ground_fill_radius
            low = cv2.erode(np.where(measured, lowest, _NO_GROUND), np.ones((2 * r + 1,) * 2, np.uint8))
            near = ~measured & (low < _NO_GROUND)
            lowest = np.where(near, low, lowest)
            measured = measured | near
        # Each empty block takes the value of its nearest measured block.
        _, labels = cv2.distanceTransformWithLabels((~measured).view(np.uint8), cv2.DIST_L2, 3,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        lut = np.zeros(int(labels.max()) + 1, dtype=np.float32)
        lut[labels[measured]] = lowest[measured]
        g = lut[labels]
        if cfg.ground_median_size > 1:
            g = cv2.medianBlur(g, cfg.ground_median_size)
        kernel = np.ones((3, 3), np.uint8)
        step = np.float32(cfg.ground_max_step)
        for _ in range(cfg.ground_step_passes):
            g = np.minimum(g, cv2.erode(g, kernel, borderType=cv2.BORDER_REPLICATE) + step)
        return g

    # --- occupancy and rays -------------------------------------------------------------------
    def _occupied_cells(self, cell: np.ndarray, layout: PlacementGeometry,
                        window: tuple[int, int] = (0, 0)) -> np.ndarray:
        spec = self.spec
        counts = np.bincount(cell, minlength=self._raster[0] * self._raster[1])
        counts = counts.reshape(self._raster)
        top, left = self._pad_top - window[0], self._pad_left - window[1]
        if (top, left) != (self._pad_top, self._pad_left):   # a window off the usual one
            pad = max(abs(window[0]), abs(window[1]))
            counts = np.pad(counts, pad)
            top, left = top + pad, left + pad
        counts = counts[top:top + spec.rows, left:left + spec.cols]
        return (counts >= self.config.min_points_per_cell) & layout.observable

    def _ray_reach(self, pts: ScanPoints, hits: np.ndarray, free: np.ndarray) -> np.ndarray:
        """Per azimuth bin, the range up to which cells are free: the first obstacle return
        (indices ``hits`` of ``pts``), or where there is none the farthest other return
        (``free``)."""
        n = self.config.azimuth_bins
        first_hit = np.full(n, np.inf, dtype=np.float32)
        np.minimum.at(first_hit, pts.ray_bin[hits], pts.ray_range[hits])
        blocked = first_hit.copy()
        for s in range(1, self.config.ray_dilation_bins + 1):
            blocked = np.minimum(blocked, np.minimum(np.roll(first_hit, s), np.roll(first_hit, -s)))
        farthest = np.zeros(n, dtype=np.float32)
        np.maximum.at(farthest, pts.ray_bin[free], pts.ray_range[free])
        return np.where(np.isfinite(blocked), blocked, farthest)


def scan_to_grid(points: np.ndarray, spec: GridSpec, config: PreprocessConfig) -> GridFrame:
    """One scan to its :class:`GridFrame`. For a stream of scans, build one :class:`GridBuilder`
    and call it per scan: it keeps the per-cell geometry between calls."""
    return GridBuilder(spec, config)(points)
