"""``ogm-train``: train one of the twelve networks on a prepared dataset.

    ogm-train --data /work/data/kitti_segments --out /work/runs/diff2_ext2 \\
        --kind diff2 --features diff --steps 2000 --crop 64 64 --threads 2
    ogm-train --config recipes/default/04-features.toml [flags that override it]
    ogm-train --plan recipes/default

``--config`` takes a whole run as TOML (a recipe's stage file, ``ogm_models.recipe``) or JSON (a
run folder's ``train_config.json``); flags given beside it override its values. Every flag is
a :class:`TrainConfig` field, declared once there (``ogm_models.options``). ``--plan`` prints a
recipe in order: its data preparation, its stages with the checkpoint each starts from and its
selection rule, its calibration and export.

Training runs on random crops, validation on full grids of the validation split
(``ogm_models.dataset``); ``<out>/latest.pt`` is written at every validation and at the end,
``<out>/best.pt`` whenever the validation loss improves, ``<out>/train_log.csv`` gets one row per
logged step, ``<out>/train_config.json`` the resolved configuration, which every checkpoint
records too. ``--resume`` continues from ``<out>/latest.pt`` exactly: weights, optimizer, step,
best validation loss, and the loop's position in the data order with the generators
(``ogm_models.train_state``), so that the run ends as it would have without the stop, bit for
bit on one thread. ``--resume-from FILE`` does the same from a copy of a ``latest.pt`` kept
elsewhere (the run folder need not exist). ``--max-minutes M`` stops the run at the first
step after ``M`` minutes of its loop, with a resumable ``latest.pt``, and exits 0 saying where
it stopped. The model's grid size is taken from the dataset's ``grid_spec``.

A streams dataset (``ogm-prepare streams``) trains the ``rolling`` formulation
(``ogm_infer.formulation``): each sample is a whole stream of at least 50 scans run from zero
state as the runtime's streaming mode runs it (``ogm_models.streaming``), with truncated
backpropagation every ``tbptt`` scans, a prediction-phase branch every ``branch_every`` scans
and dropped scans (``drop_prob``); the loss is the paper's cost over every step's one-period
prediction and every branch's ``tau_p`` frames. The checkpoint records the formulation, so the
export runs in streaming mode by default. ``precision`` (autocast of the rollout; each chunk's
loss and backward in float32), ``channels_last``, ``compile``, the learning-rate schedule and
the loss options apply to streams as to segments; ``loader_features`` belongs to the segment
rollout and raises ConfigError with a streams dataset, as do DDP and a model tau_i/tau_p other
than the streams'.

Distributed: under ``torchrun`` (``WORLD_SIZE > 1``) each process trains on its shard of the
epoch's order (``ogm_models.train_order``) with DistributedDataParallel (gloo on CPU, nccl on
CUDA); the batch size is per process, rank 0 writes the log and checkpoints (with every
process's generator states), validation losses are averaged over all ranks. A resume needs
as many processes as the run had.

A run is three parts, each usable alone: its data (:func:`ogm_models.train_data.prepare_data`),
where it starts (:func:`ogm_models.train_restore.restore`) and the loop
(:func:`ogm_models.train_loop.run_loop`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from ogm_infer.errors import ConfigError

from .cli_errors import report_errors
from .distributed import DistInfo, setup_distributed
from .nets import DiffNet, OGMNet
from .options import add_arguments, given, required
from .recipe import Stage, plan
from .run_file import read_run_file
from .train_config import TrainConfig
from .train_data import prepare_data
from .train_loop import run_loop
from .train_restore import restore


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Run training; returns a summary (steps, best validation loss, samples per second)."""
    dist_info = setup_distributed()
    try:
        summary = _train(cfg, dist_info, resume, progress)
        if dist_info.world > 1:
            # Leave together, so no rank tears gloo down under another's last collective.
            dist.barrier()
        return summary
    finally:
        if dist_info.world > 1:
            dist.destroy_process_group()


def _for_the_run(net: OGMNet, cfg: TrainConfig, dist_info: DistInfo) -> torch.nn.Module:
    """The network as the loop runs it: the gradient options, NHWC, compiled step modules, and
    under DDP its wrapper (the loop still saves ``net`` itself)."""
    if isinstance(net, DiffNet):
        net.detach_compensation = cfg.detach_compensation
    if cfg.channels_last:
        net.to(memory_format=torch.channels_last)
    if cfg.compile:
        # In place, per step module: the rollout's Python loop and numpy features stay eager,
        # and the state_dict keeps its names (checkpoints load into an uncompiled model).
        for m in net.step_modules().values():
            m.compile(dynamic=False)
    if dist_info.world > 1:
        return DistributedDataParallel(net)
    return net


def _train(cfg: TrainConfig, dist_info: DistInfo, resume: bool, progress: bool) -> dict[str, Any]:
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    # Per rank, so that what a step might draw from it differs between ranks (crops come from
    # each sample's own seed); DDP hands every rank rank 0's fresh weights.
    torch.manual_seed(cfg.seed + dist_info.rank)
    data = prepare_data(cfg, dist_info)
    cfg = data.cfg
    start = restore(cfg, resume, dist_info.device)
    model = _for_the_run(start.net, cfg, dist_info)
    metadata = {**data.metadata(), "train_config": cfg.to_dict()}
    if start.init_from is not None:
        metadata["init_from"] = start.init_from
    if dist_info.is_main:
        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=1) + "\n")
    return run_loop(data, start, model, metadata, dist_info, resume, progress)


# --- command line --------------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ogm-train", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="a whole run as TOML (a recipe stage) or JSON (train_config.json); "
                        "flags override its values")
    p.add_argument("--plan", type=Path, metavar="RECIPE",
                   help="print a recipe folder's plan in order (recipes/<model>) and exit")
    p.add_argument("--resume", action="store_true", help="continue from <out>/latest.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_arguments(p, TrainConfig)
    return p


def _merged(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merged(out.get(k) or {}, v) if isinstance(v, dict) else v
    return out


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The run's configuration: ``--config``'s file (its ``[stage]`` table checked and set
    aside), with every flag given on top of it."""
    d: dict[str, Any] = {}
    if args.config is not None:
        d, stage = read_run_file(args.config)
        if stage is not None:
            Stage.from_dict(stage)
    d = _merged(d, given(args, TrainConfig))
    for key in required(TrainConfig):
        if not d.get(key):
            raise ConfigError(f"--{key} is required (or '{key}' in --config)")
    return TrainConfig.from_dict(d)


def _run(args: argparse.Namespace) -> int:
    if args.plan is not None:
        print(plan(args.plan), end="")
        return 0
    cfg = config_from_args(args)
    summary = train(cfg, resume=args.resume, progress=not args.no_progress)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(summary))
        if summary["stopped"]:
            print(f"ogm-train: stopped at step {summary['steps']} of {cfg.steps} after "
                  f"max_minutes {cfg.max_minutes:g}; {cfg.out}/latest.pt holds the run. Go on "
                  f"with the same command and --resume, or on another machine from a copy of "
                  f"that file with --resume-from COPY", file=sys.stderr)
        if summary["patience_stop"]:
            print(f"ogm-train: ended at step {summary['steps']} of {cfg.steps}: {cfg.patience} "
                  f"validations in a row without a lower loss than the best "
                  f"({summary['best_val_loss']:.4g}, {cfg.out}/best.pt)", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return report_errors("ogm-train", lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main())
