"""The shipped checkpoints, whose recorded configurations name options since removed (at their
inert values), still calibrate and export: realtime's, calibrated on one real segment and
re-exported, gives graphs that compute what the committed ones compute."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO

from ogm_export.export import export_checkpoint
from ogm_datasets.prepare import main as prepare
from ogm_models.calibrate import calibrate
from ogm_models.checkpoint import load_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SHIPPED = REPO / "ogm_infer" / "shipped_models" / "realtime"


def test_realtime_calibrates_and_exports_to_the_graphs_it_ships(kitti_root, tmp_path):
    import onnxruntime as ort

    data = tmp_path / "kitti128"
    assert prepare(["kitti", "--root", str(kitti_root), "--out", str(data), "--rows", "128",
                    "--cols", "128", "--resolution", "0.4", "--stride", "40"]) == 0
    report = calibrate(str(SHIPPED / "checkpoint.pt"), str(data), str(tmp_path / "cal.pt"),
                       threads=1, limit=1, progress=False)
    assert len(report["calibration"]["slope"]) == 10
    cal = load_checkpoint(tmp_path / "cal.pt")
    assert cal.config == load_checkpoint(SHIPPED / "checkpoint.pt").config
    assert cal.metadata["calibration"]["slope"] == report["calibration"]["slope"]

    export_checkpoint(SHIPPED / "checkpoint.pt", tmp_path / "export")
    rng = np.random.default_rng(0)
    for graph in ("diff_learner.onnx", "classifier.onnx"):
        shipped = ort.InferenceSession(str(SHIPPED / graph))
        again = ort.InferenceSession(str(tmp_path / "export" / graph))
        feeds = {i.name: rng.random([d if isinstance(d, int) else 2 for d in i.shape],
                                    dtype=np.float32) for i in shipped.get_inputs()}
        for a, b in zip(shipped.run(None, feeds), again.run(None, feeds)):
            np.testing.assert_array_equal(a, b)
