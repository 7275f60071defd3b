"""A simulated drive's synth.json: one reader for every caller, a typed error for a bad one."""

from __future__ import annotations

import pytest

from ogm_datasets.prepare_args import CommandLineError, drives_source
from ogm_datasets.sim.record import (SYNTH_RECORD, SynthRecordError, made_with, read_synth_record,
                                       synthetic_source, write_synth_record)


def test_a_drive_is_current_only_for_its_version_seed_and_config(tmp_path):
    cfg = {"frames": 40}
    assert read_synth_record(tmp_path) is None and not made_with(tmp_path, 2, 7, cfg)
    write_synth_record(tmp_path, 2, 7, 1, cfg)
    assert made_with(tmp_path, 2, 7, cfg)
    assert not made_with(tmp_path, 3, 7, cfg) and not made_with(tmp_path, 2, 8, cfg)
    assert not made_with(tmp_path, 2, 7, {"frames": 41})
    src = synthetic_source(tmp_path, read_synth_record(tmp_path))
    assert src == {"kind": "synthetic", "root": str(tmp_path), "generator": "ogm_infer.data.sim",
                   "simulator_version": 2, "seed": 7, "config": cfg}
    (tmp_path / SYNTH_RECORD).write_text("{not json")
    with pytest.raises(SynthRecordError, match="not valid JSON"):
        read_synth_record(tmp_path)
    assert not made_with(tmp_path, 2, 7, cfg)   # simulated again, not trusted


def test_a_dataset_source_refuses_drives_of_two_simulator_runs(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    write_synth_record(a, 2, 7, 1, {"frames": 40})
    write_synth_record(b, 2, 7, 2, {"frames": 40})
    assert drives_source(tmp_path, [a, b])["seed"] == 7     # drive numbers may differ
    write_synth_record(b, 2, 8, 2, {"frames": 40})
    with pytest.raises(CommandLineError, match="several simulator versions, seeds"):
        drives_source(tmp_path, [a, b])
    (b / SYNTH_RECORD).write_text("[")
    with pytest.raises(CommandLineError, match="not valid JSON"):
        drives_source(tmp_path, [a, b])
