"""The shipped models' recipes against what their checkpoints recorded.

``default`` ships from its first-edition recipe, recipes/default/; ``realtime`` from the second
edition's, recipes/edition2/realtime/. Which record each stage file is checked against:

* the last stage of each shipped recipe: the ``train_config`` recorded in the shipped
  checkpoint, ogm_infer/shipped_models/<model>/checkpoint.pt;
* default's 02-stream and 03-prior: the ``train_config`` recorded in the checkpoints shipped at
  the commits that shipped those stages (tests/fixtures/recipes/recorded_train_configs.json
  holds them, read out of the git history; a test checks them against it where the history is
  there);
* default's 01-segment: its checkpoints were never shipped and are gone, so the model card's
  command (tests/fixtures/recipes/model_card_commands.json, the card's text before it pointed
  here).

Locations differ by design (the first edition's runs wrote to /work/ogm_runs/..., its recipe to
ogm_runs/...): datasets are compared by folder name, and each stage's start by the step its
source held. How a run was carried out (its block length, the checkpoint a block resumed from)
is not what it trained, so it is not compared either.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from conftest import REPO

from ogm_datasets.prepare import build_parser as prepare_parser
from ogm_datasets.segments import SEGMENT_LENGTH
from ogm_infer.errors import ConfigError
from ogm_infer.formulation import RollingConfig
from ogm_models.checkpoint import load_checkpoint
from ogm_models.recipe import Ship, plan, read_recipe
from ogm_models.train import _parser, config_from_args, main
from ogm_models.train_config import TrainConfig

RECIPES = {"default": REPO / "recipes" / "default",
           "realtime": REPO / "recipes" / "edition2" / "realtime"}
FIXTURES = REPO / "tests" / "fixtures" / "recipes"
RECORDED = json.loads((FIXTURES / "recorded_train_configs.json").read_text())
CARDS = json.loads((FIXTURES / "model_card_commands.json").read_text())

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def resolved(path: Path, *flags: str) -> TrainConfig:
    """A stage file as ``ogm-train --config FILE [flags]`` resolves it."""
    return config_from_args(_parser().parse_args(["--config", str(path), *flags]))


def assert_same_run(stage: TrainConfig, recorded: TrainConfig) -> None:
    """Equal in everything but where the files are: the datasets by folder name, the run folder
    and the start checkpoint not at all (the callers check the start by its step)."""
    assert Path(stage.data).name == Path(recorded.data).name
    assert Path(stage.val_data).name == Path(recorded.val_data).name
    where = {"data": "", "val_data": "", "out": "", "init_from": None, "max_minutes": None,
             "resume_from": None}
    assert replace(stage, **where) == replace(recorded, **where)


def shipped(model: str):
    return load_checkpoint(REPO / "ogm_infer" / "shipped_models" / model / "checkpoint.pt")


@pytest.mark.parametrize("model", sorted(RECIPES))
def test_the_last_stage_is_the_shipped_checkpoints_recorded_run(model):
    recipe = read_recipe(RECIPES[model])
    last, before = recipe.stages[-1], recipe.stages[-2]
    ck = shipped(model)
    assert_same_run(resolved(last.path), TrainConfig.from_dict(ck.metadata["train_config"]))
    assert ck.step == last.stage.selected_step
    # It started from the weights the stage before it handed on.
    assert last.config.init_from == before.kept
    assert ck.metadata["init_from"]["step"] == before.stage.selected_step
    # The data plan makes the datasets it trained on, of the size it saw.
    data = recipe.data
    train, val = (next(s for s in data.splits if s.name == n) for n in ("train", "val"))
    streams = (lambda s: s.drives * ((s.frames - data.stream_length) // s.stream_stride + 1))
    assert (ck.metadata["train_segments"], ck.metadata["val_segments"]) == (streams(train),
                                                                            streams(val))
    rolling = json.loads((recipe.folder / data.rolling).read_text())
    assert RollingConfig.from_dict(rolling) == RollingConfig.from_dict(
        ck.metadata["formulation"]["rolling"])
    assert ck.metadata["grid_spec"]["rows"] == data.rows and \
        ck.metadata["grid_spec"]["resolution"] == data.resolution
    # The ship step calibrated on the validation segments its calibration names.
    assert ck.metadata["calibration"]["source"].split()[0].endswith("/" + Path(
        recipe.ship.calibrate_on).name)
    assert recipe.ship.export_to == f"ogm_infer/shipped_models/{model}"


@pytest.mark.parametrize("stage", sorted(RECORDED))
def test_the_middle_stages_are_the_runs_their_shipped_checkpoints_recorded(stage):
    rec = RECORDED[stage]
    model, name = stage.split("/")
    recipe = read_recipe(RECIPES[model])
    index = [s.path.name for s in recipe.stages].index(name)
    here = recipe.stages[index]
    assert_same_run(resolved(here.path), TrainConfig.from_dict(rec["train_config"]))
    assert rec["step"] == here.stage.selected_step
    assert rec["init_from_step"] == recipe.stages[index - 1].stage.selected_step


@pytest.mark.parametrize("stage", sorted(CARDS))
def test_the_first_stages_are_the_model_cards_commands(stage):
    card = CARDS[stage]
    model, name = stage.split("/")
    here = read_recipe(RECIPES[model]).stages[0]
    assert here.path.name == name and here.config.init_from is None
    from_card = config_from_args(_parser().parse_args(card["argv"] + card["continued_with"]))
    rows, cols = card["grid"]   # the run takes the grid from its dataset
    from_card = replace(from_card, model=replace(from_card.model, grid_rows=rows, grid_cols=cols))
    assert_same_run(resolved(here.path), from_card)
    assert here.stage.selected_step == card["selected_step"]


def _git_blob(commit: str, path: str) -> bytes | None:
    proc = subprocess.run(["git", "-C", str(REPO), "show", f"{commit}:{path}"],
                          capture_output=True)
    return proc.stdout if proc.returncode == 0 else None


def test_the_fixtures_are_what_the_git_history_holds():
    """The recorded configurations and the cards' commands, read again from the commits they
    came from (a checkout without that history, a shallow clone, skips this check only)."""
    if _git_blob("b54d9e7", "docs/models/default.md") is None:
        pytest.skip("this checkout has no git history to read the records from")
    for stage, rec in RECORDED.items():
        payload = torch.load(io.BytesIO(_git_blob(rec["commit"], rec["path"])), weights_only=True)
        meta = json.loads(payload["metadata"])
        assert meta["train_config"] == rec["train_config"], stage
        assert (payload["step"], meta["init_from"]["step"]) == (rec["step"], rec["init_from_step"])
    for stage, card in CARDS.items():
        text = _git_blob("b54d9e7", f"docs/models/{stage.split('/')[0]}.md").decode()
        flat = " ".join(text.replace("\\\n", " ").split())
        assert "ogm-train " + " ".join(card["argv"]) in flat, stage
        assert " ".join(card["continued_with"]) in flat, stage


def test_every_stage_of_the_first_edition_trains_on_its_data_plan_and_hands_on_to_the_next():
    model = "default"
    recipe = read_recipe(RECIPES[model])
    made = recipe.data.datasets()
    for s in recipe.stages:
        assert {s.config.data, s.config.val_data} <= made, s.name
        assert s.config.out == f"ogm_runs/{model}/{s.name}"
    assert recipe.ship.checkpoint == recipe.stages[-1].kept
    # The printed data preparation is what ogm-prepare takes.
    for argv in recipe.data.commands(recipe.folder):
        assert argv[0] == "ogm-prepare"
        prepare_parser().parse_args(argv[1:])
    # Segments: 20-frame windows every `stride` frames; the cards' counts.
    train = next(s for s in recipe.data.splits if s.name == "train")
    assert train.drives * ((train.frames - SEGMENT_LENGTH) // train.stride + 1) == 296


def test_the_plan_prints_data_then_each_stage_with_its_start_and_rule(capsys):
    text = plan(REPO / "recipes" / "default")
    assert main(["--plan", str(REPO / "recipes" / "default")]) == 0
    assert capsys.readouterr().out == text
    at = [text.index(m) for m in ("ogm-prepare synth", "ogm-prepare streams",
                                  "01-segment.toml", "02-stream.toml", "03-prior.toml",
                                  "04-features.toml", "ogm-calibrate", "ogm-export")]
    assert at == sorted(at)
    stages = re.findall(r"stage (\S+): .*\n.*\n   starts from: (\S+( \S+)?)\n   hands on: (\S+)",
                        text)
    assert [(s[0], s[1], s[3]) for s in stages] == [
        ("01-segment", "fresh weights", "ogm_runs/default/01-segment/best.pt"),
        ("02-stream", "ogm_runs/default/01-segment/best.pt", "ogm_runs/default/02-stream/best.pt"),
        ("03-prior", "ogm_runs/default/02-stream/best.pt", "ogm_runs/default/03-prior/best.pt"),
        ("04-features", "ogm_runs/default/03-prior/best.pt",
         "ogm_runs/default/04-features/best.pt")]
    assert text.count("   selection: ") == 4


def test_a_broken_chain_or_a_stray_file_is_refused(tmp_path, capsys):
    from ogm_infer.errors import ConfigError
    folder = tmp_path / "recipe"
    shutil.copytree(REPO / "recipes" / "default", folder)
    (tmp_path / "rolling_age15.json").write_text((REPO / "recipes" / "rolling_age15.json").read_text())
    read_recipe(folder)
    stage = folder / "03-prior.toml"
    stage.write_text(stage.read_text().replace('init_from = "ogm_runs/default/02-stream/best.pt"',
                                               'init_from = "elsewhere.pt"'))
    with pytest.raises(ConfigError, match="02-stream hands on"):
        read_recipe(folder)
    assert main(["--plan", str(folder)]) == 2
    assert "02-stream hands on" in capsys.readouterr().err
    (folder / "03-prior.toml").unlink()
    (folder / "notes.toml").write_text("")
    with pytest.raises(ConfigError, match="notes.toml"):
        read_recipe(folder)


def test_ogm_train_runs_a_recipe_stage_file(tmp_path, capsys):
    """realtime's segment stage on a tiny dataset: the file's settings, with only the data, the
    run folder, the widths and the length overridden by flags."""
    from test_train import write_box_dataset

    root = write_box_dataset(tmp_path / "ds", {"a": 3, "v": 1})
    stage = RECIPES["realtime"] / "01-segment.toml"
    flags = ["--data", str(root), "--val-data", str(root), "--out", str(tmp_path / "run"),
             "--tau-i", "4", "--crop", "16", "--encoder-channels", "4", "8", "--core-channels", "8",
             "--classifier-channels", "4", "--steps", "2", "--workers", "0", "--no-progress"]
    assert main(["--config", str(stage), *flags]) == 0
    capsys.readouterr()
    written = TrainConfig.from_dict(json.loads((tmp_path / "run" / "train_config.json").read_text()))
    expected = resolved(stage, *flags)
    expected = replace(expected, model=replace(expected.model, grid_rows=32, grid_cols=32))
    assert written == expected
    assert written.model.learner_skip and written.loss.l2_weight == 10.0 and written.lr == 0.002
    assert load_checkpoint(tmp_path / "run" / "latest.pt").metadata["train_config"] == \
        written.to_dict()


@pytest.mark.parametrize("model", sorted(RECIPES))
def test_the_shipped_export_re_anchors_as_its_ship_file_says(model):
    """ship.toml's reanchor_deg, max_age and reanchor_lag are the re-anchor rule the shipped
    export's runtime uses; the export's provenance keeps the one its checkpoint was trained
    with."""
    ship = read_recipe(RECIPES[model]).ship
    manifest = json.loads((REPO / "ogm_infer" / "shipped_models" / model / "manifest.json")
                          .read_text())
    trained = load_checkpoint(REPO / "ogm_infer" / "shipped_models" / model / "checkpoint.pt")
    trained_rule = trained.metadata["formulation"]["rolling"]
    runtime = manifest["metadata"]["formulation"]["rolling"]
    changed = False
    for field in ("reanchor_deg", "max_age", "reanchor_lag"):
        given = getattr(ship, field)
        assert runtime.get(field) == (trained_rule.get(field) if given is None else given)
        changed |= given is not None
    if changed:
        assert manifest["provenance"]["formulation_trained"]["rolling"] == trained_rule


@pytest.mark.parametrize("model", ("default", "realtime", "ed-base"))
def test_the_second_editions_plan_reads_and_its_data_commands_parse(model):
    """recipes/edition2: every stage file is a valid run, each starts from the one before, the
    data commands are ones ogm-prepare takes, and the training drives mix every lidar preset
    and the three motion profiles, planned with the runtime's re-anchor rule."""
    folder = REPO / "recipes" / "edition2" / model
    recipe = read_recipe(folder)
    parser = prepare_parser()
    for command in recipe.data.commands(folder):
        assert command[0] == "ogm-prepare"
        parser.parse_args(command[1:])
    train = next(s for s in recipe.data.splits if s.name == "train")
    assert set(train.motion) == {"default", "real-like", "gentle-curves"}
    assert len(train.sensors) == 6 and train.heights == (1.0, 2.2)
    rolling = RollingConfig.from_dict(json.loads((folder / recipe.data.rolling).read_text()))
    assert rolling.reanchor_deg == 1.0 and rolling.max_age == 15
    # The new frame answers 4 scans after its trigger: its init-phase fits in the idle time.
    assert rolling.reanchor_lag == 4
    assert recipe.ship.reanchor_deg is None   # trained with the runtime's threshold
    # Every stage says where it stands: trained, in training (and where it goes on from), or
    # planned.
    for stage in recipe.stages:
        assert any(word in stage.stage.rule for word in ("Trained 20", "In training", "Planned")), stage.name
    assert plan(folder)


def test_a_ship_with_a_streaming_offset_fits_it_through_the_export_and_exports_again():
    ship = read_recipe(REPO / "recipes" / "edition2" / "realtime").ship
    calibrate, export, fit, again = ship.commands()
    assert fit[:3] == ["ogm-calibrate", "streaming", ship.export_to]
    assert fit[fit.index("--out") + 1] == ship.streaming_offset
    assert [fit[i + 1] for i, a in enumerate(fit) if a == "--sim-root"] == \
        list(ship.streaming_offset_on)
    assert again == [*export, "--streaming-offset", ship.streaming_offset]
    with pytest.raises(ConfigError, match="go together"):
        Ship(checkpoint="a", calibrate_on="b", calibrated="c", export_to="d",
             streaming_offset_on=("e",))
