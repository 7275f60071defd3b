"""The common lidars, each defined once, and an Ouster unit's own beam angles from its metadata.

Each preset names the document its values come from (``tests/core/test_lidar_presets.py`` fixes
them and says which could not be checked against that document):

* ``hdl64e``: Velodyne HDL-64E as on KITTI's car, the sensor every shipped model was trained
  on: two blocks of 32 lasers, +2.0 to -8.33 degrees in 1/3-degree steps and -8.83 to -24.33 in
  1/2-degree steps (the HDL-64E S2 user manual's laser arrangement; its datasheet rounds the span
  to +2 to -24.8, 26.8 degrees). Azimuth step 0.18 degrees: the median step between
  consecutive returns of one laser on the KITTI sample at 10 Hz. 120 m (datasheet, cars and
  foliage).
* ``hdl32e``: Velodyne HDL-32E User's Manual (63-9113 Rev H): 32 lasers from -30.67 to
  +10.67 degrees in 4/3-degree steps, the manual's firing table as printed; returns to 100 m;
  all lasers fire every 46.08 us, 0.166 degrees at 600 rpm.
* ``vlp16``: Velodyne VLP-16 User Manual (63-9243 Rev D), table 9-1: 16 lasers, +-15 degrees
  in 2-degree steps; a firing cycle of 55.296 us, 0.2 degrees at 600 rpm; 100 m.
* ``vlp32c``: Velodyne VLP-32C User Manual (63-9325 Rev C), table 9-6: 32 lasers from -25 to
  +15 degrees, dense (1/3 degree) around the horizon; 0.2 degrees at 600 rpm; 200 m.
* ``os1-64``, ``os1-128``: Ouster OS1 datasheet (rev 7 hardware): uniform beam spacing over
  +-22.5 degrees (45 degrees), ``lidar_mode`` 1024x10 (0.352 degrees); 120 m at 80 %
  reflectivity. Earlier OS1-64 units spread their beams over about +-16.6 degrees, and every
  unit's calibrated angles differ a little: read a unit's metadata JSON with
  :func:`ouster_lidar_spec` where it is at hand.

A sensor setup (:class:`ogm_infer.sensor.SensorSetup`) is one of these mounted somewhere.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError, FormatError
from .lidar_spec import BeamLayout, LidarSpec

# KITTI's HDL-64E: the same floats as the simulator's default two blocks (np.linspace), so that
# a preset scan and a default simulated scan are the same sensor.
HDL_64E = LidarSpec(
    name="hdl64e",
    beams=BeamLayout.of(np.concatenate([np.linspace(2.0, -8.33, 32),
                                        np.linspace(-8.83, -24.33, 32)]).tolist()),
    azimuth_resolution_deg=0.18, max_range=120.0)

HDL_32E = LidarSpec(
    name="hdl32e",
    beams=BeamLayout.of((-30.67, -29.33, -28.00, -26.66, -25.33, -24.00, -22.67, -21.33,
                         -20.00, -18.67, -17.33, -16.00, -14.67, -13.33, -12.00, -10.67,
                         -9.33, -8.00, -6.66, -5.33, -4.00, -2.67, -1.33, 0.00,
                         1.33, 2.67, 4.00, 5.33, 6.67, 8.00, 9.33, 10.67)),
    azimuth_resolution_deg=0.166, max_range=100.0)

VLP_16 = LidarSpec(name="vlp16", beams=BeamLayout.uniform(16, -15.0, 15.0),
                   azimuth_resolution_deg=0.2, max_range=100.0)

VLP_32C = LidarSpec(
    name="vlp32c",
    beams=BeamLayout.of((15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667,
                         0.333, 0.0, -0.333, -0.667, -1.0, -1.333, -1.667, -2.0, -2.333,
                         -2.667, -3.0, -3.333, -3.667, -4.0, -4.667, -5.333, -6.148, -7.254,
                         -8.843, -11.31, -15.639, -25.0)),
    azimuth_resolution_deg=0.2, max_range=200.0)

OS1_64 = LidarSpec(name="os1-64", beams=BeamLayout.uniform(64, -22.5, 22.5),
                   azimuth_resolution_deg=360.0 / 1024, max_range=120.0)

OS1_128 = LidarSpec(name="os1-128", beams=BeamLayout.uniform(128, -22.5, 22.5),
                    azimuth_resolution_deg=360.0 / 1024, max_range=120.0)

PRESETS: dict[str, LidarSpec] = {p.name: p for p in (HDL_64E, HDL_32E, VLP_16, VLP_32C, OS1_64,
                                                     OS1_128)}


class UnknownPreset(ConfigError):
    """A lidar preset name that is not one of :data:`PRESETS`."""


def lidar_preset(name: str) -> LidarSpec:
    """The preset called ``name`` (case and ``-``/``_`` do not matter: ``OS1_64`` is
    ``os1-64``)."""
    key = str(name).strip().lower().replace("_", "-")
    aliases = {k.replace("-", ""): k for k in PRESETS}
    key = aliases.get(key.replace("-", ""), key)
    if key not in PRESETS:
        raise UnknownPreset(f"no lidar preset {name!r} (presets: {', '.join(PRESETS)})")
    return PRESETS[key]


class OusterMetadataError(FormatError):
    """An Ouster metadata JSON without the beam angles or the lidar mode it needs."""


def ouster_lidar_spec(metadata: dict[str, Any] | str | Path) -> LidarSpec:
    """The lidar an Ouster unit's metadata JSON describes (a dict or the file): its own
    ``beam_altitude_angles`` (top level in older firmware, under ``beam_intrinsics`` in newer)
    and the columns of its ``lidar_mode`` (``"1024x10"``). The range is the OS1 preset's."""
    source = "Ouster metadata"
    if not isinstance(metadata, dict):
        source = str(metadata)
        try:
            metadata = json.loads(Path(metadata).read_text())
        except FileNotFoundError:
            raise OusterMetadataError(f"{source}: file missing") from None
        except json.JSONDecodeError as e:
            raise OusterMetadataError(f"{source}: not valid JSON ({e})") from None
        if not isinstance(metadata, dict):
            raise OusterMetadataError(f"{source}: not a JSON object")
    intrinsics = metadata.get("beam_intrinsics", metadata)
    angles = intrinsics.get("beam_altitude_angles") if isinstance(intrinsics, dict) else None
    if not isinstance(angles, list) or not angles or \
            not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in angles):
        raise OusterMetadataError(f"{source}: no numeric beam_altitude_angles")
    config = metadata.get("config_params", metadata)
    mode = config.get("lidar_mode") if isinstance(config, dict) else None
    match = re.fullmatch(r"(\d+)x(\d+)", str(mode)) if mode is not None else None
    if match is None or int(match.group(1)) < 1:
        raise OusterMetadataError(f"{source}: lidar_mode {mode!r} is not COLUMNSxRATE")
    info = metadata.get("sensor_info", metadata)
    product = str(info.get("prod_line", "ouster")) if isinstance(info, dict) else "ouster"
    try:
        beams = BeamLayout.of(angles)
    except ConfigError as e:
        raise OusterMetadataError(f"{source}: {e}") from None
    return LidarSpec(name=product.lower(), beams=beams,
                     azimuth_resolution_deg=360.0 / int(match.group(1)),
                     max_range=OS1_64.max_range)
