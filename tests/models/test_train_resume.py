"""An exact resume: a run stopped and resumed trains on the same samples, with the same crops and
dropped scans, at the same learning rates, and ends with the same weights bit for bit as the run
made in one go (one thread); a resume under another data order is refused. A run stops itself
after max_minutes with a resumable checkpoint, and goes on from a copy of it kept elsewhere
(resume_from)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_train import _cli_args, write_box_dataset
from test_train_streams import _args as stream_args
from test_train_streams import streams_root  # noqa: F401  (a fixture)

from ogm_models.checkpoint import load_checkpoint
from ogm_models.train import main
from ogm_models.train_order import EpochSampler

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def assert_same_run(a: Path, b: Path) -> None:
    """The two run folders end with the same weights and optimizer state, bit for bit, and
    logged the same losses at the steps both logged."""
    ka, kb = load_checkpoint(a / "latest.pt"), load_checkpoint(b / "latest.pt")
    assert ka.step == kb.step
    wa, wb = ka.model.state_dict(), kb.model.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa), [k for k in wa if not torch.equal(wa[k], wb[k])]
    sa, sb = ka.optimizer_state["state"], kb.optimizer_state["state"]
    assert sa.keys() == sb.keys()
    for k in sa:
        assert all(torch.equal(sa[k][n], sb[k][n]) for n in sa[k]), k
    assert ka.train_state["epoch"] == kb.train_state["epoch"]
    assert ka.train_state["batch"] == kb.train_state["batch"]
    assert ka.metadata["best_val_loss"] == kb.metadata["best_val_loss"]
    la = {r["step"]: r for r in csv.DictReader((a / "train_log.csv").open())}
    lb = {r["step"]: r for r in csv.DictReader((b / "train_log.csv").open())}
    for step in la.keys() & lb.keys():
        assert (la[step]["loss"], la[step]["lr"], la[step]["epoch"]) == \
            (lb[step]["loss"], lb[step]["lr"], lb[step]["epoch"]), step


def test_the_epoch_sampler_is_a_function_of_seed_epoch_and_position():
    s = EpochSampler(7, 2, seed=3)
    assert s.batches == 4
    first = list(s)
    assert sorted(i for i, _ in first) == list(range(7))
    assert len({seed for _, seed in first}) == 7
    s.set_position(0, 2)
    assert list(s) == first[4:] and len(s) == 3
    s.set_position(1, 0)
    second = list(s)
    assert [i for i, _ in second] != [i for i, _ in first]          # each epoch its own order
    assert not {seed for _, seed in first} & {seed for _, seed in second}
    s.set_position(1, 0)
    assert list(s) == second
    assert list(EpochSampler(7, 2, seed=4)) != first
    # Two processes share out the same epoch order, padded to 8, each sample's seed its own.
    ranks = [EpochSampler(7, 2, seed=3, rank=r, world=2) for r in range(2)]
    order = ranks[0].order(0)
    assert sorted(order[:7]) == list(range(7)) and order[7] == order[0]
    assert [i for i, _ in ranks[0]] == order[0::2] and [i for i, _ in ranks[1]] == order[1::2]
    assert len({seed for r in ranks for _, seed in r}) == 8
    with pytest.raises(ValueError, match="no batch 4"):
        s.set_position(0, 4)


def test_a_segment_run_resumed_half_way_ends_bit_for_bit_as_one_run(tmp_path, capsys):
    """8 steps of batch 2 over 6 training segments (3 batches an epoch) with a warm-up: once in
    one go, once as 4 steps and a resume from the middle of the second epoch, the second half
    with a DataLoader worker (each sample's draws are its own, not the worker's)."""
    root = write_box_dataset(tmp_path / "ds", {"a": 4, "b": 4})
    extra = ["--val-every", "4", "--warmup-steps", "6", "--lr", "0.01"]
    one = tmp_path / "one"
    assert main(_cli_args(root, one, 8) + extra) == 0
    two = tmp_path / "two"
    assert main(_cli_args(root, two, 4) + extra) == 0
    state = load_checkpoint(two / "latest.pt").train_state
    assert (state["epoch"], state["batch"], state["samples"], state["batch_size"]) == (1, 1, 6, 2)
    # The DataLoader worker is a forked process: fork it from a fresh interpreter, not from the
    # test process, where forking beside threads earlier tests left behind segfaulted.
    resumed = subprocess.run([sys.executable, "-m", "ogm_models.train",
                              *_cli_args(root, two, 8), *extra, "--resume", "--workers", "1"],
                             capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert_same_run(one, two)
    rows = list(csv.DictReader((two / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == list(range(1, 9))
    assert [int(r["epoch"]) for r in rows] == [0, 0, 0, 1, 1, 1, 2, 2]

    # The position counts batches of 2 over 6 samples: another batch size is refused.
    assert main(_cli_args(root, two, 10) + extra + ["--resume", "--batch-size", "3"]) == 2
    err = capsys.readouterr().err
    assert "another data order" in err and "batches of 2" in err and "batches of 3" in err


def test_a_stream_run_resumed_ends_bit_for_bit_as_one_run(streams_root, tmp_path):  # noqa: F811
    """Streams with random crops, far-edge crops and dropped scans: 5 steps in one go, and 3
    then a resume to 5."""
    extra = ["--val-fraction", "0", "--drop-prob", "0.3", "--far-edge-crop", "0.5", "--seed", "4"]
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(stream_args(streams_root, one, steps=5) + extra) == 0
    assert main(stream_args(streams_root, two, steps=3) + extra) == 0
    assert main(stream_args(streams_root, two, steps=5) + extra + ["--resume"]) == 0
    assert_same_run(one, two)


def test_a_run_stopped_by_max_minutes_goes_on_from_a_copy_of_its_checkpoint(tmp_path, capsys):
    """A cosine schedule over 6 steps, stopped after its first step by the time limit: the
    checkpoint, copied away and the run folder deleted (a new machine), resumes to the run made
    in one go."""
    root = write_box_dataset(tmp_path / "ds", {"a": 4, "b": 4})
    extra = ["--lr-schedule", "cosine", "--warmup-steps", "2", "--lr", "0.01"]
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(_cli_args(root, one, 6) + extra) == 0
    capsys.readouterr()
    assert main(_cli_args(root, two, 6) + extra + ["--max-minutes", "1e-6"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["steps"] == 1 and summary["stopped"] is True
    assert "stopped at step 1 of 6" in captured.err and "--resume" in captured.err
    ck = load_checkpoint(two / "latest.pt")
    assert ck.step == 1 and ck.optimizer_state is not None and ck.metadata["val_loss"] is None
    assert (ck.train_state["epoch"], ck.train_state["batch"]) == (0, 1)
    assert not (two / "best.pt").exists()      # no validation at a time stop
    kept = tmp_path / "repo" / "recipes" / "resume" / "01-segment.pt"
    kept.parent.mkdir(parents=True)
    shutil.copy(two / "latest.pt", kept)
    shutil.rmtree(two)
    assert main(_cli_args(root, two, 6) + extra + ["--resume-from", str(kept)]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["stopped"] is False
    assert_same_run(one, two)
    assert [int(r["step"]) for r in csv.DictReader((two / "train_log.csv").open())] == \
        [2, 3, 4, 5, 6]

    # The run folder is now past the copy: going on from the copy would train steps again.
    assert main(_cli_args(root, two, 8) + extra + ["--resume-from", str(kept)]) == 2
    assert "behind the run folder" in capsys.readouterr().err
    assert main(_cli_args(root, two, 8) + ["--resume-from", str(tmp_path / "nowhere.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(_cli_args(root, two, 8) + ["--max-minutes", "0"]) == 2
    assert "max_minutes must be positive" in capsys.readouterr().err


def _torchrun(args: list[str]) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "ogm_models.train", *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_a_two_process_run_stopped_by_time_and_resumed_ends_bit_for_bit_as_one_run(tmp_path):
    """torchrun, 2 gloo processes of one thread, stopped by max_minutes after the first step (both
    processes stop together) and resumed from a copy of latest.pt: each process's share of the
    epoch order, its generator states and gloo's fixed reduction order make it exact here too."""
    root = write_box_dataset(tmp_path / "ds", {"a": 5, "b": 4})
    extra = ["--val-every", "2", "--warmup-steps", "3"]
    one, two = tmp_path / "one", tmp_path / "two"
    _torchrun(_cli_args(root, one, 5) + extra)
    _torchrun(_cli_args(root, two, 5) + extra + ["--max-minutes", "1e-6"])
    ck = load_checkpoint(two / "latest.pt")
    assert ck.step == 1 and ck.train_state["world"] == 2 and len(ck.train_state["rng"]) == 2
    kept = shutil.copy(two / "latest.pt", tmp_path / "kept.pt")
    shutil.rmtree(two)
    _torchrun(_cli_args(root, two, 5) + extra + ["--resume-from", str(kept)])
    assert_same_run(one, two)
