"""ogm-train's options: each declared once on its field, read from TOML or JSON run files with
flags on top, the removed ones gone (and recorded configurations that name them still
loading at their inert value), and errors reported as the caller's only when they are."""

from __future__ import annotations

import ast
import dataclasses
import json
import re
import typing

import pytest
import torch
from conftest import REPO

from ogm_infer.errors import ConfigError, OGMError
from ogm_models.checkpoint import load_checkpoint, save_checkpoint
from ogm_models.config import ModelConfig
from ogm_models.losses import LossConfig
from ogm_models.nets import build_model
from ogm_models.options import add_arguments, flag, option
from ogm_models.retired import RetiredOptionError
from ogm_models.train import _parser, config_from_args, main
from ogm_models.train_config import TrainConfig

DEAD = ("--fed-back-input", "--msssim-observed-only", "--teacher-forcing",
        "--teacher-forcing-steps")
CLI_ONLY = {"-h", "--help", "--config", "--plan", "--resume", "--no-progress"}
# The modules of the command line and the run files: where a hand-written list of options
# would be a second declaration.
CLI_MODULES = ("train.py", "options.py", "run_file.py", "recipe.py")


def leaves(cls: type, prefix: str = ""):
    """(dotted path, field, type) of every leaf field of ``cls``, nested ones included."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            yield from leaves(hints[f.name], prefix + f.name + ".")
        else:
            yield prefix + f.name, f, hints[f.name]


def field_flags() -> dict[str, str]:
    """Every flag a TrainConfig field has, by its dotted path."""
    return {path: flag(f.name) for path, f, _ in leaves(TrainConfig)
            if not f.metadata["ogm_option"].from_dataset}


def test_every_field_has_one_flag_and_nothing_else_has_one():
    parser = _parser()
    strings = [s for a in parser._actions for s in a.option_strings]
    flags = field_flags()
    negations = {"--no-" + flags[path][2:] for path, _, tp in leaves(TrainConfig)
                 if path in flags and tp in (bool, bool | None)}
    assert len(strings) == len(set(strings))
    assert set(strings) == set(flags.values()) | negations | CLI_ONLY
    assert len(flags) == len(set(flags.values()))
    help_text = parser.format_help()
    body = help_text[help_text.index("\noptions:"):]
    for path, f in flags.items():
        found = re.findall(rf"(?<![\w-]){re.escape(f)}(?![\w-])", body)
        assert len(found) == 1, (path, f, len(found))
    # The grid has no flag: the run takes it from its dataset.
    assert "--grid-rows" not in help_text and {"model.grid_rows", "model.grid_cols"} & set(flags) == set()


def test_the_removed_options_are_gone(capsys):
    help_text = _parser().format_help()
    for dead in DEAD:
        assert dead not in help_text
        with pytest.raises(SystemExit):
            _parser().parse_args(["--data", "d", "--out", "o", dead, "1"])
    capsys.readouterr()
    for name in ("fed_back_input", "msssim_observed_only", "teacher_forcing"):
        assert name not in {p.split(".")[-1] for p, _, _ in leaves(TrainConfig)}


def test_no_option_is_written_in_a_hand_written_list():
    """No add_argument names a configuration field's flag, and no literal list, tuple, set or
    dict in the command-line modules holds two or more field names: the parser and the key
    handling come from the fields alone."""
    flags = set(field_flags().values())
    names = {p.split(".")[-1] for p in field_flags()} | set(field_flags())
    for module in CLI_MODULES:
        tree = ast.parse((REPO / "models" / module).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "add_argument":
                given = {a.value for a in node.args if isinstance(a, ast.Constant)}
                assert not given & flags, (module, node.lineno, given & flags)
            if isinstance(node, (ast.Tuple, ast.List, ast.Set, ast.Dict)):
                strings = {n.value for n in ast.walk(node)
                           if isinstance(n, ast.Constant) and isinstance(n.value, str)}
                assert len(strings & names) < 2, (module, node.lineno, strings & names)


def test_a_field_without_a_declaration_is_refused():
    import argparse

    @dataclasses.dataclass(frozen=True)
    class Partly:
        a: int = option(1, help="declared")
        b: int = 2

    with pytest.raises(TypeError, match="Partly.b"):
        add_arguments(argparse.ArgumentParser(), Partly)


def test_a_toml_run_file_with_flags_on_top(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text("""
data = "ds"
out = "run"
steps = 50
crop = [32, 32]
channels_last = true
[model]
kind = "ed_di"
features = "farneback"
core_channels = 8
[loss]
l2_weight = 10.0
[stage]
keep = "best.pt"
rule = "the lowest validation loss"
""")
    cfg = config_from_args(_parser().parse_args(["--config", str(path)]))
    assert (cfg.data, cfg.steps, cfg.crop, cfg.channels_last) == ("ds", 50, (32, 32), True)
    assert (cfg.model.kind, cfg.model.core_channels, cfg.loss.l2_weight) == ("ed_di", 8, 10.0)
    over = config_from_args(_parser().parse_args(
        ["--config", str(path), "--steps", "7", "--crop", "0", "--no-channels-last",
         "--features", "diff", "--l2-weight", "1", "--msssim-scales", "2"]))
    assert (over.steps, over.crop, over.channels_last) == (7, None, False)
    assert (over.model.kind, over.model.features, over.model.core_channels) == ("ed_di", "diff", 8)
    assert (over.loss.l2_weight, over.loss.msssim_scales) == (1.0, 2)
    path.write_text(path.read_text().replace('rule = "', 'rul = "'))
    with pytest.raises(ConfigError, match="rul"):
        config_from_args(_parser().parse_args(["--config", str(path)]))
    path.write_text("steps = ")
    with pytest.raises(ConfigError, match="TOML"):
        config_from_args(_parser().parse_args(["--config", str(path)]))


def test_a_json_run_file_still_reads(tmp_path):
    base = TrainConfig(data="d", out="o", model=ModelConfig(kind="ed", features="none"),
                       steps=5, crop=None)
    path = tmp_path / "train_config.json"
    path.write_text(json.dumps(base.to_dict()))
    assert config_from_args(_parser().parse_args(["--config", str(path)])) == base
    with pytest.raises(ConfigError, match="--data"):
        config_from_args(_parser().parse_args(["--out", "o"]))
    with pytest.raises(ConfigError, match="crop"):
        config_from_args(_parser().parse_args(["--data", "d", "--out", "o", "--crop", "1", "2", "3"]))


@pytest.mark.parametrize("cls, where, key, inert, live", [
    (ModelConfig, "model", "fed_back_input", "probability", "compensated"),
    (LossConfig, "loss", "msssim_observed_only", False, True),
    (TrainConfig, None, "teacher_forcing", 0.0, 0.5),
    (TrainConfig, None, "teacher_forcing_steps", 0, 40),
    (TrainConfig, None, "segment_data", None, "ogm_data2/train128"),
    (TrainConfig, None, "segment_val_data", None, "ogm_data2/val128"),
])
def test_a_removed_key_loads_at_its_inert_value_and_is_refused_at_any_other(cls, where, key,
                                                                            inert, live):
    record = TrainConfig(data="d", out="o").to_dict()
    (record if where is None else record[where])[key] = inert
    assert TrainConfig.from_dict(record) == TrainConfig(data="d", out="o")
    (record if where is None else record[where])[key] = live
    with pytest.raises(RetiredOptionError, match=key) as e:
        TrainConfig.from_dict(record)
    assert isinstance(e.value, ConfigError)
    own = record if where is None else record[where]
    with pytest.raises(ConfigError, match=key):
        cls.from_dict(own)


def test_the_first_editions_checkpoint_carries_a_removed_key_and_still_loads():
    path = REPO / "ogm_infer" / "shipped_models" / "default" / "checkpoint.pt"
    payload = torch.load(path, weights_only=True)
    assert json.loads(payload["config"])["fed_back_input"] == "probability"
    recorded = json.loads(payload["metadata"])["train_config"]
    assert recorded["teacher_forcing"] == 0.0 and recorded["loss"]["msssim_observed_only"] is False
    ck = load_checkpoint(path)
    assert ck.config.compensation_prior == "constant_velocity"
    assert TrainConfig.from_dict(recorded).model == ck.config


def test_a_checkpoint_that_used_a_removed_option_is_refused_naming_it(tmp_path):
    net = build_model(ModelConfig(kind="diff2", features="diff", grid_rows=16, grid_cols=16,
                                  encoder_channels=(4, 8), core_channels=8,
                                  classifier_channels=4))
    path = save_checkpoint(tmp_path / "probe.pt", net)
    payload = torch.load(path, weights_only=True)
    payload["config"] = json.dumps({**json.loads(payload["config"]), "fed_back_input": "advected"})
    torch.save(payload, path)
    with pytest.raises(ConfigError, match="fed_back_input") as e:
        load_checkpoint(path)
    assert str(path) in str(e.value)


# --- errors ---------------------------------------------------------------------------------------

def test_ogm_train_reports_the_callers_errors_in_one_line(tmp_path, capsys):
    assert main(["--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ogm-train: error: ") and err.count("\n") == 1 and "manifest" in err
    assert main(["--config", str(tmp_path / "none.toml")]) == 2
    assert "cannot read run file" in capsys.readouterr().err


@pytest.mark.parametrize("tool, target, argv", [
    ("train", "train", ["--data", "d", "--out", "o"]),
    ("evaluate", "evaluate", ["--data", "d", "--out", "o", "--baselines"]),
    ("calibrate", "calibrate", ["ck.pt", "--data", "d", "--out", "cal.pt"]),
    ("table", "train", ["--data", "d", "--out", "OUT", "--only", "ed_none"]),
])
def test_a_bug_keeps_its_traceback_and_only_an_ogm_error_is_exit_code_2(tool, target, argv,
                                                                       monkeypatch, tmp_path,
                                                                       capsys):
    import importlib
    module = importlib.import_module(f"ogm_models.{tool}")
    argv = [str(tmp_path / "table") if a == "OUT" else a for a in argv]

    def bug(*args, **kwargs):
        raise ValueError("an internal bug")

    def bad_input(*args, **kwargs):
        raise OGMError("the caller's mistake")

    monkeypatch.setattr(module, target, bug)
    with pytest.raises(ValueError, match="an internal bug"):
        module.main(argv)
    monkeypatch.setattr(module, target, bad_input)
    assert module.main(argv) == 2
    assert capsys.readouterr().err.strip().endswith("error: the caller's mistake")
