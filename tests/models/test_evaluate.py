"""ogm-eval end to end on tiny segments written here, and the figure colour code."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from ogm_infer.features import FarnebackParams
from ogm_evaluation.metrics import MetricsConfig
from ogm_datasets.images import (FN_RED, FP_BLUE, TN_BLACK, TP_GREEN, UNSEEN_GREY,
                                   UNSEEN_PREDICTED, compensation_image, outcome_image)
from ogm_models.evaluate import EvalConfig, EvaluationError, evaluate, main
from toy_dataset import toy_checkpoint, toy_metadata, write_toy_dataset


def test_outcome_and_compensation_colours():
    prob = np.array([[0.9, 0.9, 0.1, 0.1, 0.6, 0.2]])
    target = np.array([[1, 0, 1, 0, 1, 1]], bool)
    visible = np.array([[1, 1, 1, 1, 0, 0]], bool)
    img = outcome_image(prob, target, visible)
    assert [tuple(px) for px in img[0]] == [TP_GREEN, FP_BLUE, FN_RED, TN_BLACK,
                                           UNSEEN_PREDICTED, UNSEEN_GREY]
    comp = compensation_image(np.array([[1.0, -0.5, 0.0]]))
    assert [tuple(px) for px in comp[0]] == [(0, 255, 0), (128, 0, 0), (0, 0, 0)]


def test_ogm_eval_baselines_only_uses_dynamic_cells_without_objects(tmp_path, capsys):
    data = write_toy_dataset(tmp_path / "data", with_objects=False)
    out = tmp_path / "eval"
    assert main(["--data", str(data), "--baselines", "--out", str(out), "--figures", "1",
                 "--bootstrap", "50", "--no-progress"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["second_region"] == "dynamic"
    assert report["dataset"]["segments"] == 3
    rows = {r["name"]: r for r in report["predictors"]}
    assert set(rows) == {"Persistence", "Constant velocity"}
    pers = rows["Persistence"]["summary"]["regions"]
    cv = rows["Constant velocity"]["summary"]["regions"]
    # persistence is wrong on every dynamic cell; constant velocity follows the boxes
    assert pers["dynamic"]["prediction"]["tp"]["value"] == 0.0
    assert pers["dynamic"]["prediction"]["tn"]["value"] == 0.0
    assert cv["dynamic"]["prediction"]["tp"]["value"] > 50.0
    assert cv["all"]["prediction"]["tp"]["value"] > pers["all"]["prediction"]["tp"]["value"]
    assert sorted(r["order"] for r in report["predictors"]) == [1, 2]
    assert rows["Constant velocity"]["order"] == 1
    for r in report["predictors"]:
        e = r["summary"]["regions"]["all"]["whole"]["s100"]
        assert e["low"] <= e["value"] <= e["high"]
        assert r["ms_per_frame"]["value"] > 0
    table = (out / "table.md").read_text()
    assert "Dynamic cells, prediction seq." in table and "Objects only" not in table
    assert "| Persistence | - |" in table and "| Const. vel. | Farneback |" in table
    figures = report["figures"]
    # the static scene has no dynamic cells: never the segment picked for the figures
    assert [f for f in figures if f.endswith("_sequence.png")] == ["figures/toy_000000_sequence.png"]
    for f in figures:
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Accuracy (Table 2 layout)" in capsys.readouterr().out


def test_ogm_eval_scores_checkpoints_on_objects_masks(tmp_path):
    data = write_toy_dataset(tmp_path / "data", with_objects=True)
    ck1 = toy_checkpoint(tmp_path / "diff2" / "best.pt", "diff2", "diff", toy_metadata())
    ck2 = toy_checkpoint(tmp_path / "ed" / "best.pt", "ed", "none", toy_metadata())
    out = tmp_path / "eval"
    assert main(["--data", str(data), "--checkpoint", str(ck1), str(ck2), "--baselines",
                 "--out", str(out), "--figures", "1", "--bootstrap", "50", "--threads", "1",
                 "--no-progress"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["second_region"] == "objects"
    assert report["dataset"]["segments_with_objects"] == 3
    names = [r["name"] for r in report["predictors"]]
    assert names == ["Diff.2 Ext2", "ED Base", "Persistence", "Constant velocity"]
    for r in report["predictors"]:
        for region in ("all", "objects", "dynamic"):
            for horizon in ("whole", "prediction"):
                s = r["summary"]["regions"][region][horizon]
                assert s["cells"] > 0
                # SSIM lies in [-1, 1]: an untrained model's grid can score below zero
                assert 0.0 <= s["tn"]["value"] <= 100.0 and -100.0 <= s["s100"]["value"] <= 100.0
    # Each model row leads each baseline by the difference of their rows, on the same segments.
    rows = {r["name"]: r for r in report["predictors"]}
    for model in ("Diff.2 Ext2", "ED Base"):
        for baseline in ("Persistence", "Constant velocity"):
            lead = rows[model]["paired_vs_baselines"][baseline]["prediction"]["sum_all"]
            mine = rows[model]["summary"]["derived"]["prediction"]["sum_all"]["value"]
            theirs = rows[baseline]["summary"]["derived"]["prediction"]["sum_all"]["value"]
            assert lead["value"] == pytest.approx(mine - theirs)
            assert lead["low"] <= lead["value"] <= lead["high"]
    assert "paired_vs_baselines" not in rows["Persistence"]
    # The compensation measure covers the init-phase steps 1..10 (input frames 1..10, targets
    # 2..11) of every segment: its changed cells are the data's, whatever the model.
    changed = 0
    for rec in json.loads((data / "manifest.json").read_text())["segments"]:
        seg = np.load(data / rec["file"])
        o, v = seg["ogm"].astype(bool), seg["visible"]
        changed += int(sum(np.count_nonzero(v[k - 1] & v[k] & (o[k - 1] != o[k])) for k in range(1, 11)))
    comp = report["predictors"][0]["compensation"]
    assert comp["changed_cells"] == changed > 0 and comp["n_segments"] == 3
    assert comp["ratio"]["value"] > 0 and comp["changed_mean"]["value"] > 0
    assert report["predictors"][1]["compensation"] is None
    table = (out / "table.md").read_text()
    assert "| Diff.2 | Ext2 |" in table and "| ED | Base |" in table
    assert "## Compensation measure" in table
    assert "Objects only, whole seq." in table and "## Dynamic cells" in table
    seq = [f for f in report["figures"] if f.endswith("_sequence.png")]
    assert len(seq) == 1 and (out / seq[0]).stat().st_size > 0


def test_ogm_eval_refuses_mismatched_preprocessing_and_empty_runs(tmp_path, capsys):
    data = write_toy_dataset(tmp_path / "data", with_objects=False)
    meta = dict(toy_metadata(), farneback=FarnebackParams(winsize=9).to_dict())
    ck = toy_checkpoint(tmp_path / "ck.pt", "ed", "farneback", meta)
    assert main(["--data", str(data), "--checkpoint", str(ck), "--out", str(tmp_path / "e")]) == 2
    assert "farneback" in capsys.readouterr().err
    assert main(["--data", str(data), "--out", str(tmp_path / "e")]) == 2
    assert "nothing to evaluate" in capsys.readouterr().err
    assert main(["--data", str(tmp_path / "missing"), "--baselines", "--out", str(tmp_path / "e")]) == 2
    assert "manifest" in capsys.readouterr().err



def test_two_checkpoints_of_one_name_and_folder_get_rows_of_their_own(tmp_path, capsys):
    """Rows are keyed by name: two ``default/checkpoint.pt`` (a model and the one it replaces)
    are told apart by their paths, and one checkpoint given twice is refused rather than
    pooled into one row."""
    data = write_toy_dataset(tmp_path / "data", with_objects=False)
    new = toy_checkpoint(tmp_path / "new" / "default" / "checkpoint.pt", "diff2", "diff", toy_metadata())
    old = toy_checkpoint(tmp_path / "old" / "default" / "checkpoint.pt", "diff2", "diff", toy_metadata())
    out = tmp_path / "eval"
    assert main(["--data", str(data), "--checkpoint", str(new), str(old), "--out", str(out),
                 "--bootstrap", "10", "--threads", "1", "--no-progress"]) == 0
    rows = json.loads((out / "report.json").read_text())["predictors"]
    assert [r["name"] for r in rows] == [f"Diff.2 Ext2 ({new})", f"Diff.2 Ext2 ({old})"]
    segments = json.loads((out / "report.json").read_text())["dataset"]["segments"]
    assert all(r["summary"]["n_segments"] == segments for r in rows)
    assert main(["--data", str(data), "--checkpoint", str(new), str(new), "--out", str(out),
                 "--no-progress"]) == 2
    assert "given twice" in capsys.readouterr().err

def test_eval_config_round_trip_and_validation():
    cfg = EvalConfig(data="d", out="o", checkpoints=("a.pt", "b.pt"), baselines=True, figures=2,
                     threads=1, val_fraction=0.2, metrics=MetricsConfig(bootstrap_resamples=10))
    assert EvalConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(EvaluationError, match="val-fraction"):
        EvalConfig(data="d", out="o", baselines=True, val_fraction=1.5)


def _coarsened(fine, root):
    """``fine``'s segments gridded at half the cells over the same range: a cell is occupied
    (visible) when any of the 2 x 2 fine cells it covers is."""
    root.mkdir()
    manifest = json.loads((fine / "manifest.json").read_text())
    for rec in manifest["segments"]:
        seg = dict(np.load(fine / rec["file"]))
        for key in ("ogm", "visible", "objects"):
            if key in seg:
                a = seg[key]
                seg[key] = a.reshape(a.shape[0], a.shape[1] // 2, 2, a.shape[2] // 2, 2).max(axis=(2, 4))
        np.savez_compressed(root / rec["file"], **seg)
    spec = manifest["grid_spec"]
    manifest["grid_spec"] = dict(spec, rows=spec["rows"] // 2, cols=spec["cols"] // 2,
                                 resolution=2 * spec["resolution"])
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def test_ogm_eval_scores_a_coarse_model_upsampled_on_the_fine_targets(tmp_path, capsys):
    import torch
    from ogm_evaluation.metrics import evaluate_predictions, summarize
    from ogm_models.checkpoint import load_checkpoint, save_checkpoint
    from ogm_models.config import ModelConfig
    from ogm_models.nets import build_model
    from ogm_models.rollout import rollout

    fine = write_toy_dataset(tmp_path / "fine", with_objects=False)
    coarse = _coarsened(fine, tmp_path / "coarse")
    cmeta = dict(toy_metadata(), grid_spec=json.loads((coarse / "manifest.json").read_text())["grid_spec"])
    torch.manual_seed(0)
    ck = save_checkpoint(tmp_path / "c.pt", build_model(ModelConfig(
        kind="ed", features="none", grid_rows=16, grid_cols=16, encoder_channels=(4, 4),
        core_channels=4, core_layers=2)), metadata=cmeta)
    out = tmp_path / "eval"
    metrics = MetricsConfig(bootstrap_resamples=20)
    assert main(["--data", str(fine), "--coarse", f"{ck}={coarse}", "--baselines", "--out", str(out),
                 "--bootstrap", "20", "--threads", "1", "--no-progress"]) == 0
    rows = json.loads((out / "report.json").read_text())["predictors"]
    assert [r["name"] for r in rows] == ["ED Base (16x16 upsampled)", "Persistence", "Constant velocity"]
    # The same numbers by hand: the coarse model on the coarse segment, each cell's probability
    # repeated over the 2 x 2 fine cells it covers, scored against the fine segment.
    net = load_checkpoint(ck).model.eval()
    counts = []
    for rec in json.loads((fine / "manifest.json").read_text())["segments"]:
        lo, hi = np.load(coarse / rec["file"]), dict(np.load(fine / rec["file"]))
        with torch.no_grad():
            p = rollout(net, torch.from_numpy(lo["ogm"][None].astype(np.float32)), tau_i=10,
                        farneback=FarnebackParams()).probs[0].numpy()
        counts.append(evaluate_predictions(np.kron(p, np.ones((1, 2, 2), np.float32)), hi, metrics))
    want = summarize(counts, metrics)["regions"]["all"]["prediction"]
    got = rows[0]["summary"]["regions"]["all"]["prediction"]
    assert got["cells"] == rows[1]["summary"]["regions"]["all"]["prediction"]["cells"] == want["cells"]
    for m in ("tp", "tn", "s100"):
        assert got[m]["value"] == pytest.approx(want[m]["value"], abs=1e-9)

    # A coarse dataset must be the same segments over the same range at a whole factor.
    m = json.loads((coarse / "manifest.json").read_text())
    bad = {"factor": dict(m, grid_spec=dict(m["grid_spec"], resolution=0.5)),
           "drives": dict(m, source={"kind": "other"}),
           "segments": dict(m, segments=m["segments"][:2])}
    for what, manifest in bad.items():
        (coarse / "manifest.json").write_text(json.dumps(manifest))
        assert main(["--data", str(fine), "--coarse", f"{ck}={coarse}", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert {"factor": "whole factor", "drives": "different drives", "segments": "lacks 1"}[what] in err
    assert main(["--data", str(fine), "--coarse", str(ck), "--out", str(out)]) == 2
    assert "CKPT=DATA" in capsys.readouterr().err


def test_ogm_eval_reports_the_learners_share_of_a_prior_models_compensation(tmp_path):
    data = write_toy_dataset(tmp_path / "data", with_objects=True)
    ck = toy_checkpoint(tmp_path / "cv" / "best.pt", "diff2", "diff", toy_metadata(),
                        compensation_prior="constant_velocity")
    out = tmp_path / "eval"
    assert main(["--data", str(data), "--checkpoint", str(ck), "--out", str(out), "--figures", "0",
                 "--bootstrap", "50", "--threads", "1", "--no-progress"]) == 0
    [row] = json.loads((out / "report.json").read_text())["predictors"]
    whole, learned = row["compensation"], row["learned_compensation"]
    assert learned["changed_cells"] == whole["changed_cells"] > 0
    # The toy boxes move: constant velocity's change lands on the changed cells.
    assert whole["changed_mean"]["value"] > learned["changed_mean"]["value"]
    assert "learned share (without the prior)" in (out / "table.md").read_text()


def test_ogm_eval_scores_a_setup_outside_the_limits_only_under_the_evaluation_override(tmp_path):
    from ogm_infer.lidar_presets import VLP_16
    from ogm_infer.scan_to_grid import PreprocessConfig

    data = write_toy_dataset(tmp_path / "data", with_objects=False)
    kitti = PreprocessConfig()
    manifest = json.loads((data / "manifest.json").read_text())
    vlp16 = kitti.with_sensor(dataclasses.replace(kitti.sensor_setup(), lidar=VLP_16,
                                                  sensor_height=1.9)).sensor_setup()
    manifest.update(preprocess=kitti.to_dict(), sensor_setups={"toy": vlp16.to_dict()})
    (data / "manifest.json").write_text(json.dumps(manifest))
    ck = toy_checkpoint(tmp_path / "ed" / "best.pt", "ed", "none",
                        {**toy_metadata(), "preprocess": kitti.to_dict()})
    args = ["--data", str(data), "--checkpoint", str(ck), "--out", str(tmp_path / "eval"),
            "--bootstrap", "20", "--threads", "1", "--no-progress"]
    with pytest.raises(EvaluationError, match=r"drive toy .*'lidar': \('vlp16', 'hdl64e'\).*"
                                              r"--outside-limits REASON"):
        evaluate(EvalConfig(data=str(data), out=str(tmp_path / "x"), checkpoints=(str(ck),)),
                 progress=False)
    assert main(args + ["--outside-limits", "per-setup baseline of the KITTI model"]) == 0
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    outside = report["outside_limits"]
    assert outside["reason"] == "per-setup baseline of the KITTI model"
    assert outside["checkpoints"][str(ck)]["toy"][0].startswith("sensor_height 1.9")
    table = (tmp_path / "eval" / "table.md").read_text()
    assert "Scored outside the models' sensor limits" in table and "per-setup baseline" in table
