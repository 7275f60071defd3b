"""One preprocessing path: raw KITTI scans pushed through the runtime give the forecast that the
``ogm-prepare`` segment of the same scans gives through the PyTorch rollout.

The parity test starts from prepared grids; this one starts from raw scans and poses on both
sides, so a runtime that builds, warps or encodes its grids differently from ``ogm-prepare``
(another preprocessing, another warp, unknown cells encoded otherwise) fails here.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tiny_export import SPEC, tiny_export

from ogm_infer.export_format import CHECKPOINT
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor
from ogm_infer.scan_to_grid import PreprocessConfig
from ogm_datasets.segments import build_drive_segments, read_segment
from ogm_models.checkpoint import load_checkpoint
from ogm_models.rollout import rollout

START = 20  # a segment from the middle of the drive: frames 20..39, t0 = frame 29


def _prepared(drive, tmp_path_factory, config: PreprocessConfig) -> dict:
    """The segment at START as ``ogm-prepare`` writes it (file written and read back)."""
    out = tmp_path_factory.mktemp("prepared")
    [record] = build_drive_segments(drive, SPEC, config, out, starts=[START], progress=False)
    return read_segment(out / record.file)


@pytest.fixture(scope="module")
def segment(kitti_root, tmp_path_factory):
    drive = KittiDrive.open(kitti_root, "2011_09_26", "0013")
    return drive, _prepared(drive, tmp_path_factory, PreprocessConfig())


@pytest.mark.parametrize("kind,features", [("diff2", "diff"), ("ed_di", "farneback")])
def test_raw_scans_through_the_runtime_match_the_prepared_segment_through_pytorch(
        tmp_path_factory, segment, kind, features):
    drive, seg = segment
    export_dir = tiny_export(tmp_path_factory, kind, features)
    net = load_checkpoint(export_dir / CHECKPOINT).model.eval()
    with torch.inference_mode():
        ref = rollout(net, torch.from_numpy(seg["ogm"][None].astype(np.float32)))
    t0 = int(seg["t0_index"])
    expected = ref.probs[0, t0:].numpy()          # predictions of frames t0+1 .. T

    p = StreamingPredictor.from_export_dir(export_dir, backend="onnxruntime")
    poses = drive.poses()
    for k in range(START, START + t0 + 1):        # the raw scans of the segment's observed frames
        r = p.push(drive.scan(k), poses[k], drive.timestamps[k])
    f = r.forecast
    assert f is not None and f.probs.shape == expected.shape
    np.testing.assert_allclose(f.probs, expected, atol=1e-4)
    assert np.array_equal(f.no_evidence, ~seg["visible"][:t0 + 1].any(axis=0))
    np.testing.assert_allclose(f.t0_pose.as_array(), seg["poses"][t0])
    # Forecast times from the measured scan period land on the real later scans (KITTI jitters
    # by a few milliseconds).
    np.testing.assert_allclose(f.timestamps, seg["timestamps"][t0 + 1:], atol=0.02)
    # The comparison has teeth: the same scans prepared with a slightly other height band give
    # a forecast far outside the tolerance.
    drifted = _prepared(drive, tmp_path_factory, PreprocessConfig(height_min=0.4))
    with torch.inference_mode():
        other = rollout(net, torch.from_numpy(drifted["ogm"][None].astype(np.float32)))
    assert np.abs(f.probs - other.probs[0, t0:].numpy()).max() > 1e-2
