"""``ogm-prepare streams`` on the real sample: the command runs (and the other subcommands still
register beside it), writes a streams manifest, and its stream reads back with its re-anchor
schedule recomputed from the poses; streams shorter than 50 scans are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import KITTI_DRIVE

from ogm_datasets import prepare
from ogm_datasets.prepare_args import CommandLineError, drives_source
from ogm_datasets.segments import DatasetError
from ogm_datasets.streams import KIND, MIN_LENGTH, read_stream
from ogm_infer.formulation import Formulation
from ogm_infer.geometry import GridSpec

GRID = ["--rows", "32", "--cols", "32", "--resolution", "1.6"]


def test_ogm_prepare_streams_writes_streams_that_read_back(kitti_root, tmp_path, capsys):
    out = tmp_path / "streams"
    assert prepare.main(["streams", "--root", str(kitti_root), "--drive", KITTI_DRIVE,
                         "--out", str(out), "--length", str(MIN_LENGTH), "--stride", "50",
                         *GRID]) == 0
    assert "1 streams of 50 scans" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["kind"] == KIND and manifest["stream_length"] == MIN_LENGTH
    formulation = Formulation.from_dict(manifest["formulation"])
    assert formulation.kind == "rolling" and formulation.rolling.stride_cells == 4
    [rec] = manifest["streams"]
    spec = GridSpec.from_dict(manifest["grid_spec"])
    s = read_stream(out / rec["file"], spec, formulation, manifest["tau_i"], manifest["tau_p"])
    assert len(s.poses) == MIN_LENGTH and s.ogm.shape[1:] == (32, 32)
    # Every scan has its grid in the first anchor's frame, and the grids see something.
    assert all((0, j) in s.index for j in range(MIN_LENGTH))
    assert s.visible.mean() > 0.05 and np.all(s.ogm <= s.visible)
    # A file cut short (a copy interrupted) is a DatasetError naming it, not a zipfile error.
    cut = tmp_path / "cut.npz"
    cut.write_bytes((out / rec["file"]).read_bytes()[:2000])
    with pytest.raises(DatasetError, match="cut.npz: not a readable stream file"):
        read_stream(cut, spec, formulation, manifest["tau_i"], manifest["tau_p"])


def test_ogm_prepare_streams_refuses_short_streams(kitti_root, tmp_path, capsys):
    assert prepare.main(["streams", "--root", str(kitti_root), "--drive", KITTI_DRIVE,
                         "--out", str(tmp_path / "s"), "--length", "20", *GRID]) == 2
    assert "at least 50" in capsys.readouterr().err


def test_dataset_source_records_the_simulator_that_made_the_drives(tmp_path):
    """Segments and streams built from simulated drives record the simulator version, seed and
    configuration in their manifest's source (from each drive's synth.json); recorded drives
    say kitti_raw; a mix of simulator runs is refused rather than passed off as one dataset."""
    record = {"generator": "ogm_infer.data.sim", "simulator_version": 2, "seed": 101,
              "drive": 1, "config": {"frames": 200}}
    drives = []
    for k, seed in enumerate((101, 101, 7), start=1):
        d = tmp_path / f"2001_01_01_drive_{k:04d}_sync"
        d.mkdir()
        (d / "synth.json").write_text(json.dumps(dict(record, drive=k, seed=seed)))
        drives.append(d)
    src = drives_source(tmp_path, drives[:2])
    assert src == {"kind": "synthetic", "root": str(tmp_path.resolve()),
                   "generator": "ogm_infer.data.sim", "simulator_version": 2, "seed": 101,
                   "config": {"frames": 200}}
    with pytest.raises(CommandLineError, match="several simulator versions, seeds"):
        drives_source(tmp_path, drives)
    real = tmp_path / "real"
    real.mkdir()
    assert drives_source(tmp_path, [real])["kind"] == "kitti_raw"
    with pytest.raises(CommandLineError, match="several"):
        drives_source(tmp_path, [drives[0], real])
