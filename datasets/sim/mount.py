"""The lidar a simulated drive carries and where it is mounted.

By default a drive carries KITTI's HDL-64E where KITTI's car has it (1.73 m, level; the
simulator's own :class:`~.lidar.LidarConfig`). A :class:`SensorMix` instead draws, per drive and
from the drive's own random stream (so the scene is the same whatever is drawn), one preset of
:mod:`ogm_infer.lidar_presets`, a mounting height and a small roll and pitch. The scene is then
ray-cast from that mount: the sensor sits ``height`` above the road (its KITTI lever arm to the
IMU raised or lowered along the car's vertical), tilted against the car by roll and pitch. Points
are written in the tilted sensor's frame, the mount's IMU-to-lidar calibration into the drive's
own ``calib_imu_to_velo.txt``, and the sensor setup (the grids' extrinsic is the tilt) into its
``synth.json``.

Per preset, the simulator's range noise is the datasheet's range accuracy (HDL-64E and HDL-32E
under 2 cm, VLP-16, VLP-32C and OS1 about 3 cm, one sigma), the azimuth step the preset's,
and the dropout the default's 5 %: no datasheet gives one. Only KITTI's own mount keeps KITTI's
self-occlusion sectors (they were read off the real car); other mounts see no ego body, whose
ring the blind radius covers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ogm_infer.config_dict import DictConfig
from ogm_infer.lidar_presets import HDL_64E, lidar_preset
from ogm_infer.lidar_spec import LidarSpec
from ogm_infer.scan_to_grid import PreprocessConfig
from ogm_infer.sensor import Extrinsic
from .lidar import KITTI_SELF_OCCLUSION, LidarConfig

KITTI_HEIGHT_M = PreprocessConfig().sensor_height
# Range noise (m, one sigma) by preset: the datasheets' range accuracy.
RANGE_NOISE_M = {"hdl64e": 0.02, "hdl32e": 0.02, "vlp16": 0.03, "vlp32c": 0.03, "os1-64": 0.03,
                 "os1-128": 0.03}
# The heights and tilts the simulator draws within (a small car to a robotaxi's roof).
HEIGHT_RANGE_M = (1.0, 2.2)
TILT_MAX_DEG = 5.0


@dataclass(frozen=True)
class SensorMix(DictConfig):
    """The sensors a set of drives mixes (module docstring): presets by name, mounting heights
    drawn uniformly in ``[height_min, height_max]`` (m), roll and pitch uniformly within
    ``+-tilt_max_deg``. No ``sensors``: KITTI's HDL-64E on KITTI's mount."""

    sensors: tuple[str, ...] = ()
    height_min: float = KITTI_HEIGHT_M
    height_max: float = KITTI_HEIGHT_M
    tilt_max_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in self.sensors:
            lidar_preset(name)
        low, high = HEIGHT_RANGE_M
        if not low <= self.height_min <= self.height_max <= high:
            raise ValueError(f"SensorMix heights must satisfy {low} <= height_min <= height_max "
                             f"<= {high}, got {self.height_min}, {self.height_max}")
        if not 0.0 <= self.tilt_max_deg <= TILT_MAX_DEG:
            raise ValueError(f"SensorMix.tilt_max_deg must be in [0, {TILT_MAX_DEG}], got "
                             f"{self.tilt_max_deg}")


@dataclass(frozen=True)
class Mount:
    """One drive's lidar and where it sits: ``height`` above the road, tilted by ``roll_deg``
    and ``pitch_deg`` against the car."""

    lidar: LidarSpec
    height: float
    roll_deg: float = 0.0
    pitch_deg: float = 0.0

    @property
    def extrinsic(self) -> Extrinsic:
        """The sensor in the grids' vehicle frame: the level frame at the sensor's position."""
        return Extrinsic(roll_deg=self.roll_deg, pitch_deg=self.pitch_deg)

    @property
    def is_kittis(self) -> bool:
        return (self.lidar == HDL_64E and self.height == KITTI_HEIGHT_M
                and self.extrinsic.is_identity)

    def record(self) -> dict:
        """The mount as a drive's ``synth.json`` holds it (:mod:`ogm_datasets.drive_setup`)."""
        return {"sensor_height": self.height, "lidar": self.lidar.to_dict(),
                "extrinsic": self.extrinsic.to_dict()}

    def lidar_config(self, base: LidarConfig) -> LidarConfig:
        """The simulator's lidar for this mount: the preset's beams, azimuth step, range and
        noise; everything else (albedos, calibration residuals, rate) ``base``'s."""
        occlusion = base.self_occlusion if self.is_kittis else ()
        return replace(base, elevations_deg=tuple(float(v) for v in self.lidar.beams.elevations()),
                       columns=self.lidar.columns, max_range=self.lidar.max_range,
                       range_noise=RANGE_NOISE_M.get(self.lidar.name, base.range_noise),
                       self_occlusion=occlusion)

    def T_velo_imu(self, kitti_T_velo_imu: np.ndarray) -> np.ndarray:
        """The IMU-to-lidar calibration of this mount, from KITTI's: the lidar raised by
        ``height - 1.73`` m along the IMU's vertical, then tilted about its own origin."""
        T_imu_vehicle = np.linalg.inv(kitti_T_velo_imu)
        T_imu_vehicle[2, 3] += self.height - KITTI_HEIGHT_M     # the IMU stands level on the car
        return np.linalg.inv(T_imu_vehicle @ self.extrinsic.matrix())


def draw_mount(mix: SensorMix, rng: np.random.Generator) -> Mount | None:
    """One drive's mount from ``mix`` (None: the simulator's default lidar on KITTI's mount)."""
    if not mix.sensors:
        return None
    name = mix.sensors[int(rng.integers(len(mix.sensors)))]
    height = float(rng.uniform(mix.height_min, mix.height_max))
    roll, pitch = (float(v) for v in rng.uniform(-mix.tilt_max_deg, mix.tilt_max_deg, 2))
    return Mount(lidar_preset(name), round(height, 3), round(roll, 2), round(pitch, 2))


def parse_heights(text: str) -> tuple[float, float]:
    """``"1.4:2.2"`` or ``"1.9"`` as ``(low, high)`` metres."""
    parts = text.split(":")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        raise ValueError(f"heights {text!r}: give LOW:HIGH or one height in metres") from None
    if len(values) not in (1, 2) or not all(math.isfinite(v) for v in values):
        raise ValueError(f"heights {text!r}: give LOW:HIGH or one height in metres")
    return (values[0], values[-1])
