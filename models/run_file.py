"""A run file (``ogm-train --config FILE``): a whole run's :class:`TrainConfig` as TOML, or as
JSON (a run folder's ``train_config.json``), optionally with a ``[stage]`` table when the file
is a recipe's stage (:mod:`ogm_models.recipe`). Paths in it are as on the command line,
relative to the working folder. TOML has no null: a key left out takes its default."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from ogm_infer.errors import ConfigError

STAGE_TABLE = "stage"


def read_run_file(path: str | Path) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The configuration's keys and the ``[stage]`` table (None without one)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"cannot read run file {path}: {e}") from e
    try:
        d = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path} is not valid {'TOML' if path.suffix == '.toml' else 'JSON'}: "
                          f"{e}") from e
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: expected a table of settings, got {type(d).__name__}")
    stage = d.pop(STAGE_TABLE, None)
    if stage is not None and not isinstance(stage, dict):
        raise ConfigError(f"{path}: [{STAGE_TABLE}] must be a table")
    return d, stage
