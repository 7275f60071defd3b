"""Each lidar preset's values, fixed here with the document and revision they come from, and an
Ouster unit's own beam angles read from its metadata JSON.

Checked against the document (text of the manual or datasheet at hand):
  * HDL-32E User's Manual 63-9113 Rev H: the firing table (-30.67 .. +10.67 in 4/3 degrees),
    41.3 degrees vertical, returns to 100 m;
  * VLP-16 User Manual 63-9243 Rev D: table 9-1 (+-15 degrees, 2 degrees apart) and the firing
    cycle of 55.296 us (0.2 degrees at 600 rpm);
  * VLP-32C User Manual 63-9325 Rev C: table 9-6 (-25 .. +15, the 32 elevations below);
  * Ouster OS1 datasheet: 0.8-120 m at 80 % reflectivity, 512/1024/2048 columns, +-22.5
    degrees for 128 channels;
  * HDL-64E on KITTI: the azimuth step, measured on the KITTI sample (the median step between
    consecutive returns of one laser is 0.18 degrees at 10 Hz).
Not checked against a document here: the HDL-64E S2 per-laser blocks (+2.0 .. -8.33 in 1/3,
-8.83 .. -24.33 in 1/2 degree; the datasheet's rounded +2 / -24.8 span differs by half a
degree) and its 120 m; the HDL-32E's 46.08 us cycle (0.166 degrees); the VLP-32C's 200 m and
0.2 degrees; the OS1-64's +-22.5 degree uniform spread of rev 6/7 units (the older datasheet at
hand gives +-16.6 degrees for 64 channels)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ogm_infer.errors import ConfigError, FormatError
from ogm_infer.lidar_presets import (HDL_64E, PRESETS, OusterMetadataError, UnknownPreset,
                                     lidar_preset, ouster_lidar_spec)
from ogm_infer.lidar_spec import BeamLayout, LidarSpec

# name: (beams, lowest, highest, azimuth step, range, document)
EXPECTED = {
    "hdl64e": (64, -24.33, 2.0, 0.18, 120.0, "HDL-64E S2 user manual; azimuth: KITTI sample"),
    "hdl32e": (32, -30.67, 10.67, 0.166, 100.0, "HDL-32E User's Manual 63-9113 Rev H"),
    "vlp16": (16, -15.0, 15.0, 0.2, 100.0, "VLP-16 User Manual 63-9243 Rev D, table 9-1"),
    "vlp32c": (32, -25.0, 15.0, 0.2, 200.0, "VLP-32C User Manual 63-9325 Rev C, table 9-6"),
    "os1-64": (64, -22.5, 22.5, 360 / 1024, 120.0, "Ouster OS1 datasheet, rev 7 hardware"),
    "os1-128": (128, -22.5, 22.5, 360 / 1024, 120.0, "Ouster OS1 datasheet, rev 7 hardware"),
}
VLP32C_TABLE = (15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667, 0.333, 0.0,
                -0.333, -0.667, -1.0, -1.333, -1.667, -2.0, -2.333, -2.667, -3.0, -3.333,
                -3.667, -4.0, -4.667, -5.333, -6.148, -7.254, -8.843, -11.31, -15.639, -25.0)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_each_preset_has_its_documents_values(name):
    beams, low, high, step, reach, _document = EXPECTED[name]
    p = PRESETS[name]
    assert (p.beams.count, p.beams.lowest_deg, p.beams.highest_deg) == (beams, low, high)
    assert p.azimuth_resolution_deg == pytest.approx(step, abs=1e-12)
    assert (p.max_range, p.horizontal_fov_deg) == (reach, 360.0)
    e = p.beams.elevations()
    assert len(e) == beams and np.all(np.diff(e) < 0)


def test_the_beam_tables_of_the_non_uniform_presets():
    assert PRESETS["vlp32c"].beams.elevations_deg == VLP32C_TABLE
    hdl32 = PRESETS["hdl32e"].beams.elevations()
    assert np.allclose(np.diff(hdl32), -4.0 / 3.0, atol=0.011)     # the manual's 4/3 steps
    assert PRESETS["hdl32e"].beams.vertical_fov_deg == pytest.approx(41.34)
    vlp16 = PRESETS["vlp16"].beams.elevations()
    assert np.array_equal(vlp16, np.arange(15.0, -15.5, -2.0))
    # KITTI's HDL-64E: exactly the simulator's default two blocks.
    expected = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.33, 32)])
    assert np.array_equal(HDL_64E.beams.elevations(), expected)
    os1 = PRESETS["os1-64"].beams.elevations()
    assert np.allclose(np.diff(os1), -45.0 / 63)


def test_preset_names_are_forgiving_and_unknown_ones_list_the_presets():
    assert lidar_preset("VLP16") is lidar_preset("vlp-16") is PRESETS["vlp16"]
    assert lidar_preset("os1_128") is PRESETS["os1-128"]
    with pytest.raises(UnknownPreset, match="presets: hdl64e, hdl32e, vlp16"):
        lidar_preset("pandar64")


def test_a_beam_layout_is_given_by_a_range_and_count_or_one_elevation_per_laser():
    uniform = BeamLayout.uniform(4, -3.0, 3.0)
    assert np.allclose(uniform.elevations(), [3, 1, -1, -3])
    listed = BeamLayout.of([1.0, -3.0, 3.0, -1.0])                 # firing order, any order
    assert listed.elevations_deg == (3.0, 1.0, -1.0, -3.0) and listed.count == 4
    assert BeamLayout.from_dict(json.loads(json.dumps(listed.to_dict()))) == listed
    with pytest.raises(ConfigError, match="lists 3 elevations for 4 lasers"):
        BeamLayout(count=4, lowest_deg=-1.0, highest_deg=1.0, elevations_deg=(1.0, 0.0, -1.0))
    with pytest.raises(ConfigError, match="runs from"):
        BeamLayout(count=2, lowest_deg=-2.0, highest_deg=1.0, elevations_deg=(1.0, -1.0))
    with pytest.raises(ConfigError, match="lowest_deg <= highest_deg"):
        BeamLayout.uniform(16, 15.0, -15.0)
    with pytest.raises(ConfigError, match="azimuth_resolution_deg"):
        LidarSpec(name="x", beams=uniform, azimuth_resolution_deg=0.0, max_range=100.0)


def _ouster_legacy(angles):
    return {"lidar_mode": "2048x10", "prod_line": "OS-1-64", "beam_altitude_angles": angles,
            "beam_azimuth_angles": [0.0] * len(angles)}


def test_an_ousters_own_beam_angles_are_read_from_its_metadata(tmp_path):
    rng = np.random.default_rng(0)
    angles = sorted((np.linspace(-22.5, 22.5, 64) + rng.normal(0, 0.05, 64)).round(3).tolist(),
                    reverse=True)
    legacy = ouster_lidar_spec(_ouster_legacy(angles))
    assert legacy.beams.elevations_deg == tuple(angles) and legacy.columns == 2048
    assert legacy.name == "os-1-64"
    # Newer firmware nests the same values.
    nested = {"beam_intrinsics": {"beam_altitude_angles": angles},
              "config_params": {"lidar_mode": "1024x10"}, "sensor_info": {"prod_line": "OS-1-64"}}
    path = tmp_path / "meta.json"
    path.write_text(json.dumps(nested))
    assert ouster_lidar_spec(path).beams == legacy.beams
    assert ouster_lidar_spec(path).columns == 1024
    with pytest.raises(OusterMetadataError, match="no numeric beam_altitude_angles"):
        ouster_lidar_spec({"lidar_mode": "1024x10"})
    with pytest.raises(OusterMetadataError, match="not COLUMNSxRATE"):
        ouster_lidar_spec({**_ouster_legacy(angles), "lidar_mode": "fast"})
    with pytest.raises(FormatError, match="file missing"):
        ouster_lidar_spec(tmp_path / "none.json")
