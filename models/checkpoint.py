"""Checkpoints that load without unpickling arbitrary objects.

A checkpoint is ``torch.save`` of a dict holding only tensors, numbers, strings, lists and dicts:
``format`` (version), ``state_dict``, ``config`` (the :class:`ModelConfig` as a JSON string),
``optimizer`` (its state dict, or None), ``step``, ``metadata`` (a JSON string: the dataset
manifest's ``grid_spec``, ``preprocess``, ``farneback``, the training configuration, best
validation loss, ...) and, in a run's ``latest.pt``, ``train_state`` (where the loop is, for an
exact resume: :mod:`ogm_models.train_state`; None elsewhere). :func:`load_checkpoint` uses
``torch.load(weights_only=True)`` only.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ogm_infer.errors import ConfigError, FormatError

from .config import ModelConfig
from .nets import OGMNet, build_model
from .retired import RetiredOptionError

FORMAT = 1


class CheckpointError(FormatError):
    """A checkpoint file is missing, unreadable or inconsistent (the message names the file)."""


@dataclass
class Checkpoint:
    model: OGMNet
    config: ModelConfig
    step: int
    metadata: dict[str, Any] = field(default_factory=dict)
    optimizer_state: dict[str, Any] | None = None
    train_state: dict[str, Any] | None = None


def save_checkpoint(path: str | Path, model: OGMNet, optimizer: torch.optim.Optimizer | None = None,
                    step: int = 0, metadata: dict[str, Any] | None = None,
                    train_state: dict[str, Any] | None = None) -> Path:
    """Write atomically (temp file + rename) so that an interrupted run never leaves a torn file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        meta = json.dumps(metadata or {})
    except TypeError as e:
        raise CheckpointError(f"checkpoint metadata for {path} must be JSON-serialisable: {e}") from e
    payload = {
        "format": FORMAT,
        "state_dict": model.state_dict(),
        "config": json.dumps(model.config.to_dict()),
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "step": int(step),
        "metadata": meta,
        "train_state": train_state,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Rebuild the model from its stored config and load its weights."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises several types for corrupt or foreign files
        raise CheckpointError(f"cannot read checkpoint {path}: {e}") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an ogm checkpoint of format {FORMAT}")
    try:
        config = ModelConfig.from_dict(json.loads(payload["config"]))
        metadata = json.loads(payload["metadata"])
    except RetiredOptionError as e:
        # A model trained with code that is gone: the configuration's fault, not the file's.
        raise RetiredOptionError(f"checkpoint {path}: {e}") from e
    except (KeyError, json.JSONDecodeError, ConfigError) as e:
        raise CheckpointError(f"bad config or metadata in checkpoint {path}: {e}") from e
    model = build_model(config)
    try:
        model.load_state_dict(payload["state_dict"])
    except (KeyError, RuntimeError) as e:
        raise CheckpointError(f"weights in {path} do not fit its config {config.name}: {e}") from e
    return Checkpoint(model=model, config=config, step=int(payload["step"]), metadata=metadata,
                      optimizer_state=payload["optimizer"], train_state=payload.get("train_state"))
