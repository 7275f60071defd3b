"""Dataset, checkpoints, overfitting a moving box, ogm-train (single process and torchrun/gloo)."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ogm_datasets.segments import SegmentRecord
from ogm_models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ogm_models.config import ModelConfig
from ogm_models.dataset import SegmentDataset, open_dataset, split_records
from ogm_models.losses import ogm_loss
from ogm_models.nets import build_model
from ogm_models.train import TrainConfig, main

SIZE, T = 32, 8


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def box_segment(start: int, size: int = SIZE, length: int = T) -> dict[str, np.ndarray]:
    """A 5x6 box driving down the grid two cells a frame; the left quarter is never visible."""
    ogm = np.zeros((length, size, size), np.uint8)
    for k in range(length):
        r = (start + 2 * k) % (size - 6)
        ogm[k, r:r + 5, 12:18] = 1
    visible = np.ones_like(ogm, dtype=bool)
    visible[:, :, : size // 4] = False
    ogm &= visible
    return {"ogm": ogm, "visible": visible, "poses": np.zeros((length, 3)),
            "timestamps": np.arange(length) * 0.1, "t0_index": np.int64(length // 2 - 1)}


def write_box_dataset(root: Path, drives: dict[str, int]) -> Path:
    """A dataset folder in ogm-prepare's format (manifest + .npz segments)."""
    root.mkdir(parents=True, exist_ok=True)
    segments = []
    for drive, n in drives.items():
        for i in range(n):
            name = f"{drive}_{i * T:06d}.npz"
            np.savez_compressed(root / name, **box_segment(i))
            segments.append({"file": name, "drive": drive, "start_frame": i * T})
    manifest = {"version": 1, "source": {"kind": "test boxes"},
                "grid_spec": {"rows": SIZE, "cols": SIZE, "resolution": 0.2, "x_min": 0.0,
                              "y_min": -SIZE * 0.1},
                "preprocess": {"note": "synthetic"},
                "farneback": {"pyr_scale": 0.5, "levels": 3, "winsize": 15, "iterations": 3,
                              "poly_n": 5, "poly_sigma": 1.2, "flags": 0},
                "segment_length": T, "t0_index": T // 2 - 1, "segments": segments}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def tiny_model(kind="ed", features="diff") -> ModelConfig:
    return ModelConfig(kind=kind, features=features, grid_rows=SIZE, grid_cols=SIZE,
                       encoder_channels=(8, 16), core_channels=16, classifier_channels=8,
                       tau_i=4, tau_p=4)


def test_split_keeps_frames_apart():
    recs = [SegmentRecord(f"a{i}", "a", 10 * i) for i in range(10)]  # stride 10, length 20
    recs += [SegmentRecord(f"b{i}", "b", 20 * i) for i in range(3)]
    train, val = split_records(recs, 0.2, segment_length=20)
    assert [r.file for r in val] == ["a8", "a9", "b2"]
    assert "a7" not in [r.file for r in train]   # frames 70..89 overlap a8 (80..99)
    assert "a6" in [r.file for r in train] and "b1" in [r.file for r in train]
    assert split_records(recs[:2], 0.01, 20)[1] == [recs[1]]  # at least one when asked for any
    assert split_records(recs, 0.0, 20) == (sorted(recs[:10], key=lambda r: r.start_frame) + recs[10:], [])


def test_dataset_items_and_crops(tmp_path):
    root = write_box_dataset(tmp_path / "ds", {"d": 2})
    info = open_dataset(root)
    full = SegmentDataset(root, info.records)[1]
    assert full["grids"].shape == (T, SIZE, SIZE) and full["grids"].dtype == torch.float32
    torch.manual_seed(0)
    crop = SegmentDataset(root, info.records, crop=(12, 16))[1]
    assert crop["grids"].shape == (T, 12, 16)
    # One window, the same in every frame and in both arrays.
    hits = [(r, c) for r in range(SIZE - 11) for c in range(SIZE - 15)
            if torch.equal(full["grids"][:, r:r + 12, c:c + 16], crop["grids"])
            and torch.equal(full["visible"][:, r:r + 12, c:c + 16], crop["visible"])]
    assert hits
    with pytest.raises(ValueError, match="multiples of 4"):
        SegmentDataset(root, info.records, crop=(10, 16))
    with pytest.raises(ValueError, match="larger than"):
        SegmentDataset(root, info.records, crop=(64, 64))[0]


@pytest.mark.parametrize("kind,factor", [("ed", 10.0), ("diff1", 5.0)])
def test_overfits_a_moving_box(kind, factor):
    torch.manual_seed(0)
    seg = box_segment(0)
    grids = torch.from_numpy(seg["ogm"]).float()[None]
    visible = torch.from_numpy(seg["visible"]).float()[None]
    model = build_model(tiny_model(kind, "diff"))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    ce = []
    for _ in range(150):
        out = model(grids)
        terms = ogm_loss(out.logits, grids[:, 1:], visible[:, 1:], out.inputs, out.compensation)
        opt.zero_grad()
        terms.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        ce.append(float(terms.ce.detach()))
    assert ce[-1] < ce[0] / factor, (ce[0], ce[-1])


def test_checkpoint_round_trip_and_refusals(tmp_path):
    model = build_model(tiny_model("diff2", "farneback"))
    opt = torch.optim.Adam(model.parameters())
    meta = {"grid_spec": {"rows": SIZE}, "note": "x"}
    path = save_checkpoint(tmp_path / "m.pt", model, opt, step=7, metadata=meta)
    ck = load_checkpoint(path)
    assert ck.config == model.config and ck.step == 7 and ck.metadata == meta
    assert ck.optimizer_state is not None
    x = torch.rand(1, 6, SIZE, SIZE)
    with torch.no_grad():
        assert torch.equal(ck.model(x).logits, model(x).logits)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"format": 1, "payload": Path("x")}, tmp_path / "evil.pt")  # needs unpickling
    with pytest.raises(CheckpointError, match="cannot read"):
        load_checkpoint(tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(tmp_path / "bad.pt", model, metadata={"p": Path("x")})


def _cli_args(root: Path, out: Path, steps: int) -> list[str]:
    return ["--data", str(root), "--out", str(out), "--kind", "diff2", "--features", "diff",
            "--encoder-channels", "4", "8", "--core-channels", "8", "--classifier-channels", "4",
            "--tau-i", "4", "--steps", str(steps), "--batch-size", "2", "--crop", "16",
            "--val-fraction", "0.25", "--val-every", "3", "--log-every", "1", "--seed", "1",
            "--threads", "1", "--no-progress"]


def test_ogm_train_checkpoints_log_and_resume(tmp_path, capsys):
    root = write_box_dataset(tmp_path / "ds", {"a": 4, "b": 4})
    out = tmp_path / "run"
    assert main(_cli_args(root, out, 4)) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 4 and summary["samples_per_s"] > 0
    best = load_checkpoint(out / "best.pt")
    latest = load_checkpoint(out / "latest.pt")
    assert latest.step == 4 and best.step in (3, 4)
    assert latest.config.grid_rows == SIZE and latest.config.kind == "diff2"
    assert latest.metadata["farneback"]["winsize"] == 15
    assert latest.metadata["grid_spec"]["rows"] == SIZE and "preprocess" in latest.metadata
    assert latest.metadata["val_segments"] == 2
    cfg = TrainConfig.from_dict(json.loads((out / "train_config.json").read_text()))
    assert cfg.crop == (16, 16) and cfg.model.grid_rows == SIZE

    assert main(_cli_args(root, out, 6) + ["--resume"]) == 0
    assert load_checkpoint(out / "latest.pt").step == 6
    rows = list(csv.DictReader((out / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert all(float(r["loss"]) > 0 for r in rows) and rows[2]["val_loss"] != ""

    assert main(["--data", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert "manifest" in capsys.readouterr().err


def test_separate_validation_dataset(tmp_path, capsys):
    train_root = write_box_dataset(tmp_path / "train", {"a": 3})
    val_root = write_box_dataset(tmp_path / "val", {"v": 2})
    out = tmp_path / "run"
    assert main(_cli_args(train_root, out, 3) + ["--val-data", str(val_root)]) == 0
    meta = load_checkpoint(out / "latest.pt").metadata
    assert meta["train_segments"] == 3 and meta["val_segments"] == 2
    manifest = json.loads((val_root / "manifest.json").read_text())
    manifest["grid_spec"]["resolution"] = 0.4
    (val_root / "manifest.json").write_text(json.dumps(manifest))
    assert main(_cli_args(train_root, tmp_path / "run2", 1) + ["--val-data", str(val_root)]) == 2
    assert "other grid/preprocessing" in capsys.readouterr().err


def test_torchrun_two_gloo_processes(tmp_path):
    root = write_box_dataset(tmp_path / "ds", {"a": 6})
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "ogm_models.train", *_cli_args(root, out, 3)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert load_checkpoint(out / "latest.pt").step == 3
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 3


DDP_SYNC = """
import os
import torch, torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from ogm_models.config import ModelConfig
from ogm_models.nets import build_model
dist.init_process_group("gloo")
dist_rank = dist.get_rank()
torch.manual_seed(dist_rank)  # different weights and data per rank before DDP
net = build_model(ModelConfig(kind="diff2", features="diff", grid_rows=16, grid_cols=16,
                              encoder_channels=(4, 8), core_channels=8, classifier_channels=4, tau_i=2))
ddp = DistributedDataParallel(net)
opt = torch.optim.SGD(net.parameters(), lr=0.1)
ddp((torch.rand(2, 4, 16, 16) > 0.7).float()).logits.mean().backward()
opt.step()
s = torch.stack([p.detach().sum() for p in net.parameters()])
both = [torch.zeros_like(s) for _ in range(2)]
dist.all_gather(both, s)
assert torch.equal(both[0], both[1]), "ranks diverged: gradients were not averaged"
# Tear down DDP's reducer before its process group, and leave together. Even so, gloo's threads
# can still be joinable when the interpreter's C++ destructors run and abort the process
# ("terminate called without an active exception", seen in CI under load) after the check has
# passed, so each rank leaves without running them. A failed assert above still exits 1.
del ddp
dist.barrier()
dist.destroy_process_group()
print(f"rank {dist_rank} ok", flush=True)
os._exit(0)
"""


def test_ddp_rollout_averages_gradients(tmp_path):
    script = tmp_path / "ddp_sync.py"
    script.write_text(DDP_SYNC)
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                           "--nproc_per_node", "2", str(script)],
                          env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True,
                          timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "rank 0 ok" in proc.stdout and "rank 1 ok" in proc.stdout, proc.stdout


def test_config_file_and_flag_overrides(tmp_path):
    from ogm_models.config import ConfigError
    from ogm_models.train import _parser, config_from_args
    base = TrainConfig(data="d", out="o", model=tiny_model("ed_di", "farneback"), steps=50, crop=(32, 32))
    path = tmp_path / "run.json"
    path.write_text(json.dumps(base.to_dict()))
    assert config_from_args(_parser().parse_args(["--config", str(path)])) == base
    cfg = config_from_args(_parser().parse_args(["--config", str(path), "--steps", "7", "--crop", "0",
                                                 "--features", "diff", "--msssim-scales", "2"]))
    assert cfg.steps == 7 and cfg.crop is None and cfg.model.features == "diff"
    assert cfg.model.kind == "ed_di" and cfg.loss.msssim_scales == 2
    path.write_text(json.dumps({**base.to_dict(), "stpes": 3}))
    with pytest.raises(ConfigError, match="stpes"):
        config_from_args(_parser().parse_args(["--config", str(path)]))
    with pytest.raises(ConfigError, match="--data"):
        config_from_args(_parser().parse_args(["--out", "o"]))


def test_ogm_table_trains_each_configuration_once_with_one_budget(tmp_path, capsys):
    from ogm_models.table import main as table_main
    root = write_box_dataset(tmp_path / "ds", {"a": 3, "b": 1})
    out = tmp_path / "table"
    args = ["--data", str(root), "--out", str(out), "--steps", "2", "--crop", "16", "--tau-i", "4",
            "--only", "ed_none", "diff2_diff"]
    assert table_main(args) == 0
    runs = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert runs == ["diff2_diff", "ed_none"]
    configs = [load_checkpoint(out / r / "latest.pt") for r in runs]
    assert [c.step for c in configs] == [2, 2]
    assert {c.config.core_channels for c in configs} == {16}
    assert json.loads((out / "budget.json").read_text())["steps"] == 2
    capsys.readouterr()
    assert table_main(args) == 0  # resumable: finished runs are skipped
    assert capsys.readouterr().err.count(": done") == 2


def test_train_log_across_resumed_attempts(tmp_path):
    from ogm_models.train_log import LOG_FIELDS, read_train_log
    rows = [(10, 5.0), (20, 10.0), (30, 15.0),   # attempt 1 checkpointed at 20, died after 30
            (30, 4.0), (40, 8.0)]                # attempt 2 resumed from 20
    lines = [",".join(LOG_FIELDS)]
    for step, elapsed in rows:
        r = dict.fromkeys(LOG_FIELDS, "")
        r.update(step=str(step), loss=str(step / 100), elapsed_s=str(elapsed))
        lines.append(",".join(r[k] for k in LOG_FIELDS))
    (tmp_path / "train_log.csv").write_text("\n".join(lines) + "\n")
    log = read_train_log(tmp_path / "train_log.csv")
    assert [int(r["step"]) for r in log.rows] == [10, 20, 30, 40]
    assert log.rows[2]["elapsed_s"] == "4.0"     # the attempt that went on
    assert log.wall_s == 15.0 + 8.0 and log.attempts == 2


def test_learning_rate_schedule_by_hand():
    cfg = TrainConfig(data="d", out="o", steps=110, lr=1e-3, lr_schedule="cosine", warmup_steps=10,
                      min_lr_fraction=0.1)
    assert cfg.learning_rate(0) == pytest.approx(1e-4) and cfg.learning_rate(9) == pytest.approx(1e-3)
    assert cfg.learning_rate(10) == pytest.approx(1e-3)
    assert cfg.learning_rate(60) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))   # half way down
    assert cfg.learning_rate(110) == pytest.approx(1e-4)
    assert TrainConfig(data="d", out="o").learning_rate(500) == TrainConfig(data="d", out="o").lr
    from ogm_models.config import ConfigError
    for bad in ({"precision": "fp16"}, {"lr_schedule": "step"}, {"min_lr_fraction": 2.0},
                {"crop": (30, 32)}, {"val_fraction": 1.0}):
        with pytest.raises(ConfigError):
            TrainConfig(data="d", out="o", **bad)


def test_loader_features_in_the_rollout():
    from ogm_models.rollout import observed_features, rollout
    torch.manual_seed(0)
    seg = box_segment(3)
    grids = torch.from_numpy(seg["ogm"]).float()[None].repeat(2, 1, 1, 1)
    model = build_model(tiny_model("diff2", "diff")).eval()
    feats = torch.from_numpy(observed_features("diff", grids[0].numpy(), 4))[None].repeat(2, 1, 1, 1, 1)
    with torch.no_grad():
        inline = model(grids)
        ahead = model(grids, features=feats)
    # Features computed by the loader are exactly those the rollout computes itself.
    assert torch.equal(inline.logits, ahead.logits)
    # Fed-back steps take the previous step's probability (eq. 8).
    torch.testing.assert_close(inline.inputs[:, 4:], inline.probs[:, 3:-1])
    with pytest.raises(ValueError, match="features"):
        rollout(model, grids, features=feats[:, :2])


def test_ogm_train_throughput_options_bf16_channels_last_loader(tmp_path):
    root = write_box_dataset(tmp_path / "ds", {"a": 4, "b": 4})
    out = tmp_path / "run"
    # In a process of its own: the DataLoader worker is forked, and the suite's process has by
    # now loaded onnxruntime's and OpenVINO's thread pools; forking that process with
    # persistent workers killed the whole pytest run with SIGSEGV (after tests/export).
    cmd = [sys.executable, "-m", "ogm_models.train", *_cli_args(root, out, 2),
           "--precision", "bf16", "--channels-last", "--workers", "1", "--lr-schedule", "cosine"]
    proc = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 2
    rows = list(csv.DictReader((out / "train_log.csv").open()))
    assert [float(r["lr"]) for r in rows] == pytest.approx([1e-3, 5e-4])   # the cosine, half way
    assert all(math.isfinite(float(r["loss"])) for r in rows)
    cfg = json.loads((out / "train_config.json").read_text())
    assert cfg["precision"] == "bf16" and cfg["channels_last"] is True
    # The checkpoint of a channels-last run loads into a plain model.
    x = torch.rand(1, 6, SIZE, SIZE)
    with torch.no_grad():
        assert torch.isfinite(load_checkpoint(out / "latest.pt").model(x).logits).all()


def test_detach_compensation_cuts_only_the_classifier_gradient_into_the_learner():
    from ogm_infer.errors import ConfigError
    torch.manual_seed(0)
    seg = box_segment(3)
    grids = torch.from_numpy(seg["ogm"]).float()[None]
    visible = torch.from_numpy(seg["visible"]).float()[None]
    model = build_model(tiny_model("diff2", "diff"))

    def learner_grads(detach: bool, ce_only: bool) -> list[torch.Tensor]:
        model.zero_grad()
        model.detach_compensation = detach
        out = model(grids, 4)
        terms = ogm_loss(out.logits, grids[:, 1:], visible[:, 1:], out.inputs, out.compensation)
        (terms.ce if ce_only else terms.total).backward()
        return [p.grad.clone() if p.grad is not None else torch.zeros_like(p)
                for p in model.diff_learner.parameters()]

    with torch.no_grad():
        model.detach_compensation = False
        plain = model(grids, 4).logits
        model.detach_compensation = True
        assert torch.equal(model(grids, 4).logits, plain)   # same forward values
    # The classifier's cross-entropy still reaches the learner through the fed-back grid in the
    # prediction phase, so compare on the init phase only: there it is cut to zero.
    model.zero_grad()
    model.detach_compensation = True
    out = model(grids, 4)
    ogm_loss(out.logits[:, :3], grids[:, 1:4], visible[:, 1:4]).ce.backward()
    assert all(p.grad is None or float(p.grad.abs().max()) == 0.0 for p in model.diff_learner.parameters())
    assert any(float(g.abs().max()) > 0 for g in learner_grads(False, ce_only=True))
    assert any(float(g.abs().max()) > 0 for g in learner_grads(True, ce_only=False))  # own terms
    with pytest.raises(ConfigError):
        TrainConfig(data="d", out="o", model=tiny_model("ed", "none"), detach_compensation=True)


def test_init_from_carries_weights_into_a_run_with_the_constant_velocity_rules(tmp_path, capsys):
    root = write_box_dataset(tmp_path / "ds", {"a": 3})
    src, rules = tmp_path / "plain", tmp_path / "rules"
    assert main(_cli_args(root, src, 1)) == 0
    # One Adam step at lr 1e-12 moves each weight by about 1e-12: it keeps what it started from.
    assert main(_cli_args(root, rules, 1) + ["--compensation-prior", "constant_velocity",
                                              "--fed-back-features", "advected", "--lr", "1e-12",
                                              "--init-from", str(src / "latest.pt")]) == 0
    plain, warm = load_checkpoint(src / "latest.pt"), load_checkpoint(rules / "latest.pt")
    assert (warm.config.compensation_prior, warm.config.fed_back_features) == \
        ("constant_velocity", "advected")
    assert (plain.config.compensation_prior, plain.config.fed_back_features) == ("none", "input")
    for name, value in plain.model.state_dict().items():
        torch.testing.assert_close(warm.model.state_dict()[name], value, msg=name)
