"""ogm-eval modes builds every drive's grids for the setup the drive records, in both modes and
for the scored futures, as ogm-prepare built the training data; a setup outside the model's
limits is refused unless an evaluation override scores it, and the report says which."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from tiny_export import tiny_export, with_metadata

from ogm_datasets.drive_setup import drive_sensor_setup
from ogm_datasets.kitti import KittiDrive
from ogm_datasets.sim.drive import SimConfig, simulate_drive
from ogm_datasets.sim.mount import SensorMix
from ogm_evaluation import modes
from ogm_evaluation.metrics import MetricsConfig
from ogm_infer import StreamingPredictor
from ogm_infer.exported_model import ExportedModel
from ogm_infer.scan_to_grid import GridBuilder
from ogm_infer.sensor import SensorLimits, SetupOutsideLimits

FRAMES = 22
LIMITS = SensorLimits(sensor_height=(1.4, 2.2), fov_center_deg=(-0.49, -0.49),
                      fov_width_deg=(81.43, 81.43), beams=(16, 64),
                      vertical_fov_deg=(26.0, 31.0), tilt_deg=(0.0, 2.0))


@pytest.fixture(scope="module")
def rolling_export(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling")


@pytest.fixture(scope="module")
def limited_export(tmp_path_factory, rolling_export):
    md = dataclasses.replace(ExportedModel.load(rolling_export).metadata, sensor_limits=LIMITS)
    return with_metadata(rolling_export, tmp_path_factory.mktemp("limits") / "export", md)


@pytest.fixture(scope="module")
def vlp16_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("vlp16")
    mix = SensorMix(sensors=("vlp16",), height_min=1.9, height_max=1.9)
    simulate_drive(SimConfig(frames=FRAMES, sensors=mix), 2, 1, root)
    return root


def _drive(root):
    [path] = sorted(root.glob("*/*_drive_*_sync"))
    return KittiDrive(path)


def test_both_modes_and_the_scored_futures_use_the_drives_own_setup(limited_export, vlp16_root):
    base = StreamingPredictor.from_export_dir(limited_export)
    drive = _drive(vlp16_root)
    streams = modes.streams_for(base, drive)
    assert set(streams) == {"exact", "streaming"}
    setup = drive_sensor_setup(drive.path, base.model.preprocess.sensor_setup())
    assert setup.lidar.name == "vlp16" and setup.sensor_height == 1.9
    want = base.model.preprocess_for(setup)
    assert want != base.model.preprocess
    for s in streams.values():
        assert s.preprocess == want
    # What exact mode is given scan by scan is that setup's grid, not the model's own setup's.
    pushed = []
    exact = streams["exact"]
    push_grid = exact.push_grid
    exact.push_grid = lambda frame, *a, **k: (pushed.append(frame), push_grid(frame, *a, **k))[1]
    runs = modes.run_drive(drive, streams, FRAMES, MetricsConfig())
    assert len(runs["exact"].t0s) == len(runs["streaming"].t0s) > 0
    own, builder = GridBuilder(base.spec, base.model.preprocess), GridBuilder(base.spec, want)
    differs = 0
    for j, frame in enumerate(pushed):
        expected = builder(drive.scan(j))
        np.testing.assert_array_equal(frame.occupied, expected.occupied)
        np.testing.assert_array_equal(frame.visible, expected.visible)
        differs += int(not np.array_equal(own(drive.scan(j)).occupied, expected.occupied))
    assert len(pushed) == FRAMES and differs > 0   # the two setups' grids are not the same


def test_a_drive_outside_the_limits_is_refused_unless_an_override_scores_it(rolling_export,
                                                                            vlp16_root, tmp_path):
    # The tiny export accepts only its own setup (KITTI's HDL-64E): the VLP-16 drive is refused.
    args = ["--model-dir", str(rolling_export), "--sim-root", str(vlp16_root), "--frames",
            str(FRAMES), "--kitti-root", str(tmp_path / "none")]
    with pytest.raises(SetupOutsideLimits, match="lidar"):
        modes.main(args + ["--out", str(tmp_path / "a")])
    assert modes.main(args + ["--out", str(tmp_path / "b"), "--outside-limits",
                              "a sparser lidar, to see how far the model carries"]) == 0
    report = json.loads((tmp_path / "b" / "compare_modes.json").read_text())
    [entry] = report["models"].values()
    [(label, setup)] = entry["drive_setups"].items()
    assert label.startswith("sim ") and setup["lidar"] == "vlp16" and setup["beams"] == 16
    assert setup["sensor_height"] == 1.9 and setup["outside_limits"]
    assert setup["override"] == "a sparser lidar, to see how far the model carries"


def test_a_refused_drive_stops_the_run_before_any_drive_is_scored(rolling_export, vlp16_root,
                                                                  tmp_path, monkeypatch, capsys):
    from ogm_models.evaluate import main as ogm_eval
    inside = tmp_path / "kitti_setup"
    simulate_drive(SimConfig(frames=FRAMES), 4, 1, inside)
    scored = []
    monkeypatch.setattr(modes, "run_drive", lambda *a, **k: scored.append(a[0]))
    # The drive the model takes comes first; the one it refuses still stops the run up front,
    # as one line and exit code 2 from ogm-eval modes.
    assert ogm_eval(["modes", "--model-dir", str(rolling_export), "--sim-root", str(inside),
                     "--sim-root", str(vlp16_root), "--frames", str(FRAMES), "--kitti-root",
                     str(tmp_path / "none"), "--out", str(tmp_path / "out")]) == 2
    assert scored == []
    err = capsys.readouterr().err
    assert err.startswith("ogm-eval modes: ") and "lidar" in err and "Traceback" not in err


def test_a_drive_inside_the_limits_runs_without_an_override(limited_export, vlp16_root, tmp_path):
    assert modes.main(["--model-dir", str(limited_export), "--sim-root", str(vlp16_root),
                       "--frames", str(FRAMES), "--kitti-root", str(tmp_path / "none"),
                       "--out", str(tmp_path)]) == 0
    [entry] = json.loads((tmp_path / "compare_modes.json").read_text())["models"].values()
    [setup] = entry["drive_setups"].values()
    assert setup["lidar"] == "vlp16" and setup["outside_limits"] == [] and setup["override"] is None
