"""ogm-predict takes the sensor a user has: a preset, a height and an extrinsic; a simulated
or thinned drive says its own; a setup outside the model's limits is refused naming the limit."""

from __future__ import annotations

import dataclasses
import json

import pytest
from tiny_export import tiny_export, with_metadata

from ogm_datasets.sim.drive import SimConfig, simulate_drive
from ogm_datasets.sim.mount import SensorMix
from ogm_datasets.thin import thin_drive
from ogm_evaluation.replay import main
from ogm_infer.exported_model import ExportedModel
from ogm_infer.sensor import SensorLimits

from conftest import KITTI_DATE, KITTI_DRIVE

FRAMES = 21
LIMITS = SensorLimits(sensor_height=(1.4, 2.2), fov_center_deg=(-0.49, -0.49),
                      fov_width_deg=(81.43, 81.43), beams=(16, 64),
                      vertical_fov_deg=(26.0, 31.0), tilt_deg=(0.0, 2.0))


@pytest.fixture(scope="module")
def limited_export(tmp_path_factory):
    src = tiny_export(tmp_path_factory, "diff2", "diff")
    md = dataclasses.replace(ExportedModel.load(src).metadata, sensor_limits=LIMITS)
    return with_metadata(src, tmp_path_factory.mktemp("limits") / "export", md)


@pytest.fixture(scope="module")
def vlp16_drive(tmp_path_factory):
    mix = SensorMix(sensors=("vlp16",), height_min=1.9, height_max=1.9)
    return simulate_drive(SimConfig(frames=FRAMES, sensors=mix), 2, 1,
                          tmp_path_factory.mktemp("vlp16")).path


def test_a_preset_and_height_on_the_command_line_build_that_setups_grids(limited_export,
                                                                        vlp16_drive, tmp_path):
    out = tmp_path / "out"
    assert main(["--drive", str(vlp16_drive), "--model-dir", str(limited_export), "--out",
                 str(out), "--sensor", "vlp16", "--sensor-height", "1.9", "--extrinsic",
                 "0,0,0,0,1.0,0", "--images", "0", "--no-progress"]) == 0
    used = json.loads((out / "metrics.json").read_text())["sensor_setup"]["used"]
    assert used["lidar"]["name"] == "vlp16" and used["sensor_height"] == 1.9
    assert used["extrinsic"]["pitch_deg"] == 1.0


def test_a_setup_outside_the_limits_is_refused_naming_the_limit(limited_export, vlp16_drive,
                                                                tmp_path, capsys):
    # The simulated drive says it is a VLP-16: no flag needed for the shipped model to refuse it.
    assert main(["--drive", str(vlp16_drive), "--out", str(tmp_path / "a"), "--images", "0",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "this model accepts only its own setup" in err and "'lidar': ('vlp16', 'hdl64e')" in err
    assert main(["--drive", str(vlp16_drive), "--model-dir", str(limited_export), "--out",
                 str(tmp_path / "b"), "--sensor", "os1-128", "--sensor-height", "2.5",
                 "--images", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "sensor_height 2.5 outside the model's [1.4, 2.2]" in err
    assert "beams 128 outside the model's [16, 64]" in err
    assert main(["--drive", str(vlp16_drive), "--model-dir", str(limited_export), "--out",
                 str(tmp_path / "c"), "--extrinsic", "1,2", "--no-progress"]) == 2
    assert "give six numbers" in capsys.readouterr().err


def test_a_thinned_drive_says_its_own_lidar(kitti_root, tmp_path, capsys):
    src = kitti_root / KITTI_DATE / f"{KITTI_DATE}_drive_{KITTI_DRIVE}_sync"
    thinned, _ = thin_drive(src, tmp_path / "thin", 32)
    assert main(["--drive", str(thinned), "--out", str(tmp_path / "out"), "--frames", "20",
                 "--images", "0", "--no-progress"]) == 2
    assert "hdl64e-rings32" in capsys.readouterr().err


def test_outside_limits_scores_a_refused_setup_and_metrics_json_says_so(limited_export,
                                                                       vlp16_drive, tmp_path,
                                                                       capsys):
    base = ["--drive", str(vlp16_drive), "--model-dir", str(limited_export), "--images", "0",
            "--no-progress"]
    args = [*base, "--sensor-height", "2.5"]
    assert main([*args, "--out", str(tmp_path / "refused")]) == 2
    assert "sensor_height 2.5 outside the model's [1.4, 2.2]" in capsys.readouterr().err
    reason = "the VLP-16 drive at 2.5 m, for the per-setup table"
    assert main([*args, "--out", str(tmp_path / "out"), "--outside-limits", reason]) == 0
    assert f"evaluation override: {reason}" in capsys.readouterr().err
    doc = json.loads((tmp_path / "out" / "metrics.json").read_text())
    setup = doc["sensor_setup"]
    assert setup["override"] == reason
    assert setup["outside_limits"] == ["sensor_height 2.5 outside the model's [1.4, 2.2]"]
    assert setup["used"]["sensor_height"] == 2.5 and setup["used"]["lidar"]["name"] == "vlp16"
    assert "model_metrics" in doc       # scored, not merely run
    # Inside the limits nothing is outside and no override is recorded, even when one is given.
    assert main([*base, "--sensor-height", "1.9", "--out", str(tmp_path / "inside"),
                 "--outside-limits", reason]) == 0
    setup = json.loads((tmp_path / "inside" / "metrics.json").read_text())["sensor_setup"]
    assert setup["override"] is None and setup["outside_limits"] == []
