"""What a resumable checkpoint holds besides the weights and the optimizer: where the loop is.

The loop's position is the epoch and the batches of it already trained on; with the run's seed
that is the whole data order and every sample's crop and dropped scans
(:mod:`ogm_models.train_order`). The learning rate is a function of the step
(:meth:`TrainConfig.learning_rate`), which the checkpoint holds. Nothing in a step draws from
torch's global generator today; its state (each process's, and each CUDA device's) is kept
anyway, so that a random op added to a model or a loss resumes where it was. Numpy's and
Python's global generators are not used by training.

A position only means something for the data order it was taken in: as many training samples,
in batches of the same size, over as many processes, from the same seed (:class:`DataOrder`).
A resume under another order is refused, not silently inexact.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from ogm_infer.errors import ConfigError

from .distributed import DistInfo


@dataclass(frozen=True)
class DataOrder:
    """What a position counts in: the training samples, the batch size per process, the
    processes and the seed of the order."""

    samples: int
    batch_size: int
    world: int
    seed: int


@dataclass(frozen=True)
class TrainState:
    """The loop after its last step: ``batch`` batches of ``epoch`` trained on (the next is
    batch ``batch`` of it), in ``order``; ``rng`` / ``cuda_rng``: torch's global generator
    states, one per process (CUDA: None on CPU)."""

    epoch: int
    batch: int
    order: DataOrder
    rng: tuple[torch.Tensor, ...]
    cuda_rng: tuple[torch.Tensor, ...] | None = None

    def to_payload(self) -> dict[str, Any]:
        """The checkpoint's ``train_state`` entry: numbers, tensors and lists only, so that it
        loads with ``torch.load(weights_only=True)``."""
        return {"epoch": self.epoch, "batch": self.batch, **asdict(self.order),
                "rng": list(self.rng),
                "cuda_rng": None if self.cuda_rng is None else list(self.cuda_rng)}

    @classmethod
    def from_payload(cls, d: dict[str, Any]) -> TrainState:
        order = DataOrder(int(d["samples"]), int(d["batch_size"]), int(d["world"]), int(d["seed"]))
        cuda = d.get("cuda_rng")
        # Generator states are CPU byte tensors whatever device the checkpoint was mapped to.
        return cls(int(d["epoch"]), int(d["batch"]), order, tuple(t.cpu() for t in d["rng"]),
                   None if cuda is None else tuple(t.cpu() for t in cuda))

    def check(self, order: DataOrder, source: str | Path) -> None:
        """ConfigError unless this run draws its data in the order the position was taken in."""
        if order != self.order:
            raise ConfigError(
                f"{source} was taken in another data order ({_words(self.order)}) than this "
                f"run's ({_words(order)}), so its position cannot be resumed exactly: give the "
                f"same data, batch_size, seed and processes, or start a new run from its weights "
                f"(init_from)")

    def restore_rng(self, dist_info: DistInfo) -> None:
        """Set this process's torch generators to the states it had."""
        torch.set_rng_state(self.rng[dist_info.rank])
        if self.cuda_rng is not None and dist_info.device.type == "cuda":
            torch.cuda.set_rng_state(self.cuda_rng[dist_info.rank], dist_info.device)


def _words(order: DataOrder) -> str:
    return (f"{order.samples} training samples, batches of {order.batch_size}, "
            f"{order.world} process(es), seed {order.seed}")


def capture(epoch: int, batch: int, order: DataOrder, dist_info: DistInfo) -> TrainState:
    """The state of the loop now: every process's generators (under DDP gathered from all of
    them, so every process must call this at the same step)."""
    rng = torch.get_rng_state()
    cuda = torch.cuda.get_rng_state(dist_info.device) if dist_info.device.type == "cuda" else None
    if dist_info.world > 1:
        gathered: list[Any] = [None] * dist_info.world
        dist.all_gather_object(gathered, (rng, cuda))
        rngs = tuple(r for r, _ in gathered)
        cudas = None if cuda is None else tuple(c for _, c in gathered)
    else:
        rngs, cudas = (rng,), None if cuda is None else (cuda,)
    return TrainState(epoch, batch, order, rngs, cudas)
