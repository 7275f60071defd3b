"""Where a run starts: fresh weights, its own ``latest.pt`` (``--resume``: weights, optimizer,
step, best validation loss and the loop's position and generators, :mod:`ogm_models.train_state`),
a copy of such a checkpoint kept elsewhere (``resume_from``: the same, for a run whose folder is
not on this machine), or another run's weights (``init_from``: the weights only)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from ogm_infer.errors import ConfigError

from .checkpoint import Checkpoint, load_checkpoint
from .config import ModelConfig
from .nets import OGMNet, build_model, grows_skip, load_into_skip_learner
from .train_config import TrainConfig
from .train_state import TrainState


@dataclass
class Start:
    """The network and optimizer a run's loop begins with, at ``step`` with the best validation
    loss so far; ``init_from`` is what the checkpoint records of a warm start (checkpoint, step,
    the layers left fresh), None otherwise. A resumed run has ``resumed_from``, the checkpoint
    it goes on from, and ``state``, the loop's position there (None for a checkpoint written
    before positions were kept: its epoch then restarts)."""

    net: OGMNet
    optimizer: torch.optim.Optimizer
    step: int = 0
    best: float = math.inf
    best_step: int | None = None      # the step of the best validation loss so far
    init_from: dict[str, Any] | None = None
    resumed_from: Path | None = None
    state: TrainState | None = None


def _same_weights(a: ModelConfig, b: ModelConfig) -> bool:
    """Whether the two configurations have the same weights: the constant-velocity rules change
    what a step is fed, not the network."""
    return replace(a, fed_back_features=b.fed_back_features,
                   compensation_prior=b.compensation_prior) == b


def _resumed(cfg: TrainConfig, resume: bool, device: torch.device | str
             ) -> tuple[Path, Checkpoint] | None:
    """The checkpoint the run goes on from: ``resume_from`` when set, else with ``resume`` its
    own ``latest.pt`` when there is one. ConfigError when ``resume_from`` is behind the run
    folder's own ``latest.pt``: going on from it would train those steps again."""
    latest = Path(cfg.out) / "latest.pt"
    if cfg.resume_from is None:
        return (latest, load_checkpoint(latest, map_location=device)) \
            if resume and latest.is_file() else None
    source = Path(cfg.resume_from)
    ck = load_checkpoint(source, map_location=device)
    if latest.is_file() and latest.resolve() != source.resolve():
        own = load_checkpoint(latest).step
        if own > ck.step:
            raise ConfigError(f"resume_from {source} is at step {ck.step}, behind the run "
                              f"folder's {latest} at step {own}: resume that one (--resume "
                              f"without resume_from), or give the run another out")
    return source, ck


def _best_step(cfg: TrainConfig, metadata: dict[str, Any]) -> int | None:
    """The step of a resumed run's best validation loss: recorded in its checkpoints, or for
    one written before they recorded it, the step of the run folder's ``best.pt``."""
    if metadata.get("best_step") is not None:
        return int(metadata["best_step"])
    best = Path(cfg.out) / "best.pt"
    return load_checkpoint(best).step if best.is_file() else None


def restore(cfg: TrainConfig, resume: bool, device: torch.device | str = "cpu") -> Start:
    """The start of the run ``cfg`` (its model's grid already set from the dataset). With
    ``resume_from``, or ``resume`` and a ``<out>/latest.pt``, that run goes on; otherwise
    ``init_from``, when set, gives the weights; the optimizer is always Adam over the network's
    parameters."""
    net = build_model(cfg.model).to(device)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    resumed = _resumed(cfg, resume, device)
    if resumed is not None:
        source, ck = resumed
        if ck.config != cfg.model:
            raise ConfigError(f"{source} holds {ck.config}, this run is {cfg.model}")
        net.load_state_dict(ck.model.state_dict())
        if ck.optimizer_state is not None:
            optimizer.load_state_dict(ck.optimizer_state)
        stored_best = ck.metadata.get("best_val_loss")
        state = None if ck.train_state is None else TrainState.from_payload(ck.train_state)
        # A resumed warm start still records where its weights came from.
        return Start(net, optimizer, ck.step, math.inf if stored_best is None else float(stored_best),
                     _best_step(cfg, ck.metadata), ck.metadata.get("init_from"), source, state)
    if cfg.init_from is None:
        return Start(net, optimizer)
    ck = load_checkpoint(cfg.init_from, map_location=device)
    fresh: list[str] = []
    if grows_skip(ck.config, cfg.model):
        # A paper-learner model grows the skip: all it has is kept, the decoder's new layers
        # start fresh (docs/TRAINING.md, "A skip connection in the learner").
        fresh = load_into_skip_learner(net, ck.model)
    elif _same_weights(ck.config, cfg.model):
        net.load_state_dict(ck.model.state_dict())
    else:
        raise ConfigError(f"--init-from {cfg.init_from} holds {ck.config}, this run is {cfg.model}")
    return Start(net, optimizer, init_from={"checkpoint": str(cfg.init_from), "step": ck.step,
                                            "fresh": fresh})
