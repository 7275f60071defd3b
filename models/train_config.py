"""The configuration of one ``ogm-train`` run: each option declared once, on its field.

``ogm-train``'s flags are made from these fields (:mod:`ogm_models.options`), a run file
(``--config``, TOML or JSON) holds the same keys, and the resolved configuration is what the
run folder's ``train_config.json`` and every checkpoint's ``train_config`` record.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from ogm_infer.config_dict import DictConfig, from_dict
from ogm_infer.errors import ConfigError

from .config import DOWNSAMPLE, ModelConfig
from .losses import LossConfig
from .options import check_choices, option
from .retired import without_retired

# Autocast dtypes of the training rollout; the loss and validation always run in float32.
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16}
LR_SCHEDULES = ("constant", "cosine")
# Removed options that recorded configurations may still carry, at their inert value.
RETIRED = {"teacher_forcing": 0.0, "teacher_forcing_steps": 0, "segment_data": None,
           "segment_val_data": None}


def crop_from_cli(values: list[int]) -> tuple[int, int] | None:
    """``--crop``: rows [cols], or 0 for full grids."""
    if values == [0]:
        return None
    if len(values) in (1, 2) and min(values) > 0:
        return (values[0], values[-1])
    raise ConfigError(f"--crop takes rows [cols] > 0 or 0, got {values}")


@dataclass(frozen=True)
class TrainConfig(DictConfig):
    """Everything a training run depends on; each field's help says what it sets."""

    data: str = option(help="dataset folder written by ogm-prepare (manifest.json): segments, or "
                            "streams for the rolling formulation", group="data")
    out: str = option(help="run folder for checkpoints and logs", group="runtime")
    model: ModelConfig = option(default_factory=ModelConfig,
                                help="the network (its grid comes from the dataset)")
    loss: LossConfig = option(default_factory=LossConfig, help="the training cost")
    steps: int = option(1000, help="optimizer steps", group="schedule")
    batch_size: int = option(4, help="samples per step, per process", group="schedule")
    lr: float = option(1e-3, help="Adam's learning rate", group="schedule")
    weight_decay: float = option(0.0, help="Adam's weight decay", group="schedule")
    grad_clip: float = option(1.0, help="max gradient norm, 0 = off", group="schedule")
    crop: tuple[int, int] | None = option(
        (64, 64), nargs="+", metavar="N", parse=crop_from_cli, group="data",
        help="training crop rows [cols] (multiples of 4); 0 = full grids")
    val_fraction: float = option(0.1, group="data",
                                 help="share of the dataset held out for validation (whole "
                                      "drives for streams); unused with val_data")
    val_data: str | None = option(None, group="data",
                                  help="separate validation dataset (other drives, other seed)")
    val_every: int = option(200, help="steps between validations (and checkpoints)",
                            group="runtime")
    log_every: int = option(10, help="steps between train_log.csv rows", group="runtime")
    seed: int = option(0, help="seed of the weights, crops and data order", group="schedule")
    threads: int | None = option(None, help="torch.set_num_threads (default: torch's own)",
                                 group="runtime")
    workers: int = option(0, help="DataLoader worker processes", group="data")
    detach_feedback: bool = option(False, help="cut the gradient at the fed-back grid",
                                   group="rollout")
    detach_compensation: bool = option(
        False, group="rollout",
        help="Diff models: the classifier's loss stops at the compensation, so the learner "
             "answers to its own terms alone")
    # Throughput (docs/TRAINING.md, "Throughput").
    precision: str = option("fp32", choices=tuple(PRECISIONS), group="runtime",
                            help="autocast dtype of the rollout (the loss is float32)")
    channels_last: bool = option(False, help="NHWC convolutions", group="runtime")
    compile: bool = option(False, help="torch.compile the step modules", group="runtime")
    loader_features: bool | None = option(
        None, group="data",
        help="observed grids' motion features computed by the data loader (default: on for "
             "segment datasets; a streams dataset computes them in the rollout, where each "
             "step's previous input is the shifted one, and refuses it)")
    lr_schedule: str = option("constant", choices=LR_SCHEDULES, group="schedule",
                              help="after the warm-up: constant, or a cosine decay to "
                                   "min_lr_fraction * lr at the last step")
    warmup_steps: int = option(0, help="linear learning-rate warm-up", group="schedule")
    min_lr_fraction: float = option(0.0, help="cosine floor as a fraction of lr",
                                    group="schedule")
    tbptt: int = option(10, help="streams: scans between truncations of backpropagation",
                        group="rollout")
    branch_every: int = option(5, help="streams: scans between prediction-phase branches",
                               group="rollout")
    drop_prob: float = option(0.03, help="streams: chance per scan that a run of 1-3 scans "
                                         "is dropped", group="data")
    far_edge_crop: float = option(
        0.0, metavar="P", group="data",
        help="streams: chance that a crop starts at row 0, the far edge, where the rolling "
             "frame's new cells enter with zero state (0: uniform crops)")
    patience: int | None = option(
        None, metavar="N", group="schedule",
        help="stop once N validations in a row have not lowered the best validation loss "
             "(None: run to steps); the stop writes latest.pt as the end does")
    max_minutes: float | None = option(
        None, metavar="MIN", group="runtime",
        help="stop at the first step after this many minutes of the loop's wall time, writing "
             "a resumable latest.pt (exit 0; go on with --resume, or resume_from a copy of it)")
    resume_from: str | None = option(
        None, metavar="CKPT", group="schedule",
        help="go on from this copy of a run's latest.pt (one kept outside the run folder, e.g. "
             "committed beside the recipe) exactly as --resume goes on from <out>/latest.pt; "
             "the run folder need not exist")
    init_from: str | None = option(
        None, metavar="CKPT", group="schedule",
        help="start from this checkpoint's weights (same architecture, or the paper's learner "
             "into a learner_skip one; not its optimizer, step or schedule); a resumed run "
             "loads its own latest.pt instead")

    def __post_init__(self) -> None:
        if self.crop is not None:
            object.__setattr__(self, "crop", (int(self.crop[0]), int(self.crop[1])))
            if min(self.crop) <= 0 or any(c % DOWNSAMPLE for c in self.crop):
                raise ConfigError(f"crop sides must be positive multiples of {DOWNSAMPLE}, got "
                                  f"{self.crop}")
        check_choices(self)
        for name in ("steps", "batch_size", "val_every", "log_every"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.lr > 0 or self.weight_decay < 0 or self.grad_clip < 0:
            raise ConfigError(f"need lr > 0, weight_decay >= 0, grad_clip >= 0 (0 = off); got "
                              f"{self.lr}, {self.weight_decay}, {self.grad_clip}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.patience is not None and self.patience < 1:
            raise ConfigError(f"patience must be at least 1 validation, got {self.patience}")
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise ConfigError(f"max_minutes must be positive, got {self.max_minutes}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if self.threads is not None and self.threads <= 0:
            raise ConfigError(f"threads must be positive, got {self.threads}")
        if not 0.0 <= self.far_edge_crop <= 1.0:
            raise ConfigError(f"far_edge_crop must be a probability, got {self.far_edge_crop}")
        if self.workers < 0:
            raise ConfigError(f"workers must be >= 0, got {self.workers}")
        if self.tbptt <= 0 or self.branch_every <= 0 or not 0.0 <= self.drop_prob < 1.0:
            raise ConfigError(f"need tbptt > 0, branch_every > 0, 0 <= drop_prob < 1; got "
                              f"{self.tbptt}, {self.branch_every}, {self.drop_prob}")
        if self.detach_compensation and not self.model.is_diff:
            raise ConfigError(f"detach_compensation: {self.model.name} has no compensation matrix")
        if self.warmup_steps < 0 or not 0.0 <= self.min_lr_fraction <= 1.0:
            raise ConfigError(f"need warmup_steps >= 0 and min_lr_fraction in [0, 1], got "
                              f"{self.warmup_steps}, {self.min_lr_fraction}")

    @classmethod
    def from_dict(cls, d: Any) -> TrainConfig:
        return from_dict(cls, without_retired(d, RETIRED, cls.__name__))

    def learning_rate(self, step: int) -> float:
        """The learning rate of optimizer step ``step`` (0-based)."""
        if self.warmup_steps and step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        if self.lr_schedule == "constant":
            return self.lr
        span = max(1, self.steps - self.warmup_steps)
        progress = min(1.0, (step - self.warmup_steps) / span)
        floor = self.min_lr_fraction
        return self.lr * (floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress)))
