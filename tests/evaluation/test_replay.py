"""ogm-predict: replays a drive through the runtime without torch, scores every forecast against
the grids observed later (aligned in time and space with what the stream saw), scores persistence
the same way, writes metrics.json and forecast pictures, and refuses bad arguments clearly."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
from conftest import KITTI_DATE, KITTI_DRIVE
from tiny_export import tiny_export

from ogm_evaluation.replay import main, picture_t0s, replay
from ogm_datasets.images import FN_RED, FP_BLUE, TP_GREEN, outcome_image
from ogm_evaluation.forecast_images import ForecastImageError, ForecastPicture
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor
from ogm_infer.backends import choose_backend, installed_backends
from ogm_infer.cpu_features import CpuFeatures

FRAMES = 25  # tau_i + tau_p = 20 scans give one scored forecast; 25 give six

# Run ogm-predict in a fresh interpreter in which importing torch fails.
NO_TORCH = textwrap.dedent("""
    import importlib.abc, sys
    class NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError("ogm-predict must not import torch")
    sys.meta_path.insert(0, NoTorch())
    from ogm_evaluation.replay import main
    code = main(sys.argv[1:])
    assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules)
    sys.exit(code)
""")


def _drive_dir(kitti_root):
    return kitti_root / KITTI_DATE / f"{KITTI_DATE}_drive_{KITTI_DRIVE}_sync"


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff")


def test_real_drive_without_torch_writes_metrics_and_pictures(export_dir, kitti_root, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-c", NO_TORCH, "--kitti-root", str(kitti_root), "--drive", KITTI_DRIVE,
         "--model-dir", str(export_dir), "--out", str(out), "--frames", str(FRAMES),
         "--images", "2", "--gif", "--no-progress"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "forecasts scored" in proc.stdout and "persistence" in proc.stdout

    doc = json.loads((out / "metrics.json").read_text())
    assert doc["drive"]["source"] == "kitti" and doc["drive"]["frames_replayed"] == FRAMES
    assert doc["forecasts"] == FRAMES - 10 + 1            # one per scan once tau_i were seen
    assert doc["scored_forecasts"] == FRAMES - 20 + 1     # those whose 10 future scans exist
    assert doc["unscored_forecasts"] == {"future beyond the end of the drive": 10}
    cmp = doc["comparison"]
    assert {"all", "dynamic"} <= set(cmp) and "objects" not in cmp  # the sample has no labels
    for region in ("all", "dynamic"):
        for name in ("tp", "tn", "s100", "nll", "brier"):
            assert len(cmp[region][name]["model_per_step"]) == 10
            v = cmp[region][name]["model"]
            assert v["value"] is not None and v["low"] <= v["value"] <= v["high"]
    # Persistence repeats the t0 grid, which by definition differs from the target on every
    # dynamic cell: exactly 0 % TP and TN there, unless the frames were misaligned.
    dyn = cmp["dynamic"]
    assert dyn["tp"]["persistence"]["value"] == 0.0 and dyn["tn"]["persistence"]["value"] == 0.0
    assert dyn["occupied_cells"] > 0
    # Over all visible cells persistence is good one step ahead and worse ten steps ahead.
    per_step = cmp["all"]["tp"]["persistence_per_step"]
    assert per_step[0] > 60.0 and per_step[0] > per_step[-1]
    # The default backend is "auto": what it chose for this CPU, and why, is in the metrics.
    cpu = CpuFeatures.detect()
    choice = doc["backend"]["choice"]
    assert choice["requested"] == "auto" and choice["cpu"] == cpu.to_dict() and choice["reason"]
    assert (doc["backend"]["name"], doc["backend"]["precision"]) == (
        choice["backend"], choice["precision"]) == choose_backend(None, cpu, installed_backends())
    assert doc["model"]["precision"] == "fp32" and doc["backend"]["cpu"]["model"]
    assert f"backend auto -> {choice['backend']} {choice['precision']}" in proc.stderr
    lat = doc["latency_ms"]
    assert lat["total"]["n"] == doc["forecasts"] and 0 < lat["total"]["median"] <= lat["total"]["p95"]

    t0s = sorted(picture_t0s(FRAMES, 10, 10, 2))
    assert t0s == [9, 14]
    for t0 in t0s:
        img = cv2.imread(str(out / f"forecast_{t0:06d}.png"))
        # 11 columns (t0 input + 10 steps) of 64-cell panels at 3 px per cell; 4 rows for a Diff
        # model (probability, model errors, persistence errors, compensation) under a title.
        assert img.shape[1] == 11 * 192 + 10 * 4 and img.shape[0] == 24 + 4 * (192 + 4)
        assert (out / f"forecast_{t0:06d}.gif").stat().st_size > 0


def test_without_a_drive_a_seeded_simulated_drive_is_generated_and_reused(export_dir, tmp_path):
    out = tmp_path / "out"
    args = [sys.executable, "-c", NO_TORCH, "--model-dir", str(export_dir), "--out", str(out),
            "--frames", "20", "--seed", "3", "--images", "1", "--no-progress",
            "--backend", "onnxruntime"]
    first = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stderr
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["drive"]["source"] == "simulated"
    assert doc["backend"]["choice"]["requested"] == "onnxruntime"
    assert "backend onnxruntime -> onnxruntime fp32: named explicitly" in first.stderr
    assert doc["drive"]["path"].startswith(str(out / "sim" / "seed3_20frames"))
    assert doc["forecasts"] == 11 and doc["scored_forecasts"] == 1
    # Simulated drives carry tracklets, so object cells are scored too.
    assert doc["comparison"]["objects"]["cells"] > 0
    assert (out / "forecast_000009.png").is_file()
    assert doc["compensation"]["n_segments"] == 1 and doc["compensation"]["ratio"]["value"] > 0
    scans = sorted((out / "sim").rglob("*.bin"))
    assert len(scans) == 20
    stamp = scans[0].stat().st_mtime_ns
    again = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert scans[0].stat().st_mtime_ns == stamp  # the same seed and length: not simulated again
    assert json.loads((out / "metrics.json").read_text())["comparison"] == doc["comparison"]
    # A drive cached by another simulator version is not reused.
    synth = next((out / "sim").rglob("synth.json"))
    meta = json.loads(synth.read_text())
    synth.write_text(json.dumps({**meta, "simulator_version": meta["simulator_version"] - 1}))
    from ogm_evaluation.replay import demo_drive
    demo_drive(out / "sim", seed=3, frames=20, progress=False)
    assert scans[0].stat().st_mtime_ns != stamp
    assert json.loads(synth.read_text())["simulator_version"] == meta["simulator_version"]


def test_forecasts_are_scored_against_the_frames_they_predict(export_dir, kitti_root):
    """The scored segment is the stream's own view: its first tau_i grids are the forecast's
    evidence, its t0 the forecast's frame and its last tau_p timestamps the forecast's."""
    drive = KittiDrive(_drive_dir(kitti_root))
    for mode in ("exact",):   # the one mode a segment-trained model runs
        predictor = StreamingPredictor.from_export_dir(export_dir, mode=mode, backend="onnxruntime")
        run = replay(drive, predictor, 22, picture_at={9, 11}, progress=False)
        assert run.forecasts == 13 and len(run.scored) == 3 == len(run.baseline_scored)
        assert [p.t0 for p in run.pictures] == [9, 11]
        for p in run.pictures:
            seg, fc = p.segment, p.forecast
            assert int(seg["frames"][int(seg["t0_index"])]) == p.t0
            np.testing.assert_array_equal(fc.no_evidence, ~seg["visible"][:10].any(axis=0))
            np.testing.assert_allclose(seg["timestamps"][10:], fc.timestamps, atol=0.02)
            np.testing.assert_array_equal(p.baseline, np.repeat(seg["ogm"][9:10], 10, axis=0))
            assert p.model_counts.frames.tolist() == list(range(11, 21))
        # One init-phase step per scored forecast: t0's observed grid against t0 + 1's.
        assert len(run.compensation) == len(run.scored)
        o, v = run.pictures[0].segment["ogm"].astype(bool), run.pictures[0].segment["visible"]
        changed = v[9] & v[10] & (o[9] != o[10])
        a = np.abs(run.pictures[0].forecast.compensation[0].astype(np.float64))
        np.testing.assert_allclose(run.compensation[run.pictures[0].t0 - 9],
                                   [a[changed].sum(), changed.sum(),
                                    a[v[9] & v[10] & ~changed].sum(), (v[9] & v[10] & ~changed).sum()])


def test_bad_arguments_are_refused_with_a_clear_message(export_dir, kitti_root, tmp_path, capsys):
    base = ["--model-dir", str(export_dir), "--out", str(tmp_path / "o"), "--no-progress"]
    assert main(["--kitti-root", str(kitti_root), "--drive", "0099", *base]) == 2
    assert "no drive 0099" in capsys.readouterr().err
    assert main(["--drive", str(_drive_dir(kitti_root)), "--frames", "12", *base]) == 2
    assert "at least tau_i + tau_p = 20" in capsys.readouterr().err
    assert main(["--drive", str(tmp_path / "nowhere"), *base]) == 2
    assert "drive folder missing" in capsys.readouterr().err
    assert main(["--drive", str(_drive_dir(kitti_root)), "--model-dir", str(tmp_path),
                 "--out", str(tmp_path / "o")]) == 2
    assert "manifest.json" in capsys.readouterr().err
    assert main(["--drive", str(_drive_dir(kitti_root)), "--backend", "tensorrt", *base]) == 2
    assert "unknown backend 'tensorrt'" in capsys.readouterr().err
    assert main(["--drive", str(_drive_dir(kitti_root)), "--backend", "onnxruntime",
                 "--precision", "bf16", *base]) == 2
    assert "runs fp32 only" in capsys.readouterr().err


def test_error_colours_follow_figure_6():
    prob = np.array([[0.9, 0.9, 0.1, 0.1, 0.9]], np.float32)
    occ = np.array([[1, 0, 1, 0, 1]], bool)
    vis = np.array([[1, 1, 1, 1, 0]], bool)
    rgb = outcome_image(prob, occ, vis)
    assert [tuple(c) for c in rgb[0, :4]] == [TP_GREEN, FP_BLUE, FN_RED, (0, 0, 0)]
    assert rgb[0, 4, 0] == rgb[0, 4, 1] == rgb[0, 4, 2] > 0  # not visible: grey, not scored
    with pytest.raises(ForecastImageError, match="must match probs"):
        ForecastPicture(probs=np.zeros((2, 4, 4), np.float32), no_evidence=np.zeros((4, 4), bool),
                        observed=np.zeros((4, 4), np.float32),
                        baseline=np.zeros((3, 4, 4), np.float32))
