"""Probability calibration: the fit recovers known parameters, the mapping travels from
ogm-calibrate through the checkpoint, ogm-export and the graphs' metadata to the runtime, and
it changes only the probabilities returned, never the model's own feedback."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from toy_dataset import toy_checkpoint, toy_metadata, write_toy_dataset
from tiny_export import SPEC, write_checkpoint

from ogm_infer.calibration import (Calibration, CalibrationError, CalibrationFit, fit_platt,
                                   logit, sigmoid)
from ogm_datasets.kitti import KittiDrive
from ogm_infer.export_format import ExportFormatError, ModelMetadata
from ogm_infer import StreamingPredictor
from ogm_infer.scan_to_grid import PreprocessConfig
from ogm_datasets.segments import DriveGrids


def _bernoulli_cells(rng, a, b, n=400_000):
    """Raw outputs p and truths drawn with P(occupied | p) = sigmoid(a logit(p) + b)."""
    p = sigmoid(rng.normal(-1.0, 2.0, n))
    t = rng.random(n) < sigmoid(a * logit(p) + b)
    return p, t


def test_fit_recovers_the_generating_parameters():
    rng = np.random.default_rng(0)
    p, t = _bernoulli_cells(rng, 2.0, -1.5)
    z = logit(p)
    a, b = fit_platt(z, t.astype(float), (~t).astype(float))
    assert a == pytest.approx(2.0, abs=0.03) and b == pytest.approx(-1.5, abs=0.03)


def test_histogram_fit_per_step_and_its_quality():
    rng = np.random.default_rng(1)
    truth_params = [(1.0, 0.0), (2.0, -1.5), (0.5, 1.0)]
    fit = CalibrationFit(steps=3)
    for _ in range(2):  # two forecasts accumulate
        probs, truth = [], []
        for a, b in truth_params:
            p, t = _bernoulli_cells(rng, a, b, n=200 * 200)
            probs.append(p.reshape(200, 200))
            truth.append(t.reshape(200, 200))
        visible = np.ones((3, 200, 200), bool)
        visible[:, :, :20] = False  # unseen cells carry no truth and must not enter the fit
        fit.add(np.stack(probs).astype(np.float32), np.stack(truth), visible)
    cal = fit.fit(source="synthetic")
    assert cal.cells == 2 * 3 * 200 * 180
    for (a, b), fa, fb in zip(truth_params, cal.slope, cal.intercept):
        assert fa == pytest.approx(a, abs=0.08) and fb == pytest.approx(b, abs=0.08)
    raw, after = fit.quality(), fit.quality(cal)
    # Step 1 is calibrated already; the other two are far off and the fit repairs them.
    assert after["ece"][0] < 0.01 and raw["ece"][1] > 0.05 and raw["ece"][2] > 0.05
    assert all(e < 0.01 for e in after["ece"])
    assert all(x <= y + 1e-9 for x, y in zip(after["nll"], raw["nll"]))
    with pytest.raises(CalibrationError, match="must all be"):
        fit.add(np.zeros((2, 4, 4)), np.zeros((2, 4, 4), bool), np.ones((2, 4, 4), bool))


def test_apply_is_monotone_per_step_and_maps_the_rollout():
    cal = Calibration(slope=(2.0, 0.5), intercept=(-1.0, 0.3))
    p = np.linspace(0.01, 0.99, 50, dtype=np.float32).reshape(1, 5, 10)
    out = cal.apply(np.concatenate([p, p, p]))
    assert out.dtype == np.float32
    assert np.all(np.diff(out.reshape(3, -1), axis=1) > 0)
    np.testing.assert_allclose(out[0], sigmoid(2.0 * logit(p[0]) - 1.0), rtol=1e-5)
    np.testing.assert_array_equal(out[2], out[1])  # past the fitted horizon: the last step's map
    # A rollout of 4 frames with t0_index 2: two init-phase outputs (step 1), then steps 1, 2.
    r = cal.apply_rollout(np.concatenate([p, p, p, p]), t0_index=2)
    np.testing.assert_array_equal(r[:3], np.concatenate([out[:1]] * 3))
    np.testing.assert_array_equal(r[3], out[1])



def test_float32_apply_matches_the_float64_formula_over_the_whole_range():
    """The runtime computes in float32 for speed; it must stay the float64 mapping to within a few
    ulps of its float32 output, at saturated outputs (0, 1, beyond EPS) and steep slopes too."""
    rng = np.random.default_rng(3)
    p = np.concatenate([rng.random(20_000), 10.0 ** -rng.uniform(0, 12, 5_000),
                        1 - 10.0 ** -rng.uniform(0, 8, 5_000), [0.0, 1.0, 1e-30, 0.5]])
    p = p.astype(np.float32)
    for slope, intercept in ((1.0, 0.0), (0.3, -2.0), (4.0, 3.5), (25.0, -40.0)):
        cal = Calibration(slope=(slope,), intercept=(intercept,))
        got = cal.apply(p.reshape(1, 1, -1)).ravel()
        q = np.clip(p.astype(np.float64), 1e-7, 1 - 1e-7)
        want = 1.0 / (1.0 + np.exp(-(slope * (np.log(q) - np.log1p(-q)) + intercept)))
        assert np.all(np.isfinite(got)) and got.min() >= 0 and got.max() <= 1
        np.testing.assert_allclose(got, want, rtol=2e-6 * max(1.0, slope), atol=1e-30)

def test_bad_calibrations_are_refused():
    with pytest.raises(CalibrationError, match="positive"):
        Calibration(slope=(1.0, -0.1), intercept=(0.0, 0.0))
    with pytest.raises(CalibrationError, match="one slope"):
        Calibration(slope=(1.0,), intercept=(0.0, 0.0))
    with pytest.raises(CalibrationError, match="method"):
        Calibration.from_dict({"method": "isotonic", "slope": [1], "intercept": [0]})
    with pytest.raises(CalibrationError, match="both occupied and free"):
        fit_platt(np.zeros(3), np.zeros(3), np.ones(3))
    cal = Calibration(slope=(1.5,) * 2, intercept=(-0.5,) * 2, source="val", cells=7)
    assert Calibration.from_dict(json.loads(json.dumps(cal.to_dict()))) == cal


def _metadata_of(md: ModelMetadata) -> ModelMetadata:
    props = {g.name: md.to_props(g.name) for g in md.graphs}
    return ModelMetadata.from_props(props, "test")


def test_calibration_rides_in_the_graph_metadata(tmp_path):
    from ogm_export.export import export_checkpoint
    ck = write_checkpoint(tmp_path / "m.pt", "ed", "none")
    md = StreamingPredictor.from_export_dir(str(export_checkpoint(ck, tmp_path / "plain")),
                                            backend="onnxruntime").model.metadata
    assert md.calibration is None and _metadata_of(md).calibration is None
    cal = Calibration(slope=(1.2,) * md.tau_p, intercept=(-0.4,) * md.tau_p)
    calibrated = replace(md, calibration=cal)
    assert _metadata_of(calibrated).calibration == cal
    assert ModelMetadata.from_dict(json.loads(json.dumps(calibrated.to_dict()))).calibration == cal
    # Exports written before the key existed read as uncalibrated.
    props = {g.name: {k: v for k, v in md.to_props(g.name).items() if k != "ogm.calibration"}
             for g in md.graphs}
    assert ModelMetadata.from_props(props, "old").calibration is None
    with pytest.raises(ExportFormatError, match="steps"):
        replace(md, calibration=Calibration(slope=(1.0,), intercept=(0.0,)))


@pytest.fixture(scope="module")
def sample(kitti_root):
    drive = KittiDrive.open(kitti_root, "2011_09_26", "0013")
    g = DriveGrids(drive, SPEC, PreprocessConfig())
    return g.grids(range(10)), g.poses[:10], drive.timestamps[:10]


def test_runtime_calibrates_what_it_returns_and_feeds_back_the_raw_output(tmp_path, sample):
    from ogm_export.export import export_checkpoint
    from ogm_models.checkpoint import load_checkpoint

    plain = write_checkpoint(tmp_path / "plain.pt", "diff2", "diff")
    ck = load_checkpoint(plain)
    cal = Calibration(slope=(0.7,) * 10, intercept=tuple(np.linspace(-2, -1, 10)), source="test")
    calibrated = write_checkpoint(tmp_path / "cal.pt", "diff2", "diff",
                                  metadata={**ck.metadata, "calibration": cal.to_dict()})
    forecasts = []
    for path, name in ((plain, "plain"), (calibrated, "cal")):
        p = StreamingPredictor.from_export_dir(str(export_checkpoint(path, tmp_path / name)),
                                               backend="onnxruntime")
        frames, poses, ts = sample
        for i in range(10):
            r = p.push_grid(frames[i], poses[i], ts[i])
        forecasts.append(r.forecast)
    raw, cal_fc = forecasts
    assert not raw.calibrated and raw.probs is raw.raw_probs
    assert cal_fc.calibrated
    # The network's rollout is the same with or without calibration...
    np.testing.assert_array_equal(cal_fc.raw_probs, raw.raw_probs)
    np.testing.assert_array_equal(cal_fc.compensation, raw.compensation)
    # ... and only the returned probabilities are mapped.
    np.testing.assert_array_equal(cal_fc.probs, cal.apply(raw.raw_probs))
    assert not np.allclose(cal_fc.probs, raw.probs, atol=1e-3)


def test_ogm_calibrate_then_eval_scores_raw_and_calibrated(tmp_path, capsys):
    from ogm_models.calibrate import main as calibrate_main
    from ogm_models.checkpoint import load_checkpoint
    from ogm_models.evaluate import main as eval_main

    data = write_toy_dataset(tmp_path / "val", with_objects=False)
    ck = toy_checkpoint(tmp_path / "run" / "best.pt", "diff2", "diff", toy_metadata())
    out = tmp_path / "run" / "calibrated.pt"
    assert calibrate_main([str(ck), "--data", str(data), "--out", str(ck), "--no-progress"]) == 2
    assert "must differ" in capsys.readouterr().err
    assert calibrate_main([str(ck), "--data", str(data), "--out", str(out), "--threads", "1",
                           "--no-progress"]) == 0
    report = json.loads(capsys.readouterr().out)
    q = report["on_fit_data"]
    assert all(a <= b + 1e-9 for a, b in zip(q["calibrated"]["nll"], q["raw"]["nll"]))
    # An untrained net over-states occupancy; the fitted map brings it to the data's rate.
    assert np.mean(q["calibrated"]["ece"]) < 0.5 * np.mean(q["raw"]["ece"])
    cal = Calibration.from_dict(load_checkpoint(out).metadata["calibration"])
    assert cal.steps == 10 and cal.cells == 3 * 10 * 32 * 29

    ev = tmp_path / "eval"
    assert eval_main(["--data", str(data), "--checkpoint", str(out), "--out", str(ev),
                      "--bootstrap", "20", "--threads", "1", "--no-progress"]) == 0
    rows = json.loads((ev / "report.json").read_text())["predictors"]
    assert [r["name"] for r in rows] == ["Diff.2 Ext2", "Diff.2 Ext2 calibrated"]
    pred = [r["summary"]["regions"]["all"]["prediction"] for r in rows]
    assert pred[1]["ece"]["value"] < pred[0]["ece"]["value"]
