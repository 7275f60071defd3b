"""The models that ship in ogm_infer/shipped_models: found by name (``default`` without a flag),
intact, trained with the default preprocessing, calibrated, and forecasting from real scans
through the runtime; a path wins over a name, and an unknown name is a typed error."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from ogm_infer.geometry import GridSpec
from ogm_datasets.kitti import KittiDrive
from ogm_infer.exported_model import (DEFAULT_MODEL_DIR, SHIPPED_MODELS_DIR, UnknownModelError,
                                     resolve_export_dir, shipped_models)
from ogm_infer.export_format import ExportFormatError, read_export_manifest
from ogm_infer import StreamingPredictor
from ogm_infer.scan_to_grid import PreprocessConfig


def test_shipped_model_is_the_calibrated_paper_size_diff2_ext2(kitti_root):
    read_export_manifest(DEFAULT_MODEL_DIR)  # every file's sha256 verified
    # Passing the library defaults must not raise ConfigMismatch: a model trained with other
    # preprocessing than the runtime's defaults would be served wrongly by every plain caller.
    p = StreamingPredictor.from_export_dir(None, spec=GridSpec(), preprocess=PreprocessConfig(),
                                           backend="onnxruntime")
    md = p.model.metadata
    assert (md.model_kind, md.features, md.tau_i, md.tau_p) == ("diff2", "diff", 10, 10)
    assert md.calibration is not None and md.calibration.steps == md.tau_p
    assert md.calibration.cells > 0 and "val" in md.calibration.source

    drive = KittiDrive.open(kitti_root, "2011_09_26", "0013")
    poses = drive.poses()
    for i in range(9):
        p.push(drive.scan(i), poses[i], float(drive.timestamps[i]), forecast=False)
    f = p.push(drive.scan(9), poses[9], float(drive.timestamps[9])).forecast
    assert f.calibrated and f.probs.shape == f.raw_probs.shape == (10, 256, 256)
    np.testing.assert_array_equal(f.probs, md.calibration.apply(f.raw_probs))
    seen = ~f.no_evidence
    # Calibration lowers the class-balanced output on the bulk of (free) cells.
    assert np.median(f.probs[:, seen]) < np.median(f.raw_probs[:, seen])


def test_models_are_found_by_name_and_a_path_wins_over_a_name(tmp_path, monkeypatch):
    assert shipped_models() == ["default", "realtime"]
    assert resolve_export_dir(None) == resolve_export_dir("default") == DEFAULT_MODEL_DIR
    assert resolve_export_dir("realtime") == SHIPPED_MODELS_DIR / "realtime"
    # An export in the working directory named like a shipped model is that export; a folder
    # that is not an export is an error naming it, never silently something else.
    monkeypatch.chdir(tmp_path)
    shutil.copytree(DEFAULT_MODEL_DIR, tmp_path / "realtime")
    assert resolve_export_dir("realtime") == Path("realtime")
    shutil.copytree(DEFAULT_MODEL_DIR, tmp_path / "default")
    assert resolve_export_dir("default") == Path("default")
    assert resolve_export_dir(None) == DEFAULT_MODEL_DIR   # no name: always the shipped one
    (tmp_path / "half").mkdir()
    with pytest.raises(ExportFormatError, match="half: export directory has no manifest"):
        resolve_export_dir("half")
    with pytest.raises(UnknownModelError, match="shipped: default, realtime"):
        resolve_export_dir("fast")


def test_realtime_profile_streams_real_scans_at_128(kitti_root):
    read_export_manifest(SHIPPED_MODELS_DIR / "realtime")
    p = StreamingPredictor.from_export_dir("realtime", preprocess=PreprocessConfig(),
                                           backend="onnxruntime")
    md = p.model.metadata
    assert (md.model_kind, md.features) == ("diff2", "diff")
    assert md.grid_spec.shape == (128, 128) and md.grid_spec.resolution == 0.4
    d = GridSpec()  # the default's 51.2 m x 51.2 m, at half the cells
    assert (md.grid_spec.x_max, md.grid_spec.y_min, md.grid_spec.y_max) == (d.x_max, d.y_min, d.y_max)
    assert md.formulation.kind == "rolling" and md.formulation.rolling.max_age is not None
    assert p.mode_name == "streaming"
    assert md.calibration is not None and "val128" in md.calibration.source

    drive = KittiDrive.open(kitti_root, "2011_09_26", "0013")
    poses = drive.poses()
    forecasts = [p.push(drive.scan(i), poses[i], float(drive.timestamps[i])).forecast
                 for i in range(12)]
    f = forecasts[-1]
    assert f is not None and f.calibrated and f.probs.shape == (10, 128, 128)
    np.testing.assert_array_equal(f.probs, md.calibration.apply(f.raw_probs))
