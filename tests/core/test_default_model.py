"""The model that ships in ogm_infer/default_model: found without a flag, intact, trained with the
default preprocessing, calibrated, and forecasting from real scans through the runtime."""

from __future__ import annotations

import numpy as np

from ogm_infer.geometry import GridSpec
from ogm_infer.data.kitti import KittiDrive
from ogm_infer.exported_model import DEFAULT_MODEL_DIR
from ogm_infer.export_format import read_export_manifest
from ogm_infer.predictor import StreamingPredictor
from ogm_infer.scan_to_grid import PreprocessConfig


def test_shipped_model_is_the_calibrated_paper_size_diff2_ext2(kitti_root):
    read_export_manifest(DEFAULT_MODEL_DIR)  # every file's sha256 verified
    # Passing the library defaults must not raise ConfigMismatch: a model trained with other
    # preprocessing than the runtime's defaults would be served wrongly by every plain caller.
    p = StreamingPredictor.from_export_dir(None, spec=GridSpec(), preprocess=PreprocessConfig())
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
