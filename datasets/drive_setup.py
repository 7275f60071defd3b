"""The sensor setup a drive was recorded with, read from the drive where it says: a simulated
drive's ``synth.json`` (the lidar, mounting height and tilt the simulator drew for it), a
thinned KITTI drive's ``thin.json`` (KITTI's HDL-64E with every n-th laser), otherwise the
setup the caller gives (a recorded drive does not say).

``ogm-prepare kitti`` builds each drive's grids with the preprocessing of its own setup
(:func:`ogm_infer.sensor_preprocess.preprocess_for_setup`) and records the setups a dataset
mixes in its manifest.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from ogm_infer.errors import ConfigError
from ogm_infer.lidar_spec import BeamLayout, LidarSpec
from ogm_infer.sensor import Extrinsic, SensorSetup
from .kitti import KittiFormatError, read_thin_record
from .sim.record import SynthRecordError, read_synth_record

# The key of a simulated drive's synth.json that holds the mount it was drawn.
SENSOR_KEY = "sensor"


def thinned_lidar(lidar: LidarSpec, every: int) -> LidarSpec:
    """``lidar`` with every ``every``-th laser kept, top first."""
    kept = tuple(float(v) for v in lidar.beams.elevations()[::every])
    return LidarSpec(name=f"{lidar.name}-rings{len(kept)}", beams=BeamLayout.of(kept),
                     azimuth_resolution_deg=lidar.azimuth_resolution_deg,
                     max_range=lidar.max_range, horizontal_fov_deg=lidar.horizontal_fov_deg)


def drive_sensor_setup(drive_dir: Path, given: SensorSetup) -> SensorSetup:
    """The setup of the drive at ``drive_dir``; the camera's field of view is always
    ``given``'s (the camera is the car's, not the lidar's)."""
    try:
        synth = read_synth_record(drive_dir)
    except SynthRecordError as e:
        raise KittiFormatError(str(e)) from None
    mount = synth.get(SENSOR_KEY) if synth is not None else None
    if mount is not None:
        try:
            return replace(given, sensor_height=float(mount["sensor_height"]),
                           lidar=LidarSpec.from_dict(mount["lidar"]),
                           extrinsic=Extrinsic.from_dict(mount["extrinsic"]))
        except (KeyError, TypeError, ValueError, ConfigError) as e:
            raise KittiFormatError(f"{drive_dir}: synth.json's {SENSOR_KEY!r} is not a "
                                   f"mount ({e})") from None
    thin = read_thin_record(drive_dir)
    if thin is not None:
        return replace(given, lidar=thinned_lidar(given.lidar, int(thin["every"])))
    return given
