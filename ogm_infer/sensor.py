"""A sensor setup: which lidar, mounted where, and which wedge of the grid it observes; the
setups a model accepts (its sensor limits) and the check of one against them.

Conventions (docs/ARCHITECTURE.md, "Sensor setup and extrinsic"):

* The **vehicle frame** is the grid's frame: x forward, y left, z up. With the identity
  extrinsic it is the sensor frame, as on KITTI, where every grid lives in the Velodyne frame.
* The **extrinsic** is the sensor's pose in the vehicle frame, ``T_vehicle_sensor``: a
  translation ``x, y, z`` (m) and the rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (degrees, the
  order of KITTI's OXTS angles and of ROS's roll/pitch/yaw). The grid builder maps every point
  through it before anything else, so a tilted or yaw-offset sensor gives level grids along the
  vehicle's heading; rays are cast from the sensor's own position.
* ``sensor_height`` is the sensor above the road (m), not the extrinsic's ``z``, which is its
  height above the vehicle frame's origin (the flat ground plane lies at ``z - sensor_height``).
* The camera field of view (``fov_center_deg`` +- ``fov_width_deg / 2``) is an azimuth wedge
  in the vehicle frame; ``camera_crop`` False keeps the lidar's own horizontal field of view
  (centred on the sensor's +x axis, the extrinsic's yaw).

A model records its own setup in its preprocessing and, as :class:`SensorLimits`, the other
setups it accepts; :func:`check_setup` refuses the rest, naming the limit and the value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from .config_dict import DictConfig
from .errors import ConfigError, ConfigMismatch, FormatError
from .geometry import Pose2D
from .lidar_presets import HDL_64E, lidar_preset, ouster_lidar_spec
from .lidar_spec import LidarSpec


@dataclass(frozen=True)
class Extrinsic(DictConfig):
    """The sensor's pose in the vehicle frame (see the module docstring): metres, degrees."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        values = [getattr(self, f.name) for f in fields(self)]
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise ConfigError(f"Extrinsic values must be finite numbers, got {self}")
        if abs(self.roll_deg) > 90 or abs(self.pitch_deg) > 90:
            raise ConfigError(f"Extrinsic roll and pitch must be within +-90 degrees (an upright "
                              f"sensor), got {self.roll_deg}, {self.pitch_deg}")

    @property
    def is_identity(self) -> bool:
        return self == Extrinsic()

    def rotation(self) -> np.ndarray:
        """3x3 ``R_vehicle_sensor`` = ``Rz(yaw) Ry(pitch) Rx(roll)``."""
        r, p, y = (math.radians(v) for v in (self.roll_deg, self.pitch_deg, self.yaw_deg))
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), \
            math.cos(y), math.sin(y)
        return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                         [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                         [-sp, cp * sr, cp * cr]])

    def matrix(self) -> np.ndarray:
        """4x4 ``T_vehicle_sensor``."""
        T = np.eye(4)
        T[:3, :3] = self.rotation()
        T[:3, 3] = (self.x, self.y, self.z)
        return T

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> "Extrinsic":
        """The extrinsic of a 4x4 rigid ``T_vehicle_sensor`` (a tf lookup)."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise ConfigError("Extrinsic.from_matrix needs a 4x4 rigid transform")
        R = T[:3, :3]
        pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
        roll, yaw = math.atan2(R[2, 1], R[2, 2]), math.atan2(R[1, 0], R[0, 0])
        return cls(*(float(v) for v in T[:3, 3]), math.degrees(roll), math.degrees(pitch),
                   math.degrees(yaw))

    @property
    def tilt_deg(self) -> float:
        """The angle between the sensor's z axis and the vertical (from roll and pitch)."""
        return math.degrees(math.acos(max(-1.0, min(1.0, float(self.rotation()[2, 2])))))

    def vehicle_pose(self, T_world_sensor: np.ndarray) -> Pose2D:
        """The vehicle frame's SE(2) pose (what a stream of this setup is pushed) from the
        sensor's 4x4 pose in the world."""
        return Pose2D.from_matrix4(np.asarray(T_world_sensor, dtype=np.float64)
                                   @ np.linalg.inv(self.matrix()))


@dataclass(frozen=True)
class SensorSetup(DictConfig):
    """One lidar as mounted on one vehicle: its height above the road (m), the camera field of
    view that bounds the grids (degrees, vehicle frame) or none (``camera_crop`` False), the
    lidar itself (:class:`~ogm_infer.lidar_spec.LidarSpec`, a preset of
    :mod:`ogm_infer.lidar_presets` or one's own values) and its extrinsic. These are
    :class:`~ogm_infer.scan_to_grid.PreprocessConfig`'s sensor fields; defaults are KITTI's."""

    sensor_height: float
    fov_center_deg: float
    fov_width_deg: float
    camera_crop: bool = True
    lidar: LidarSpec = HDL_64E
    extrinsic: Extrinsic = field(default_factory=Extrinsic)

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.sensor_height, self.fov_center_deg,
                                               self.fov_width_deg)):
            raise ConfigError(f"SensorSetup must be finite, got {self}")
        if not self.sensor_height > 0 or not 0 < self.fov_width_deg <= 360:
            raise ConfigError(f"SensorSetup needs a positive height and a field of view in "
                              f"(0, 360] degrees, got {self}")
        if not isinstance(self.lidar, LidarSpec) or not isinstance(self.extrinsic, Extrinsic):
            raise ConfigError("SensorSetup.lidar is a LidarSpec and .extrinsic an Extrinsic")

    @property
    def tilt_deg(self) -> float:
        return self.extrinsic.tilt_deg

    @classmethod
    def from_request(cls, own: "SensorSetup", request: dict[str, Any]) -> "SensorSetup":
        """A caller's setup as an API gives it: ``own`` (a model's) with the fields named in
        ``request`` replaced. The lidar is ``"preset"`` (a name of
        :data:`~ogm_infer.lidar_presets.PRESETS`), ``"ouster_metadata"`` (an Ouster unit's
        metadata JSON object) or ``"lidar"`` (a :class:`LidarSpec` record), at most one; the
        other keys are this class's fields (``extrinsic`` as a record). Unknown keys are a
        :class:`~ogm_infer.errors.ConfigError` naming them."""
        request = dict(request)
        sources = [k for k in ("preset", "ouster_metadata", "lidar") if k in request]
        if len(sources) > 1:
            raise ConfigError(f"sensor: {' and '.join(sources)} both name the lidar: give one")
        d = own.to_dict()
        if "preset" in request:
            d["lidar"] = lidar_preset(str(request.pop("preset"))).to_dict()
        elif "ouster_metadata" in request:
            metadata = request.pop("ouster_metadata")
            if not isinstance(metadata, dict):
                raise ConfigError("sensor.ouster_metadata: expected the metadata JSON object")
            try:
                d["lidar"] = ouster_lidar_spec(metadata).to_dict()
            except FormatError as e:   # a file's fault elsewhere, the caller's here
                raise ConfigError(f"sensor.ouster_metadata: {e}") from None
        unknown = sorted(set(request) - set(d))
        if unknown:
            raise ConfigError(f"sensor: unknown keys {unknown} (known: preset, ouster_metadata, "
                              f"{', '.join(sorted(d))})")
        return cls.from_dict({**d, **request})

    def quantities(self) -> dict[str, Any]:
        """The values :class:`SensorLimits` bounds, by limit name."""
        return {"sensor_height": self.sensor_height, "fov_center_deg": self.fov_center_deg,
                "fov_width_deg": self.fov_width_deg, "camera_crop": self.camera_crop,
                "beams": self.lidar.beams.count,
                "vertical_fov_deg": self.lidar.beams.vertical_fov_deg,
                "horizontal_fov_deg": self.lidar.horizontal_fov_deg,
                "tilt_deg": self.tilt_deg}


# Limits added in export format 1.5; an export without one accepts only its own value of it.
LATER_LIMITS = ("camera_crop", "beams", "vertical_fov_deg", "horizontal_fov_deg", "tilt_deg")
# Every limit, by the name of the quantity it bounds (SensorSetup.quantities).
LIMIT_NAMES = ("sensor_height", "fov_center_deg", "fov_width_deg", *LATER_LIMITS)
# Compared with a tolerance: a value computed from the same angles may differ in the last bit.
_SLACK = 1e-9


@dataclass(frozen=True)
class SensorLimits(DictConfig):
    """The sensor setups a model accepts besides its own, each field a closed ``(low, high)``
    range of the quantity of the same name (:meth:`SensorSetup.quantities`): mounting height,
    camera field of view, and from export format 1.5 the number of beams, the vertical field of
    view (highest minus lowest beam), the lidar's horizontal field of view, the tilt and the
    camera crops accepted. A quantity left ``None`` accepts only the model's own value.
    Whoever exports a model states them (``ogm-export --sensor-limits``), having checked the
    model on such setups, typically the setups it was trained on; a model without limits runs
    only with the setup it was trained for. The extrinsic's position and yaw, the azimuth step
    and the range are not limited: the derived preprocessing
    (:mod:`ogm_infer.sensor_preprocess`) absorbs them.

    ``simulated_only`` names the limits whose range reaches beyond what was checked on recorded
    drives (and the model's own setup): beyond it they were validated on simulated drives only
    (:meth:`spanning`'s ``simulated`` setups). It changes nothing the runtime accepts; it says
    how far to trust it."""

    sensor_height: tuple[float, float]
    fov_center_deg: tuple[float, float]
    fov_width_deg: tuple[float, float]
    camera_crop: tuple[bool, ...] | None = None
    beams: tuple[int, int] | None = None
    vertical_fov_deg: tuple[float, float] | None = None
    horizontal_fov_deg: tuple[float, float] | None = None
    tilt_deg: tuple[float, float] | None = None
    simulated_only: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in LIMIT_NAMES:
            r = getattr(self, name)
            if r is None or name == "camera_crop":
                continue
            low, high = r
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise ConfigError(f"SensorLimits.{name} must be a finite (low, high) range, "
                                  f"got {(low, high)}")
        if self.camera_crop is not None and not self.camera_crop:
            raise ConfigError("SensorLimits.camera_crop lists the crops accepted: not empty")
        unstated = [n for n in self.simulated_only if n not in LIMIT_NAMES or getattr(self, n) is None]
        if unstated or len(set(self.simulated_only)) != len(self.simulated_only):
            raise ConfigError(f"SensorLimits.simulated_only names each stated limit once (of "
                              f"{', '.join(LIMIT_NAMES)}), got {list(self.simulated_only)}")

    def outside(self, setup: SensorSetup) -> dict[str, tuple[Any, Any]]:
        """The quantities of ``setup`` outside the limits this states (those left None are not
        looked at): ``{name: (value, accepted)}``."""
        out = {}
        for name, value in setup.quantities().items():
            bound = getattr(self, name)
            if bound is None:
                continue
            inside = value in bound if name == "camera_crop" else \
                bound[0] - _SLACK <= value <= bound[1] + _SLACK
            if not inside:
                out[name] = (value, bound)
        return out

    def to_dict(self) -> dict[str, Any]:
        # Limits left at None are not written: an export whose limits say no more than format
        # 1.2's stays readable by a runtime of that format; so is an empty simulated_only.
        return {k: v for k, v in super().to_dict().items()
                if v is not None and not (k == "simulated_only" and not v)}

    @classmethod
    def spanning(cls, setups: list[SensorSetup],
                 simulated: list[SensorSetup] = ()) -> "SensorLimits":
        """The smallest limits holding every setup of ``setups`` and ``simulated`` (a training
        set's mix). ``setups`` are the model's own and those checked on recorded drives,
        ``simulated`` those seen on simulated drives only: the limits these widen are marked
        :attr:`simulated_only`."""
        if not setups:
            raise ConfigError("SensorLimits.spanning needs at least one setup besides the "
                              "simulated ones (the model's own)")
        recorded, every = cls._span(setups), cls._span([*setups, *simulated])
        return replace(every, simulated_only=tuple(
            n for n in LIMIT_NAMES if getattr(every, n) != getattr(recorded, n)))

    @classmethod
    def _span(cls, setups: list[SensorSetup]) -> "SensorLimits":
        q = [s.quantities() for s in setups]

        def span(name: str) -> tuple[Any, Any]:
            values = [d[name] for d in q]
            return (min(values), max(values))
        return cls(sensor_height=span("sensor_height"), fov_center_deg=span("fov_center_deg"),
                   fov_width_deg=span("fov_width_deg"),
                   camera_crop=tuple(sorted({d["camera_crop"] for d in q})),
                   beams=span("beams"), vertical_fov_deg=span("vertical_fov_deg"),
                   horizontal_fov_deg=span("horizontal_fov_deg"), tilt_deg=span("tilt_deg"))


@dataclass(frozen=True)
class LimitViolation:
    """One quantity of a setup outside what a model accepts: the limit's name, the setup's
    value and what the model accepts, in words."""

    limit: str
    value: Any
    accepted: str

    def __str__(self) -> str:
        return f"{self.limit} {_fmt(self.value)} {self.accepted}"


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


@dataclass(frozen=True)
class EvaluationOverride:
    """Permission to build grids for a setup outside a model's limits, for evaluation only
    (``ogm-eval --outside-limits``): the runtime then records what was outside instead of
    refusing, and the report says so. ``reason`` is written into that report."""

    reason: str

    def __post_init__(self) -> None:
        if not self.reason.strip():
            raise ConfigError("an EvaluationOverride says why (its reason is written into the "
                              "evaluation report)")


class SetupOutsideLimits(ConfigMismatch):
    """A sensor setup the model does not accept; ``violations`` names each limit and value."""

    def __init__(self, message: str, violations: tuple[LimitViolation, ...]) -> None:
        super().__init__(message)
        self.violations = violations


def setup_violations(setup: SensorSetup, own: SensorSetup,
                     limits: SensorLimits | None) -> tuple[LimitViolation, ...]:
    """What of ``setup`` a model with its ``own`` setup and ``limits`` does not accept (empty:
    accepted). Without limits, anything but the model's own setup is a violation."""
    if setup == own:
        return ()
    if limits is None:
        mine, theirs = setup.to_dict(), own.to_dict()
        return tuple(LimitViolation(k, _summary(k, mine[k]), f"(the model's is {_summary(k, theirs[k])})")
                     for k in mine if mine[k] != theirs[k])
    out = []
    mine, theirs = setup.quantities(), own.quantities()
    for name, value in mine.items():
        bound = getattr(limits, name)
        if bound is None:
            if name in LATER_LIMITS and not _same(value, theirs[name]):
                out.append(LimitViolation(name, value, f"is not the model's own {_fmt(theirs[name])} "
                                                       f"(its sensor limits leave {name} at its own)"))
        elif name == "camera_crop":
            if value not in bound:
                out.append(LimitViolation(name, value, f"outside the model's {list(bound)}"))
        else:
            low, high = bound
            if not low - _SLACK <= value <= high + _SLACK:
                out.append(LimitViolation(name, value, f"outside the model's [{_fmt(low)}, {_fmt(high)}]"))
    return tuple(out)


def _same(a: Any, b: Any) -> bool:
    return abs(a - b) <= _SLACK if isinstance(a, float) else a == b


def _summary(name: str, value: Any) -> Any:
    return value["name"] if name == "lidar" else value


def check_setup(setup: SensorSetup, own: SensorSetup, limits: SensorLimits | None,
                override: EvaluationOverride | None = None) -> tuple[LimitViolation, ...]:
    """:class:`SetupOutsideLimits` for a setup the model does not accept, naming every limit and
    value; with an ``override`` (evaluation only) the violations are returned instead."""
    violations = setup_violations(setup, own, limits)
    if violations and override is None:
        if limits is None:
            diff = {v.limit: (v.value, _summary(v.limit, own.to_dict()[v.limit])) for v in violations}
            message = (f"sensor setup differs from the model's (yours, model's): {diff}; this "
                       f"model accepts only its own setup (its metadata has no sensor limits)")
        else:
            message = "sensor setup not accepted by the model: " + "; ".join(map(str, violations))
        raise SetupOutsideLimits(message, violations)
    return violations
