"""The streaming offset: a per-step logit shift of streaming's returned output, fitted on
validation drives so that its decision at 0.5 finds the share of occupied cells exact mode's
finds, and never fed back into the network."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from tiny_export import tiny_export, write_checkpoint

from ogm_datasets.kitti import KittiDrive
from ogm_datasets.segments import DriveGrids
from ogm_datasets.sim.drive import SimConfig, simulate_drive
from ogm_export.export import export_checkpoint, relabel_formulation
from ogm_export.metadata import ExportError
from ogm_models.streaming_offset import StreamingOffsetError, StreamingOffsetFit, main
from ogm_infer import StreamConfig, StreamingPredictor
from ogm_infer.calibration import CalibrationError, logit, shift_logits, sigmoid
from ogm_infer.errors import ConfigError
from ogm_infer.export_format import MANIFEST, ExportFormatError, ModelMetadata
from ogm_infer.exported_model import ExportedModel
from ogm_infer.formulation import Formulation

FRAMES = 20


@pytest.fixture(scope="module")
def rolling_export(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling")


@pytest.fixture(scope="module")
def drive_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("offset_drive")
    simulate_drive(SimConfig(frames=FRAMES), 3, 1, root)
    return root


def _with_offset(src, out, offset):
    f = ExportedModel.load(src).metadata.formulation
    return relabel_formulation(src, out, dataclasses.replace(
        f, rolling=dataclasses.replace(f.rolling, streaming_offset=offset)))


def test_shift_is_the_logit_shift_and_keeps_certain_cells():
    rng = np.random.default_rng(0)
    p = rng.uniform(0.001, 0.999, (4, 8, 8)).astype(np.float32)
    p[0, 0, 0], p[1, 0, 0] = 0.0, 1.0
    offset = (1.5, -2.0, 0.0, 0.3)
    out = shift_logits(p, offset)
    want = sigmoid(logit(p) + np.array(offset)[:, None, None])
    assert out.dtype == np.float32
    np.testing.assert_allclose(out[:, 1:], want[:, 1:], atol=2e-6)
    assert out[0, 0, 0] == 0.0 and out[1, 0, 0] == 1.0
    np.testing.assert_array_equal(out[2], p[2])
    near = rng.uniform(0.0, 1e-6, (4, 64, 64))
    for q in (near, 1.0 - near):   # the runtime's output stays a probability in rounding
        moved = shift_logits(q.astype(np.float32), offset)
        assert moved.min() >= 0.0 and moved.max() <= 1.0
    with pytest.raises(CalibrationError, match="3 offsets for 4 steps"):
        shift_logits(p, offset[:3])


def test_offset_is_recorded_only_when_set_and_checked():
    plain = Formulation.make_rolling(reanchor_deg=1.0)
    assert "streaming_offset" not in plain.to_dict()["rolling"]
    with_offset = Formulation.make_rolling(reanchor_deg=1.0, streaming_offset=[0.5, 1])
    assert Formulation.from_dict(json.loads(json.dumps(with_offset.to_dict()))) == with_offset
    assert with_offset.rolling.streaming_offset == (0.5, 1.0)
    for bad in ([], [float("nan")], [float("inf"), 0.0]):
        with pytest.raises(ConfigError, match="streaming_offset"):
            Formulation.make_rolling(streaming_offset=bad)


def test_metadata_refuses_an_offset_of_the_wrong_length(rolling_export):
    md = ExportedModel.load(rolling_export).metadata
    f = md.formulation
    with pytest.raises(ExportFormatError, match="streaming offset has 3 steps"):
        dataclasses.replace(md, formulation=dataclasses.replace(
            f, rolling=dataclasses.replace(f.rolling, streaming_offset=(0.1, 0.2, 0.3))))


def test_the_fit_recovers_a_known_shift():
    rng = np.random.default_rng(1)
    fit = StreamingOffsetFit(3)
    shift = np.array([0.8, 1.6, -0.5])
    for _ in range(5):
        z = rng.normal(0.0, 2.0, (3, 40, 40))
        occupied = rng.random((3, 40, 40)) < 0.3
        exact = sigmoid(z)
        streaming = sigmoid(z - shift[:, None, None])   # a more conservative copy of exact
        fit.add(streaming.astype(np.float32), exact.astype(np.float32), occupied)
    offset = np.array(fit.fit())
    np.testing.assert_allclose(offset, shift, atol=0.02)
    np.testing.assert_allclose(fit.streaming_tp(offset), fit.exact_tp(), atol=0.01)
    with pytest.raises(StreamingOffsetError, match="no occupied"):
        StreamingOffsetFit(3).fit()


def test_streaming_returns_the_shifted_output_and_carries_the_same_state(rolling_export,
                                                                         drive_root, tmp_path):
    offset = tuple(np.linspace(-1.0, 1.0, ExportedModel.load(rolling_export).metadata.tau_p))
    shifted = _with_offset(rolling_export, tmp_path / "offset", offset)
    [path] = sorted(drive_root.glob("*/*_drive_*_sync"))
    drive = KittiDrive(path)
    streams = [StreamingPredictor.from_export_dir(e).new_stream(StreamConfig(mode="streaming"))
               for e in (rolling_export, shifted)]
    poses = DriveGrids(drive, streams[0].spec, streams[0].preprocess).poses
    forecasts = 0
    for j in range(FRAMES):
        plain, moved = (s.push(drive.scan(j), poses[j], float(drive.timestamps[j]))
                        for s in streams)
        for name, a in streams[0].carried_state().items():
            np.testing.assert_array_equal(a, streams[1].carried_state()[name])
        if plain.forecast is not None:
            forecasts += 1
            np.testing.assert_allclose(moved.forecast.raw_probs,
                                       shift_logits(plain.forecast.raw_probs, offset), atol=1e-6)
            assert not np.allclose(moved.forecast.raw_probs, plain.forecast.raw_probs)
    assert forecasts > 0


def test_cli_fits_the_offset_that_brings_streaming_to_exacts_share(rolling_export, drive_root,
                                                                    tmp_path, capsys):
    out = tmp_path / "offset.json"
    assert main([str(rolling_export), "--sim-root", str(drive_root), "--frames", str(FRAMES),
                 "--out", str(out), "--no-progress"]) == 0
    report = json.loads(out.read_text())
    assert report == json.loads(capsys.readouterr().out) and report["forecasts"] > 0
    np.testing.assert_allclose(report["streaming_tp_after"], report["exact_tp"], atol=0.02)
    # Fitted again on an export carrying those offsets, the fit adds (almost) nothing.
    shifted = _with_offset(rolling_export, tmp_path / "shifted", report["offset"])
    assert main([str(shifted), "--sim-root", str(drive_root), "--frames", str(FRAMES),
                 "--out", str(tmp_path / "again.json"), "--no-progress"]) == 0
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["offset_was"] == report["offset"]
    np.testing.assert_allclose(again["offset"], report["offset"], atol=0.05)


def test_export_writes_the_offset_into_a_rolling_model_only(tmp_path):
    fit = {"offset": [0.1 * k for k in range(10)], "forecasts": 3}
    rolling = write_checkpoint(tmp_path / "rolling.pt", "diff2", "diff", formulation="rolling")
    out = export_checkpoint(rolling, tmp_path / "export", streaming_offset=fit)
    manifest = json.loads((out / MANIFEST).read_text())
    md = ModelMetadata.from_dict(manifest["metadata"])
    assert md.formulation.rolling.streaming_offset == tuple(fit["offset"])
    assert manifest["provenance"]["streaming_offset_fit"] == fit
    with pytest.raises(ExportError, match="streaming offset has 2 steps"):
        export_checkpoint(rolling, tmp_path / "short", streaming_offset={"offset": [0.1, 0.2]})
    segment = write_checkpoint(tmp_path / "segment.pt", "diff2", "diff")
    with pytest.raises(ExportError, match="needs the rolling formulation"):
        export_checkpoint(segment, tmp_path / "seg", streaming_offset=fit)
    assert not (tmp_path / "short").exists() and not (tmp_path / "seg").exists()


def test_cli_refuses_a_segment_export(tmp_path_factory, drive_root, tmp_path, capsys):
    segment = tiny_export(tmp_path_factory, "diff2", "diff")
    assert main([str(segment), "--sim-root", str(drive_root), "--frames", str(FRAMES),
                 "--out", str(tmp_path / "x.json"), "--no-progress"]) == 2
    assert "rolling formulation" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()
