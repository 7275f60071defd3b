"""ogm-export records the sensor setups the exporting person vouches for, and refuses limits
that leave out the model's own setup."""

from __future__ import annotations

import pytest
from tiny_export import write_checkpoint

from ogm_export.metadata import ExportError, build_metadata
from ogm_infer.scan_to_grid import SensorLimits
from ogm_models.checkpoint import load_checkpoint


def test_limits_go_into_the_metadata_and_must_contain_the_models_own_setup(tmp_path):
    ckpt = load_checkpoint(write_checkpoint(tmp_path / "m.pt", "diff2", "diff"))
    limits = SensorLimits(sensor_height=(1.6, 2.0), fov_center_deg=(-2, 2), fov_width_deg=(80, 90))
    md, provenance = build_metadata(ckpt, "m.pt", sensor_limits=limits)
    assert md.sensor_limits == limits and provenance["origin"]["sensor_limits"] == "command line"
    assert build_metadata(ckpt, "m.pt")[0].sensor_limits is None
    with pytest.raises(ExportError, match="do not contain the model's own setup"):
        build_metadata(ckpt, "m.pt", sensor_limits=SensorLimits(
            sensor_height=(1.8, 2.0), fov_center_deg=(-2, 2), fov_width_deg=(80, 90)))
