"""ogm-table setups: one row per ogm-eval report, raw model beside the two baselines."""

from __future__ import annotations

import json

import pytest

from ogm_infer.errors import ConfigError
from ogm_models.setups_table import main, setup_row


def _predictor(name, kind, whole, dyn, config=None):
    derived = {"prediction": {"sum_all": {"value": whole, "low": whole - 5, "high": whole + 5},
                              "dynamic_balanced": {"value": dyn, "low": dyn - 3, "high": dyn + 3}}}
    return {"name": name, "kind": kind, "summary": {"derived": derived}, "config": config or {}}


def _report(outside=None, setups=None):
    return {"dataset": {"segments": 12},
            # The calibrated twin first: a row is told by its calibration, not by its name
            # (a checkpoint's path, which names may carry, can say "calibrated" too).
            "predictors": [_predictor("Diff.2 Ext2 (02-stream/calibrated) calibrated", "model",
                                      240.0, 50.0, {"calibration": {"slope": [1.0]}}),
                           _predictor("Diff.2 Ext2 (02-stream/calibrated)", "model", 250.0, 55.0),
                           _predictor("Persistence", "baseline", 230.0, 0.0),
                           _predictor("Constant velocity", "baseline", 200.0, 49.0)],
            "sensor_setups": setups, "outside_limits": outside}


def test_a_row_takes_the_raw_model_and_both_baselines():
    setups = {"d1": {"sensor_height": 1.5, "lidar": {"name": "vlp16"}},
              "d2": {"sensor_height": 2.1, "lidar": {"name": "vlp16"}}}
    row = setup_row("vlp16", _report({"reason": "baseline"}, setups))
    assert row == ["vlp16", "12", "vlp16; 1.50-2.10 m", "250.0 [245.0, 255.0]", "230.0",
                   "55.0 [52.0, 58.0]", "49.0 [46.0, 52.0]", "+6.0", "yes: baseline"]
    assert setup_row("kitti", _report())[2:3] == ["the dataset's own (one setup)"]
    assert setup_row("kitti", _report())[-1] == "no"
    # A report with the paired interval gives it beside the margin.
    report = _report()
    report["predictors"][1]["paired_vs_baselines"] = {"Constant velocity": {"prediction": {
        "dynamic_balanced": {"value": 6.0, "low": 1.5, "high": 10.25}}}}
    assert setup_row("kitti", report)[7] == "+6.0 [+1.5, +10.2]"


def test_a_report_without_baselines_or_a_bad_argument_is_refused(tmp_path, capsys):
    report = _report()
    report["predictors"] = report["predictors"][:2]   # the model's rows only
    with pytest.raises(ConfigError, match="baseline"):
        setup_row("x", report)
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "report.json").write_text(json.dumps(_report()))
    assert main([f"a={tmp_path / 'r'}", "--out", str(tmp_path / "t.md")]) == 0
    assert "| a | 12 |" in (tmp_path / "t.md").read_text()
    assert main(["no-equals-sign"]) == 2
    assert main([f"b={tmp_path / 'missing'}"]) == 2
    assert "cannot read the report" in capsys.readouterr().err
