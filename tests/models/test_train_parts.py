"""The three parts of a run, each alone: its data (prepare_data), where it starts (restore) and
the loop (run_loop)."""

from __future__ import annotations

import csv
import math
from dataclasses import replace

import pytest
import torch
from test_train import SIZE, T, tiny_model, write_box_dataset
from test_train_streams import streams_root  # noqa: F401  (a fixture)

from ogm_infer.errors import ConfigError
from ogm_models.checkpoint import load_checkpoint, save_checkpoint
from ogm_models.nets import build_model
from ogm_models.train_config import TrainConfig
from ogm_models.train_data import prepare_data
from ogm_models.train_log import LOG_FIELDS, LogWriter
from ogm_models.train_loop import run_loop
from ogm_models.train_restore import Start, restore

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def run_config(tmp_path, **kw) -> TrainConfig:
    root = write_box_dataset(tmp_path / "ds", {"a": 4, "b": 4})
    model = replace(tiny_model("diff2", "diff"), encoder_channels=(4, 8), core_channels=8,
                    classifier_channels=4, grid_rows=64, grid_cols=64)   # the grid: the data's
    base = dict(data=str(root), out=str(tmp_path / "run"), model=model, steps=3, batch_size=2,
                crop=(16, 16), val_fraction=0.25, val_every=2, log_every=1, seed=1)
    return TrainConfig(**{**base, **kw})


def test_prepare_data_splits_the_segments_and_takes_the_grid_from_the_dataset(tmp_path):
    data = prepare_data(run_config(tmp_path))
    assert not data.streams and (data.train_count, data.val_count) == (6, 2)
    assert (data.cfg.model.grid_rows, data.cfg.model.grid_cols) == (SIZE, SIZE)
    batch = next(iter(data.train_loader))
    assert batch["grids"].shape == (2, T, 16, 16)
    assert batch["features"].shape == (2, 4, 2, 16, 16)      # loader features: on for segments
    assert next(iter(data.val_loader))["grids"].shape[-2:] == (SIZE, SIZE)   # full grids
    meta = data.metadata()
    assert (meta["train_segments"], meta["val_segments"]) == (6, 2)
    assert meta["grid_spec"]["rows"] == SIZE and meta["farneback"]["winsize"] == 15
    off = prepare_data(run_config(tmp_path, loader_features=False))
    assert "features" not in next(iter(off.train_loader))
    with pytest.raises(ConfigError, match="no target"):
        prepare_data(run_config(tmp_path, model=replace(tiny_model(), tau_i=T)))


def test_prepare_data_on_streams_refuses_what_only_segments_have(streams_root, tmp_path):  # noqa: F811
    model = replace(tiny_model("diff2", "diff"), encoder_channels=(4, 8), core_channels=8,
                    classifier_channels=4, tau_i=10, tau_p=10)
    cfg = TrainConfig(data=str(streams_root), out=str(tmp_path / "run"), model=model,
                      batch_size=1, crop=(32, 32), val_fraction=0.5)
    data = prepare_data(cfg)
    assert data.streams and (data.train_count, data.val_count) == (1, 1)
    assert data.metadata()["formulation"]["kind"] == "rolling"
    with pytest.raises(ConfigError, match="loader_features"):
        prepare_data(replace(cfg, loader_features=True))
    with pytest.raises(ConfigError, match="tau_i"):
        prepare_data(replace(cfg, model=replace(model, tau_i=6)))


def test_restore_starts_fresh_resumes_its_own_run_or_warm_starts_from_another(tmp_path):
    cfg = prepare_data(run_config(tmp_path)).cfg
    fresh = restore(cfg, resume=True)     # nothing to resume yet
    assert (fresh.step, fresh.best, fresh.init_from) == (0, math.inf, None)

    # A run that stopped at step 5 with a best validation loss of 0.3.
    torch.manual_seed(7)
    own = build_model(cfg.model)
    opt = torch.optim.Adam(own.parameters())
    own(torch.rand(1, T, SIZE, SIZE)).logits.mean().backward()
    opt.step()
    save_checkpoint(f"{cfg.out}/latest.pt", own, opt, 5,
                    {"best_val_loss": 0.3, "init_from": {"checkpoint": "x.pt", "step": 9,
                                                         "fresh": []}})
    back = restore(cfg, resume=True)
    assert (back.step, back.best) == (5, 0.3)
    assert back.init_from == {"checkpoint": "x.pt", "step": 9, "fresh": []}
    for k, v in own.state_dict().items():
        assert torch.equal(back.net.state_dict()[k], v), k
    assert len(back.optimizer.state_dict()["state"]) == len(opt.state_dict()["state"]) > 0
    assert restore(cfg, resume=False).step == 0          # without --resume the run starts over
    with pytest.raises(ConfigError, match="holds"):
        restore(replace(cfg, model=replace(cfg.model, core_channels=4)), resume=True)

    # Another run's weights, with the constant-velocity rules added: the weights only.
    warm = restore(replace(cfg, out=str(tmp_path / "warm"), init_from=f"{cfg.out}/latest.pt",
                           model=replace(cfg.model, compensation_prior="constant_velocity")),
                   resume=True)
    assert warm.step == 0 and warm.init_from == {"checkpoint": f"{cfg.out}/latest.pt", "step": 5,
                                                 "fresh": []}
    for k, v in own.state_dict().items():
        assert torch.equal(warm.net.state_dict()[k], v), k
    assert not warm.optimizer.state_dict()["state"]
    with pytest.raises(ConfigError, match="--init-from"):
        restore(replace(cfg, out=str(tmp_path / "other"), init_from=f"{cfg.out}/latest.pt",
                        model=replace(cfg.model, core_channels=4)), resume=False)


def test_run_loop_steps_validates_checkpoints_and_logs_then_goes_on_after_a_resume(tmp_path):
    data = prepare_data(run_config(tmp_path))
    torch.manual_seed(0)
    start = restore(data.cfg, resume=False)
    summary = run_loop(data, start, start.net, {"note": "given"})
    assert summary["steps"] == 3 and summary["samples_per_s"] > 0
    latest = load_checkpoint(f"{data.cfg.out}/latest.pt")
    assert latest.step == 3 and latest.metadata["note"] == "given"
    assert math.isfinite(latest.metadata["val_loss"])
    assert summary["best_val_loss"] == min(latest.metadata["best_val_loss"], latest.metadata["val_loss"])
    assert load_checkpoint(f"{data.cfg.out}/best.pt").step in (2, 3)
    rows = list(csv.DictReader(open(f"{data.cfg.out}/train_log.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3]
    assert [r["val_loss"] != "" for r in rows] == [False, True, True]
    assert all(math.isfinite(float(r["loss"])) for r in rows)

    more = replace(data, cfg=replace(data.cfg, steps=5))
    back = restore(more.cfg, resume=True)
    assert run_loop(more, back, back.net, {}, resume=True)["steps"] == 5
    rows = list(csv.DictReader(open(f"{data.cfg.out}/train_log.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5]
    assert load_checkpoint(f"{data.cfg.out}/latest.pt").step == 5


def test_run_loop_trains_the_weights_it_is_given(tmp_path):
    """A start with lr so small that Adam cannot move the weights: the loop trains what it is
    handed, and its checkpoints hold it."""
    data = prepare_data(run_config(tmp_path, steps=1, lr=1e-12))
    torch.manual_seed(3)
    net = build_model(data.cfg.model)
    given = {k: v.clone() for k, v in net.state_dict().items()}
    start = Start(net, torch.optim.Adam(net.parameters(), lr=1e-12))
    run_loop(data, start, net, {})
    saved = load_checkpoint(f"{data.cfg.out}/latest.pt").model.state_dict()
    for k, v in given.items():
        torch.testing.assert_close(saved[k], v, msg=k)


def test_a_resumed_log_keeps_the_columns_it_was_begun_with(tmp_path):
    path = tmp_path / "train_log.csv"
    old = [*LOG_FIELDS[:7], "teacher_forcing", *LOG_FIELDS[7:]]   # a log of an earlier version
    path.write_text(",".join(old) + "\n" + ",".join("1" if k == "step" else "" for k in old) + "\n")
    log = LogWriter(path, append=True)
    log.write({"step": 2, "loss": 0.5})
    log.close()
    rows = list(csv.DictReader(path.open()))
    assert list(rows[1]) == old and rows[1]["step"] == "2" and rows[1]["loss"] == "0.5"
    LogWriter(path, append=False).close()
    assert path.read_text().strip() == ",".join(LOG_FIELDS)


def test_patience_ends_a_run_at_the_validation_that_exhausts_it_and_a_resume_counts_on(
        tmp_path, monkeypatch):
    """Validation losses scripted per step: the best at step 2, then none lower; with patience 2
    and a validation every step the run ends at step 4 of 10, latest.pt there, best.pt at 2.
    Resumed with more patience it counts from step 2's best, not from its own start."""
    import ogm_models.train_loop as loop
    losses = {1: 1.0, 2: 0.9, 3: 0.95, 4: 0.91, 5: 0.92, 6: 0.89}
    data = prepare_data(run_config(tmp_path, steps=10, val_every=1, patience=2))
    start = restore(data.cfg, resume=False)
    steps = [0]   # optimizer steps taken: the step a validation follows
    real_step = torch.optim.Adam.step

    def counting_step(self, *a, **k):
        steps[0] += 1
        return real_step(self, *a, **k)

    monkeypatch.setattr(torch.optim.Adam, "step", counting_step)
    monkeypatch.setattr(loop, "validate", lambda *a, **k: losses[steps[0]])
    summary = run_loop(data, start, start.net, {})
    assert (summary["steps"], summary["patience_stop"], summary["stopped"]) == (4, True, False)
    latest = load_checkpoint(f"{data.cfg.out}/latest.pt")
    assert latest.step == 4 and latest.metadata["best_step"] == 2
    assert load_checkpoint(f"{data.cfg.out}/best.pt").step == 2
    # The same rule resumed: already out of patience, it trains no further step.
    again = restore(data.cfg, resume=True)
    assert again.best_step == 2
    assert run_loop(data, again, again.net, {}, resume=True)["steps"] == 4
    # With patience 4 it goes on from step 4: step 6's loss is a new best, and four more
    # validations without one end it at step 10, its last.
    more = replace(data, cfg=replace(data.cfg, patience=4))
    losses.update({7: 0.95, 8: 0.95, 9: 0.95, 10: 0.95})
    back = restore(more.cfg, resume=True)
    assert run_loop(more, back, back.net, {}, resume=True)["steps"] == 10
    assert load_checkpoint(f"{data.cfg.out}/best.pt").step == 6


def test_patience_must_count_at_least_one_validation(tmp_path):
    with pytest.raises(ConfigError, match="patience"):
        run_config(tmp_path, patience=0)
