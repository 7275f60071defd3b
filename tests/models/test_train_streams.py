"""ogm-train on a streams dataset (the rolling formulation): the TBPTT streaming rollout trains
with main's throughput and recipe options where they apply (bf16 autocast, channels-last, the
cosine schedule, the difference term), records the formulation in its checkpoint, and refuses
the segment-only options (loader features) with a ConfigError."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch
from tiny_export import SPEC, TINY_ROLLING
from turning_drive import TurningDrive

from ogm_datasets.segments import write_segment
from ogm_datasets.streams import KIND, StreamRecord, build_stream, stream_file_name
from ogm_infer.features import FarnebackParams
from ogm_infer.formulation import Formulation
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig
from ogm_models.checkpoint import load_checkpoint
from ogm_models.dataset import StreamDataset, open_stream_dataset
from ogm_models.train import main

# Short streams keep the test cheap (ogm-prepare streams writes 50 or more scans; the reader and
# the rollout take any length): 10 init-phase scans, then branches, the turn from scan 24.
LENGTH = 30

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def streams_root(tmp_path_factory):
    """Two drives' streams in ogm-prepare streams' layout (manifest as build_streams writes)."""
    root = tmp_path_factory.mktemp("streams_ds")
    builder = GridBuilder(SPEC, PreprocessConfig())
    records = []
    for seed, name in ((0, "a"), (1, "b")):
        rec = StreamRecord(stream_file_name(name, 0), name, 0)
        write_segment(root / rec.file, build_stream(TurningDrive(LENGTH, seed), builder,
                                                    TINY_ROLLING, 0, LENGTH, 10, 10))
        records.append(rec.to_dict())
    manifest = {"version": 1, "kind": KIND, "source": {"kind": "test turning drives"},
                "grid_spec": SPEC.to_dict(), "preprocess": PreprocessConfig().to_dict(),
                "farneback": FarnebackParams().to_dict(), "formulation": TINY_ROLLING.to_dict(),
                "tau_i": 10, "tau_p": 10, "stream_length": LENGTH, "streams": records}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def _args(root, out, steps=2):
    return ["--data", str(root), "--out", str(out), "--kind", "diff2", "--features", "diff",
            "--encoder-channels", "4", "8", "--core-channels", "8", "--classifier-channels", "4",
            "--steps", str(steps), "--batch-size", "1", "--crop", "32", "--val-fraction", "0.5",
            "--val-every", str(steps), "--log-every", "1", "--threads", "1", "--no-progress",
            "--tbptt", "10", "--branch-every", "5"]


def test_stream_dataset_crops_on_the_stride_lattice(streams_root):
    info = open_stream_dataset(streams_root)
    assert info.formulation == TINY_ROLLING and isinstance(info.formulation, Formulation)
    torch.manual_seed(0)
    item = StreamDataset(info, info.records, crop=(32, 32), drop_prob=0.5)[0]
    assert item.ogm.shape[1:] == (32, 32) and item.length == LENGTH
    assert item.drops, "a drop chance of one half drops some scans on the straight stretch"
    with pytest.raises(ValueError, match="multiples"):
        StreamDataset(info, info.records, crop=(30, 32))


def test_far_edge_crops_start_at_row_zero_as_often_as_asked(streams_root):
    """The far edge (row 0) is where the rolling frame's new cells enter; uniform crops of 32 on
    a 64-row grid start there once in 9, --far-edge-crop 0.5 about half the time."""
    info = open_stream_dataset(streams_root)
    full = StreamDataset(info, info.records)[0].ogm
    def at_edge(prob: float, n: int = 120) -> float:
        torch.manual_seed(1)
        ds = StreamDataset(info, info.records[:1], crop=(32, 32), far_edge_prob=prob)
        hits = 0
        for _ in range(n):
            crop = ds[0].ogm
            # A crop at row 0 is the top 32 rows of some 32 columns of the full grid.
            hits += any(torch.equal(crop, full[:, :32, c:c + 32]) for c in range(0, 33, 4))
        return hits / n
    assert at_edge(1.0) == 1.0
    assert 0.4 < at_edge(0.5) < 0.7
    assert at_edge(0.0) < 0.3
    with pytest.raises(ValueError, match="probability"):
        StreamDataset(info, info.records, crop=(32, 32), far_edge_prob=1.5)


def test_ogm_train_on_streams_with_bf16_channels_last_cosine_and_the_extra_terms(
        streams_root, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(_args(streams_root, out) + ["--precision", "bf16", "--channels-last",
                                            "--lr-schedule", "cosine",
                                            "--difference-weight", "0.5",
                                            "--dynamic-weight", "1"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 2 and math.isfinite(summary["best_val_loss"])
    rows = list(csv.DictReader((out / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2]
    assert [float(r["lr"]) for r in rows] == pytest.approx([1e-3, 5e-4])   # the cosine, half way
    for r in rows:
        assert all(math.isfinite(float(r[k]))
                   for k in ("loss", "ce", "l2", "msssim", "difference", "dynamic"))
    ck = load_checkpoint(out / "latest.pt")
    assert Formulation.from_dict(ck.metadata["formulation"]) == TINY_ROLLING
    cfg = json.loads((out / "train_config.json").read_text())
    assert cfg["precision"] == "bf16" and cfg["channels_last"] is True
    assert cfg["loader_features"] is None
    assert next(ck.model.parameters()).dtype == torch.float32


@pytest.mark.parametrize("extra, what", [
    (["--loader-features"], "loader_features"),
    (["--tau-i", "6"], "tau_i"),
])
def test_ogm_train_refuses_segment_only_options_on_streams(streams_root, tmp_path, capsys, extra,
                                                           what):
    assert main(_args(streams_root, tmp_path / "run") + extra) == 2
    err = capsys.readouterr().err
    assert "ogm-train: error" in err and what in err
    assert not (tmp_path / "run" / "latest.pt").exists()


def test_ogm_train_init_from_starts_from_another_runs_weights(streams_root, tmp_path, capsys):
    """A segment- or stream-trained checkpoint warm-starts a run (weights only): with a learning
    rate too small to move them, the new run's weights are the source's; another architecture is
    refused."""
    src = tmp_path / "src"
    assert main(_args(streams_root, src)) == 0
    source = load_checkpoint(src / "latest.pt")
    fresh = tmp_path / "fresh"
    warm = tmp_path / "warm"
    for out, extra in ((fresh, []), (warm, ["--init-from", str(src / "latest.pt")])):
        assert main(_args(streams_root, out, steps=1) + ["--lr", "1e-12", "--seed", "5"] + extra) == 0
    capsys.readouterr()
    a = source.model.state_dict()
    w = load_checkpoint(warm / "latest.pt")
    f = load_checkpoint(fresh / "latest.pt").model.state_dict()
    assert all(torch.allclose(w.model.state_dict()[k], a[k], atol=1e-8) for k in a)
    assert not all(torch.allclose(f[k], a[k], atol=1e-3) for k in a)
    assert w.metadata["init_from"] == {"checkpoint": str(src / "latest.pt"), "step": 2, "fresh": []}
    assert w.step == 1   # the step count, schedule and optimizer start afresh

    assert main(_args(streams_root, tmp_path / "other", steps=1)
                + ["--core-channels", "4", "--init-from", str(src / "latest.pt")]) == 2
    assert "--init-from" in capsys.readouterr().err
