"""A recipe's data plan with the drives' motion profile and the lidars and mounts they draw from:
the shipped recipes print the commands they printed before, a mixed split prints its options
into ``ogm-prepare synth`` and refuses names it does not know, and a tiny mixed split's own
commands build segments and streams whose manifests record each drive's setup, which ogm-train
then trains on."""

from __future__ import annotations

import json
import shutil
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest
from conftest import REPO

from ogm_datasets.prepare import build_parser as prepare_parser
from ogm_datasets.prepare import main as prepare_main
from ogm_datasets.segments import read_dataset_manifest
from ogm_datasets.sim.drive import MOTION_PROFILES, SimConfig
from ogm_datasets.sim.mount import SensorMix
from ogm_infer.errors import ConfigError
from ogm_models.recipe import DataPlan, Split, plan, read_recipe
from ogm_models.train import main as train_main

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _before(rows: int, resolution: float) -> list[str]:
    """The data commands the first edition's recipes printed before splits had motion and
    sensors."""
    grid = f"--rows {rows} --cols {rows} --resolution {resolution}"
    rolling = "--rolling recipes/rolling_age15.json"
    return [
        f"ogm-prepare synth --out ogm_data/sim_raw/train --drives 8 --frames 200 --seed 101 "
        f"--segments ogm_data/train{rows} --stride 5 {grid} --keep-drives",
        f"ogm-prepare streams --root ogm_data/sim_raw/train --out ogm_data/train_streams{rows} "
        f"--length 60 --stride 20 {grid} {rolling}",
        f"ogm-prepare synth --out ogm_data/sim_raw/val --drives 3 --frames 120 --seed 202 "
        f"--segments ogm_data/val{rows} --stride 40 {grid} --keep-drives",
        f"ogm-prepare streams --root ogm_data/sim_raw/val --out ogm_data/val_streams{rows} "
        f"--length 60 --stride 30 {grid} {rolling}"]


def test_the_first_editions_recipe_prints_the_data_commands_it_printed_before():
    recipe = read_recipe(REPO / "recipes" / "default")
    assert [" ".join(c) for c in recipe.data.commands(Path("recipes") / "default")] == \
        _before(256, 0.2)
    assert all((s.motion, s.sensors, s.heights, s.tilt_deg) == (("default",), (), None, 0.0)
               for s in recipe.data.splits)


def _split(**kw) -> Split:
    return Split.from_dict({"name": "mix", "seed": 1, "drives": 2, "frames": 60, "stride": 20,
                            **kw})


def test_a_mixed_split_prints_its_motion_and_sensors_into_ogm_prepare_synth():
    split = _split(motion="real-like", sensors=["vlp16", "os1-64"], heights=[1.0, 2.2],
                   tilt_deg=3)
    assert split.synth_options() == ["--motion", "real-like", "--sensors", "vlp16,os1-64",
                                     "--heights", "1:2.2", "--tilt-deg", "3"]
    assert _split(sensors=["vlp32c"], heights=[1.9, 1.9]).synth_options() == \
        ["--sensors", "vlp32c", "--heights", "1.9"]
    data = DataPlan(simulator_version=2, rows=64, cols=64, resolution=0.8, splits=(split,))
    synth = data.commands(Path("."))[0]
    assert synth[synth.index("--seed") + 2:synth.index("--segments")] == split.synth_options()
    args = prepare_parser().parse_args(synth[1:])
    assert (args.motion, args.sensors, args.heights, args.tilt_deg) == \
        ("real-like", "vlp16,os1-64", "1:2.2", 3.0)


@pytest.mark.parametrize("kw, named", [
    ({"motion": "wobbly"}, "'wobbly'"),
    ({"sensors": ["vlp16", "vlp64"]}, "'vlp64'"),
    ({"heights": [1.0, 2.2]}, "give sensors too"),
    ({"tilt_deg": 2}, "give sensors too"),
    ({"sensors": ["vlp16"], "heights": [0.5, 2.0]}, "height"),
    ({"sensors": ["vlp16"], "tilt_deg": 9}, "tilt_max_deg"),
])
def test_a_split_refuses_what_the_simulator_does_not_know(kw, named):
    with pytest.raises(ConfigError, match=named) as e:
        _split(**kw)
    assert "split mix" in str(e.value)


def test_any_motion_profile_the_simulator_has_is_accepted_and_several_make_a_mix():
    assert _split(motion="gentle-curves").synth_options() == ["--motion", "gentle-curves"]
    mixed = _split(motion="default,real-like,gentle-curves")
    assert mixed.motion == ("default", "real-like", "gentle-curves")
    assert mixed.synth_options() == ["--motion", "default,real-like,gentle-curves"]
    assert _split(motion=["real-like", "gentle-curves"]).synth_options() == \
        ["--motion", "real-like,gentle-curves"]
    with pytest.raises(ConfigError, match="'wobbly'"):
        _split(motion="default,wobbly")


def test_ogm_train_plan_names_the_bad_split_of_a_recipe(tmp_path, capsys):
    folder = tmp_path / "recipe"
    shutil.copytree(REPO / "recipes" / "edition2" / "realtime", folder)
    shutil.copy(REPO / "recipes" / "edition2" / "rolling.json", tmp_path)
    data = folder / "data.toml"
    text = data.read_text()
    val = text.index('name = "val"\n')
    data.write_text(text[:val] + text[val:].replace('motion = "default,', 'motion = "wobbly,', 1))
    assert train_main(["--plan", str(folder)]) == 2
    err = capsys.readouterr().err
    assert "data.toml" in err and "split val" in err and "'wobbly'" in err


def test_the_plan_prints_a_stage_that_resumes_from_a_kept_checkpoint(tmp_path):
    folder = tmp_path / "recipe"
    shutil.copytree(REPO / "recipes" / "edition2" / "realtime", folder)
    shutil.copy(REPO / "recipes" / "edition2" / "rolling.json", tmp_path)
    stage = folder / "02-stream.toml"
    stage.write_text(stage.read_text().replace(
        'init_from = "ogm_runs2/realtime/01-segment/best.pt"\n',
        'init_from = "ogm_runs2/realtime/01-segment/best.pt"\n'
        'resume_from = "recipes/edition2/checkpoints/realtime-02-stream-latest.pt"\n'))
    assert ("   starts from: ogm_runs2/realtime/01-segment/best.pt; resumes from "
            "recipes/edition2/checkpoints/realtime-02-stream-latest.pt\n") in plan(folder)


# Streams need 50 scans or more; seed 4 draws a VLP-16 for drive 1 and an OS1-64 for drive 2.
MIXED_PLAN = """
simulator_version = 2
root = "ogm_data"
rows = 64
cols = 64
resolution = 0.8
stream_length = 50

[[splits]]
name = "mix"
seed = 4
drives = 2
frames = 50
stride = 10
stream_stride = 50
motion = "real-like"
sensors = ["vlp16", "os1-64"]
heights = [1.0, 2.2]
tilt_deg = 3.0
"""


def test_a_mixed_splits_own_commands_build_data_that_records_each_drives_setup(tmp_path,
                                                                              monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    data = DataPlan.from_dict(tomllib.loads(MIXED_PLAN))
    for argv in data.commands(Path(".")):
        assert prepare_main(argv[1:]) == 0, argv
    split = data.splits[0]
    segments, streams = (read_dataset_manifest(Path(data.segments(split))),
                         read_dataset_manifest(Path(data.streams(split))))
    mix = SensorMix(("vlp16", "os1-64"), 1.0, 2.2, 3.0)
    made = replace(MOTION_PROFILES["real-like"](SimConfig(frames=50)), sensors=mix)
    assert segments["source"]["config"] == made.to_dict()
    assert streams["source"]["config"] == made.to_dict()
    drives = {"2001_01_01_drive_0001", "2001_01_01_drive_0002"}
    assert {s["drive"] for s in segments["segments"]} == drives
    assert {s["drive"] for s in streams["streams"]} == drives
    setups = segments["sensor_setups"]
    assert streams["sensor_setups"] == setups and set(setups) == drives
    assert sorted(s["lidar"]["name"] for s in setups.values()) == ["os1-64", "vlp16"]
    for s in setups.values():
        assert 1.0 <= s["sensor_height"] <= 2.2
        assert max(abs(s["extrinsic"]["roll_deg"]), abs(s["extrinsic"]["pitch_deg"])) <= 3.0

    # And a training step on those streams.
    assert train_main(["--data", data.streams(split), "--out", "run", "--kind", "diff2",
                       "--features", "diff", "--encoder-channels", "4", "8", "--core-channels",
                       "8", "--classifier-channels", "4", "--steps", "1", "--batch-size", "1",
                       "--crop", "32", "--val-fraction", "0.5", "--threads", "1",
                       "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["steps"] == 1
