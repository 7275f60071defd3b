"""Segments trained beside streams (``segment_data``): every step adds a batch of segments' loss
to the streams' so that exact mode's state (tau_i scans from zero) trains with the streams'
longer ones; the validation loss adds the validation segments'; a resumed run draws the same
segments as one run; data that does not fit is refused."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch
from tiny_export import SPEC
from turning_drive import TurningDrive
from test_train_streams import LENGTH
from test_train_streams import _args as stream_args
from test_train_streams import streams_root  # noqa: F401  (a fixture)

from ogm_datasets.segments import manifest_header, write_segment
from ogm_infer.features import FarnebackParams
from ogm_infer.geometry import GridSpec
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig
from ogm_infer.warp import frames_to_common_frame
from ogm_models.checkpoint import load_checkpoint
from ogm_models.train import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SEGMENT = 20


def _segments(root, spec: GridSpec, starts=(0, 5, 10)):
    """Segments of the turning drive in ogm-prepare kitti's layout, on ``spec``."""
    root.mkdir(parents=True)
    drive = TurningDrive(LENGTH, 0)
    builder = GridBuilder(spec, PreprocessConfig())
    poses = drive.poses()
    grids = [builder(drive.scan(k)) for k in range(LENGTH)]
    records = []
    for start in starts:
        frames = range(start, start + SEGMENT)
        occ, vis = frames_to_common_frame([grids[k] for k in frames], [poses[k] for k in frames],
                                          poses[start + 9], spec)
        name = f"turn_{start:06d}.npz"
        write_segment(root / name, {
            "ogm": occ.astype(np.uint8), "visible": vis,
            "poses": np.stack([poses[k].as_array() for k in frames]),
            "timestamps": np.arange(start, start + SEGMENT) * 0.1,
            "frames": np.arange(start, start + SEGMENT, dtype=np.int64), "t0_index": np.int64(9)})
        records.append({"file": name, "drive": "turn", "start_frame": start})
    manifest = manifest_header({"kind": "test turning drive"}, spec, PreprocessConfig(),
                               FarnebackParams(), SEGMENT, 9)
    (root / "manifest.json").write_text(json.dumps({**manifest, "segments": records}))
    return root


@pytest.fixture(scope="module")
def segments_root(tmp_path_factory):
    return _segments(tmp_path_factory.mktemp("beside") / "segments", SPEC)


def _beside(segments):
    return ["--segment-data", str(segments), "--segment-val-data", str(segments)]


def test_segments_beside_streams_add_their_loss_and_validation(streams_root, segments_root,
                                                               tmp_path, capsys):
    plain, mixed = tmp_path / "plain", tmp_path / "mixed"
    assert main(stream_args(streams_root, plain, steps=2)) == 0
    assert main(stream_args(streams_root, mixed, steps=2) + _beside(segments_root)) == 0
    capsys.readouterr()
    rows = list(csv.DictReader((mixed / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2]
    assert all(math.isfinite(float(r["segment_loss"])) and float(r["segment_loss"]) > 0
               for r in rows)
    plain_rows = list(csv.DictReader((plain / "train_log.csv").open()))
    # The first step's stream loss is the same (same weights, same streams); its gradient is not.
    assert float(rows[0]["loss"]) == pytest.approx(float(plain_rows[0]["loss"]))
    a = load_checkpoint(plain / "latest.pt").model.state_dict()
    b = load_checkpoint(mixed / "latest.pt").model.state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a)
    # The validation loss is the streams' plus the validation segments'.
    segment_val = float(rows[-1]["segment_val_loss"])
    assert segment_val > 0
    ck = load_checkpoint(mixed / "latest.pt")
    assert ck.metadata["val_loss"] == pytest.approx(float(rows[-1]["val_loss"]))
    assert ck.metadata["segment_dataset"] == str(segments_root)
    assert ck.metadata["segments_beside"] == ck.metadata["val_segments_beside"] == 3
    assert not plain_rows[-1]["segment_loss"]


def test_a_run_with_segments_beside_resumed_ends_bit_for_bit_as_one_run(streams_root,
                                                                        segments_root, tmp_path,
                                                                        capsys):
    one, two = tmp_path / "one", tmp_path / "two"
    extra = _beside(segments_root) + ["--seed", "3"]
    assert main(stream_args(streams_root, one, steps=4) + extra) == 0
    assert main(stream_args(streams_root, two, steps=2) + extra) == 0
    assert main(stream_args(streams_root, two, steps=4) + extra + ["--resume"]) == 0
    capsys.readouterr()
    a = load_checkpoint(one / "latest.pt").model.state_dict()
    b = load_checkpoint(two / "latest.pt").model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_segments_that_do_not_fit_the_run_are_refused(streams_root, segments_root, tmp_path,
                                                      capsys):
    other = _segments(tmp_path / "other", GridSpec.centered(32, 32, 0.8), starts=(0,))
    assert main(stream_args(streams_root, tmp_path / "a") + ["--segment-data", str(other)]) == 2
    assert "other grid/preprocessing settings" in capsys.readouterr().err
    assert main(stream_args(streams_root, tmp_path / "b")
                + ["--segment-val-data", str(segments_root)]) == 2
    assert "give segment_data too" in capsys.readouterr().err
    assert main(stream_args(streams_root, tmp_path / "c")
                + ["--segment-data", str(streams_root)]) == 2
    assert "is a streams dataset" in capsys.readouterr().err
    # A segments run has no streams to train them beside.
    seg_run = ["--data", str(segments_root), "--out", str(tmp_path / "d"), "--kind", "diff2",
               "--features", "diff", "--steps", "1", "--no-progress", "--crop", "32",
               "--segment-data", str(segments_root)]
    assert main(seg_run) == 2
    assert "holds segments already" in capsys.readouterr().err
    assert not any((tmp_path / n / "latest.pt").exists() for n in "abcd")
