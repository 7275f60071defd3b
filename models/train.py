"""``ogm-train``: train one of the twelve networks on a prepared dataset.

    ogm-train --data /work/data/kitti_segments --out /work/runs/diff2_ext2 \\
        --kind diff2 --features diff --steps 2000 --crop 64 64 --threads 2

or ``ogm-train --config run.json`` (a :class:`TrainConfig` as JSON; flags given on the command
line override it). Training runs on random crops, validation on full grids of the validation
split (``ogm_models.dataset``); ``<out>/latest.pt`` is written at every validation and at the
end, ``<out>/best.pt`` whenever the validation loss improves, ``<out>/train_log.csv`` gets one
row per logged step, ``<out>/train_config.json`` the resolved configuration. ``--resume``
continues from ``<out>/latest.pt`` (weights, optimizer, step; the data order restarts at that
step's epoch). The model's grid size is taken from the dataset's ``grid_spec``.

A streams dataset (``ogm-prepare streams``) trains the ``rolling`` formulation
(``ogm_infer.formulation``): each sample is a whole stream of at least 50 scans run from zero
state as the runtime's streaming mode runs it (``ogm_models.streaming``), with truncated
backpropagation every ``tbptt`` scans, a prediction-phase branch every ``branch_every`` scans
and dropped scans (``drop_prob``); the loss is the paper's cost over every step's one-period
prediction and every branch's ``tau_p`` frames. The checkpoint records the formulation, so the
export runs in streaming mode by default. ``precision`` (autocast of the rollout; each chunk's
loss and backward in float32), ``channels_last``, ``compile``, the learning-rate schedule and
the loss options (``difference_weight`` and ``dynamic_weight`` included) apply to streams as to segments;
``loader_features`` and ``teacher_forcing`` belong to the segment rollout and raise
ConfigError with a streams dataset, as do DDP and a model tau_i/tau_p other than the streams'.

Distributed: under ``torchrun`` (``WORLD_SIZE > 1``) each process trains on its
``DistributedSampler`` shard with DistributedDataParallel (gloo on CPU, nccl on CUDA); the
batch size is per process, rank 0 writes the log and checkpoints, validation losses are
averaged over all ranks.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler
from tqdm import tqdm

from ogm_infer.advection import COMPENSATION_PRIORS, FED_BACK_FEATURES
from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import ConfigError
from ogm_infer.export_format import MODEL_KINDS
from ogm_infer.features import KINDS as FEATURE_KINDS

from .checkpoint import load_checkpoint, save_checkpoint
from .config import FED_BACK_INPUTS, ModelConfig
from .dataset import (DatasetInfo, SegmentDataset, StreamDataset, StreamDatasetInfo,
                      is_stream_dataset, open_dataset, open_stream_dataset, split_records)
from .losses import LossConfig, LossTerms, ogm_loss
from .nets import DiffNet, OGMNet, build_model, grows_skip, load_into_skip_learner
from .rollout import RolloutOutput
from .streaming import Chunk, StreamSample, shift, streaming_rollout

LOG_FIELDS = ("step", "epoch", "loss", "ce", "l2", "msssim", "difference", "lr", "teacher_forcing",
              "samples_per_s", "val_loss", "elapsed_s", "dynamic")
# Autocast dtypes of the training rollout; the loss and validation always run in float32.
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16}
LR_SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class TrainLog:
    """A run's ``train_log.csv`` read across resumes. A resumed run restarts from its last
    checkpoint, so steps logged after it are logged again and ``elapsed_s`` restarts at 0:
    ``rows`` keeps the rows of the attempt that went on, ``wall_s`` adds up every attempt's time."""

    rows: list[dict[str, str]]
    wall_s: float
    attempts: int


def read_train_log(path: str | Path) -> TrainLog:
    with open(path, newline="") as f:
        raw = list(csv.DictReader(f))
    by_step: dict[int, dict[str, str]] = {}
    wall, attempts, last = 0.0, 1 if raw else 0, 0.0
    for r in raw:
        elapsed = float(r["elapsed_s"])
        if elapsed < last:  # a new attempt: what the last one logged past its checkpoint is void
            wall, attempts = wall + last, attempts + 1
            by_step = {k: v for k, v in by_step.items() if k < int(r["step"])}
        last = elapsed
        by_step[int(r["step"])] = r
    return TrainLog(rows=[by_step[k] for k in sorted(by_step)], wall_s=wall + last, attempts=attempts)


@dataclass(frozen=True)
class TrainConfig(DictConfig):
    """Everything a training run depends on. ``crop=None`` trains on full grids;
    ``threads=None`` leaves torch's default thread count."""

    data: str
    out: str
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    steps: int = 1000
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    crop: tuple[int, int] | None = (64, 64)
    val_fraction: float = 0.1
    # A separate validation dataset (other drives, other seed); when set, val_fraction is unused.
    val_data: str | None = None
    val_every: int = 200
    log_every: int = 10
    seed: int = 0
    threads: int | None = None
    workers: int = 0
    detach_feedback: bool = False
    detach_compensation: bool = False   # Diff models: the classifier's loss stops at the compensation
    # Throughput (docs/TRAINING.md, "Throughput"): autocast precision of the rollout, NHWC
    # tensors for oneDNN's convolutions, torch.compile of the step modules, and the observed
    # grids' motion features computed by the data loader rather than inside the step
    # (loader_features None: on for segment datasets; streams compute them in the rollout, where
    # each step's previous input is the shifted one, so True with a streams dataset is an error).
    precision: str = "fp32"
    channels_last: bool = False
    compile: bool = False
    loader_features: bool | None = None
    # Learning-rate schedule: linear warm-up over warmup_steps, then constant or a cosine decay
    # to min_lr_fraction * lr at the last step.
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    min_lr_fraction: float = 0.0
    # Scheduled sampling: probability of feeding a fed-back step the observed grid instead,
    # decaying linearly from teacher_forcing at step 0 to 0 at teacher_forcing_steps.
    teacher_forcing: float = 0.0
    teacher_forcing_steps: int = 0
    # Streams datasets (the rolling formulation) only:
    tbptt: int = 10                  # scans between truncations of backpropagation
    branch_every: int = 5            # scans between prediction-phase branches
    drop_prob: float = 0.03          # chance per scan that a run of 1-3 scans is dropped
    # Chance that a stream's crop starts at row 0, the far edge, where the rolling frame's new
    # cells enter with zero state (uniform crops hold it once in (rows - crop) / 4 + 1).
    far_edge_crop: float = 0.0
    # Warm start: the weights (not the optimizer, step or schedule) of another run's checkpoint
    # of the same architecture, e.g. a segment-trained model fine-tuned on streams. A resumed
    # run loads its own latest.pt instead.
    init_from: str | None = None

    def __post_init__(self) -> None:
        if self.crop is not None:
            object.__setattr__(self, "crop", (int(self.crop[0]), int(self.crop[1])))
        for name in ("steps", "batch_size", "val_every", "log_every"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.lr > 0 or self.weight_decay < 0 or self.grad_clip < 0:
            raise ConfigError(f"need lr > 0, weight_decay >= 0, grad_clip >= 0 (0 = off); got "
                              f"{self.lr}, {self.weight_decay}, {self.grad_clip}")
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
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision {self.precision!r} unknown; expected one of {tuple(PRECISIONS)}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"lr_schedule {self.lr_schedule!r} unknown; expected one of {LR_SCHEDULES}")
        if self.warmup_steps < 0 or not 0.0 <= self.min_lr_fraction <= 1.0:
            raise ConfigError(f"need warmup_steps >= 0 and min_lr_fraction in [0, 1], got "
                              f"{self.warmup_steps}, {self.min_lr_fraction}")
        if not 0.0 <= self.teacher_forcing <= 1.0 or self.teacher_forcing_steps < 0:
            raise ConfigError(f"need teacher_forcing in [0, 1] and teacher_forcing_steps >= 0, got "
                              f"{self.teacher_forcing}, {self.teacher_forcing_steps}")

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

    def teacher_forcing_at(self, step: int) -> float:
        """Scheduled sampling's probability at optimizer step ``step``."""
        if self.teacher_forcing == 0.0 or step >= self.teacher_forcing_steps:
            return 0.0
        return self.teacher_forcing * (1.0 - step / self.teacher_forcing_steps)

# --- distributed ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed() -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo(device=torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        dist.init_process_group("nccl")
        device = torch.device("cuda", local)
    else:
        dist.init_process_group("gloo")
        device = torch.device("cpu")
    return DistInfo(rank=dist.get_rank(), world=dist.get_world_size(), device=device)


# --- one step / validation -----------------------------------------------------------------------

def rollout_loss(model: torch.nn.Module, batch: dict[str, torch.Tensor], cfg: TrainConfig,
                 info: DatasetInfo, device: torch.device, precision: str = "fp32",
                 teacher_forcing: float = 0.0, generator: torch.Generator | None = None) -> LossTerms:
    """Roll the model over a batch and score frames 2..T against the observed grids.
    ``model`` is an :class:`OGMNet` or its DDP wrapper (whose forward is the rollout). The
    rollout runs under ``precision``'s autocast; the loss is always float32 (MS-SSIM's constants
    C1 = 1e-4, C2 = 9e-4 are below bf16's resolution near 1)."""
    grids = batch["grids"].to(device)
    visible = batch["visible"].to(device)
    features = batch.get("features")
    dtype = PRECISIONS[precision]
    with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
        out = model(grids, cfg.model.tau_i, farneback=info.farneback,
                    detach_feedback=cfg.detach_feedback,
                    features=None if features is None else features.to(device),
                    teacher_forcing=teacher_forcing, generator=generator)
    return segment_loss(out, grids, visible, cfg.loss, cfg.model.tau_i)


def segment_loss(out: RolloutOutput, grids: torch.Tensor, visible: torch.Tensor,
                 loss: LossConfig, tau_i: int) -> LossTerms:
    """:func:`ogm_loss` of a rollout over segments ``grids`` / ``visible`` ``(N, T, H, W)``,
    frames 2..T, in float32."""
    comp = None if out.compensation is None else out.compensation.float()
    reference = reference_visible = None
    if loss.dynamic_weight > 0:
        # Step j predicts frame j + 1 from the last observed grid, frame min(j, tau_i - 1).
        ref = torch.arange(grids.shape[1] - 1, device=grids.device).clamp(max=tau_i - 1)
        reference, reference_visible = grids[:, ref], visible[:, ref]
    return ogm_loss(out.logits.float(), grids[:, 1:], visible[:, 1:], inputs=out.inputs.float(),
                    compensation=comp, config=loss, input_visible=visible[:, :-1],
                    observed_steps=tau_i, reference=reference, reference_visible=reference_visible,
                    prior=None if out.prior is None else out.prior.float())


@torch.no_grad()
def validate(model: OGMNet, loader: DataLoader, cfg: TrainConfig, info: DatasetInfo,
             dist_info: DistInfo) -> float:
    """Mean total loss per segment over the validation split (all ranks together; under DDP the
    sampler pads the split to a multiple of the world size, so a few segments count twice)."""
    model.eval()
    total = torch.zeros(2, dtype=torch.float64)
    for batch in loader:
        terms = rollout_loss(model, batch, cfg, info, dist_info.device)
        n = batch["grids"].shape[0]
        total += torch.tensor([float(terms.total) * n, n], dtype=torch.float64)
    model.train()
    if dist_info.world > 1:
        dist.all_reduce(total)
    return float(total[0] / total[1]) if total[1] > 0 else math.nan


@dataclass
class _ChunkTensors:
    """Every output of a chunk that has a target, each ``(1, S, H, W)`` float32: logits,
    targets, visibility, inputs, compensation (None for non-Diff models), the visibility of each
    step's input frame, and the last observed grid before each target with its visibility (the
    dynamic-cell term's reference; zero where that grid is not in the stream), and the
    compensation prior inside each compensation (zero where none)."""

    logits: Tensor
    target: Tensor
    visible: Tensor
    inputs: Tensor
    compensation: Tensor | None
    input_visible: Tensor
    reference: Tensor
    reference_visible: Tensor
    prior: Tensor


def _chunk_tensors(chunk: Chunk, samples: list[StreamSample]) -> _ChunkTensors | None:
    logits, targets, visible, inputs, comps, input_vis, refs, ref_vis = ([] for _ in range(8))
    priors: list[Tensor] = []

    def grid(b: int, r: int, source: tuple[int, tuple[int, int]] | None) -> tuple[Tensor, Tensor]:
        s = samples[b]
        if source is None:
            return torch.zeros_like(s.ogm[r]), torch.zeros_like(s.visible[r])
        return shift(s.ogm[source[0]], *source[1]), shift(s.visible[source[0]], *source[1])

    def add(b: int, logit: Tensor, x: Tensor, comp: Tensor | None, r: int, sh: tuple[int, int],
            source: tuple[int, tuple[int, int]] | None,
            reference: tuple[int, tuple[int, int]] | None, prior: Tensor | None):
        s = samples[b]
        logits.append(logit.float())
        priors.append(torch.zeros_like(logit, dtype=torch.float32) if prior is None else prior.float())
        targets.append(shift(s.ogm[r], *sh))
        visible.append(shift(s.visible[r], *sh))
        inputs.append(x.float())
        comps.append(None if comp is None else comp.float())
        seen = grid(b, r, source)
        input_vis.append(seen[1])
        # An observed step's reference is its own input: shift it once.
        ref, rv = seen if reference == source else grid(b, r, reference)
        refs.append(ref)
        ref_vis.append(rv)

    for o in chunk.steps:
        add(o.b, o.logit, o.inputs, o.compensation, o.target, o.shift, o.source, o.source, o.prior)
    for br in chunk.branches:
        # A branch's first step reads the last observed scan: every step's reference.
        last_observed = br.sources[0] if br.sources else None
        for k, tg in enumerate(br.targets):
            if tg is not None:
                add(br.b, br.logits[k], br.inputs[k],
                    None if br.compensation is None else br.compensation[k], *tg,
                    br.sources[k] if br.sources else None, last_observed,
                    None if br.prior is None else br.prior[k])
    if not logits:
        return None
    comp = None if comps[0] is None else torch.stack(comps)[None]
    return _ChunkTensors(*(torch.stack(t)[None] for t in (logits, targets, visible, inputs)),
                         comp, *(torch.stack(t)[None] for t in (input_vis, refs, ref_vis)),
                         torch.stack(priors)[None])


def stream_loss(model: OGMNet, samples: list[StreamSample], cfg: TrainConfig,
                info: StreamDatasetInfo, device: torch.device, backward: bool,
                precision: str = "fp32") -> LossTerms:
    """The paper's cost over a batch of streams (see the module docstring); with ``backward``
    each truncated chunk's share of the gradient is accumulated as the rollout goes. Returns
    the terms averaged over chunks (detached). As in :func:`rollout_loss`, the rollout runs
    under ``precision``'s autocast and each chunk's loss (and its backward) in float32."""
    samples = [StreamSample(s.plan, s.index, s.ogm.to(device), s.visible.to(device), s.drops)
               for s in samples]
    length = samples[0].length
    chunks = math.ceil(length / cfg.tbptt)
    sums: dict[str, float] = {}

    dtype = PRECISIONS[precision]

    def on_chunk(chunk: Chunk) -> None:
        with torch.autocast(device.type, enabled=False):   # the loss and backward in float32
            t = _chunk_tensors(chunk, samples)
            if t is None:
                return
            terms = ogm_loss(t.logits, t.target, t.visible,
                             inputs=t.inputs if t.compensation is not None else None,
                             compensation=t.compensation, config=cfg.loss,
                             input_visible=t.input_visible, reference=t.reference,
                             reference_visible=t.reference_visible,
                             prior=t.prior if cfg.model.compensation_prior != "none" else None)
            if backward:
                (terms.total / chunks).backward()
        for k, v in terms.as_floats().items():
            sums[k] = sums.get(k, 0.0) + v / chunks

    with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
        streaming_rollout(model, samples, info.formulation.rolling.stride_cells,
                          lambda j: j % cfg.branch_every == 0, info.farneback, cfg.tbptt, on_chunk)
    t = {k: torch.tensor(v) for k, v in sums.items()}
    return LossTerms(t.get("loss", torch.tensor(math.nan)), t.get("ce", torch.tensor(math.nan)),
                     t.get("l2"), t.get("msssim"), t.get("difference"), t.get("dynamic"))


@torch.no_grad()
def validate_streams(model: OGMNet, loader: DataLoader, cfg: TrainConfig,
                     info: StreamDatasetInfo, device: torch.device) -> float:
    model.eval()
    total, n = 0.0, 0
    for batch in loader:
        total += float(stream_loss(model, batch, cfg, info, device, False).total) * len(batch)
        n += len(batch)
    model.train()
    return total / n if n else math.nan


# --- the run -------------------------------------------------------------------------------------

def _stream_datasets(cfg: TrainConfig, info: StreamDatasetInfo
                     ) -> tuple[StreamDataset, StreamDataset]:
    """Training and validation streams: ``val_data``'s, or the last ``val_fraction`` of the
    drives (whole drives: streams of one drive overlap)."""
    if cfg.val_data is not None:
        val_info = open_stream_dataset(cfg.val_data)
        if val_info.preprocessing() != info.preprocessing():
            raise ConfigError(f"{cfg.val_data} was prepared with other grid/preprocessing/"
                              f"formulation settings than {cfg.data}")
        train, val, val_of = info.records, val_info.records, val_info
    else:
        drives = sorted({r.drive for r in info.records})
        n_val = int(math.floor(cfg.val_fraction * len(drives) + 0.5)) if cfg.val_fraction else 0
        if cfg.val_fraction and len(drives) > 1:
            n_val = max(1, n_val)
        held = set(drives[len(drives) - n_val:]) if n_val else set()
        train = [r for r in info.records if r.drive not in held]
        val = [r for r in info.records if r.drive in held]
        val_of = info
    if not train:
        raise ConfigError(f"{cfg.data}: no training streams left after the validation split")
    return (StreamDataset(info, train, cfg.crop, cfg.drop_prob, cfg.far_edge_crop),
            StreamDataset(val_of, val))


def _loader(ds: SegmentDataset, cfg: TrainConfig, dist_info: DistInfo, shuffle: bool,
            generator: torch.Generator) -> tuple[DataLoader, DistributedSampler | None]:
    sampler: Any
    if dist_info.world > 1:
        sampler = DistributedSampler(ds, num_replicas=dist_info.world, rank=dist_info.rank,
                                     shuffle=shuffle, seed=cfg.seed, drop_last=False)
    else:
        sampler = RandomSampler(ds, generator=generator) if shuffle else None
    # Persistent workers with a deep prefetch queue: the step never waits for the next batch,
    # not even at an epoch boundary.
    extra: dict[str, Any] = ({"persistent_workers": True, "prefetch_factor": 4}
                             if cfg.workers > 0 else {})
    loader = DataLoader(ds, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.workers,
                        drop_last=False, **extra)
    return loader, sampler if isinstance(sampler, DistributedSampler) else None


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


def _train(cfg: TrainConfig, dist_info: DistInfo, resume: bool, progress: bool) -> dict[str, Any]:
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed + dist_info.rank)  # crops differ per rank; DDP syncs the weights
    streams = is_stream_dataset(cfg.data)
    info: DatasetInfo | StreamDatasetInfo
    info = open_stream_dataset(cfg.data) if streams else open_dataset(cfg.data)
    rows, cols = info.grid_shape
    cfg = replace(cfg, model=replace(cfg.model, grid_rows=rows, grid_cols=cols))
    out = Path(cfg.out)
    gen = torch.Generator().manual_seed(cfg.seed)
    if streams:
        if dist_info.world > 1:
            raise ConfigError("streams train in one process (the rollout is not under DDP)")
        # Options of the segment rollout that the streaming rollout does not have: refused, not
        # ignored.
        if cfg.loader_features:
            raise ConfigError(f"{cfg.data} is a streams dataset: loader_features does not apply "
                              "(the streaming rollout computes each step's motion features from "
                              "its shifted previous input); leave it unset or false")
        if cfg.teacher_forcing > 0:
            raise ConfigError(f"{cfg.data} is a streams dataset: teacher_forcing (scheduled "
                              "sampling) is implemented for the segment rollout only")
        if cfg.loss.msssim_observed_only:
            raise ConfigError(f"{cfg.data} is a streams dataset: msssim_observed_only is "
                              "implemented for the segment rollout only")
        m = info.manifest
        if (int(m["tau_i"]), int(m["tau_p"])) != (cfg.model.tau_i, cfg.model.tau_p):
            raise ConfigError(f"{cfg.data}: streams planned for tau_i, tau_p = {m['tau_i']}, "
                              f"{m['tau_p']}; the model has {cfg.model.tau_i}, {cfg.model.tau_p}")
        train_ds, val_ds = _stream_datasets(cfg, info)
        train_recs, val_recs = train_ds.records, val_ds.records
        train_loader = DataLoader(train_ds, batch_size=cfg.batch_size, shuffle=True,
                                  generator=gen, num_workers=cfg.workers, collate_fn=list)
        val_loader = DataLoader(val_ds, batch_size=cfg.batch_size, collate_fn=list)
        train_sampler = None
    else:
        if info.segment_length <= cfg.model.tau_i:
            raise ConfigError(f"segments of {info.segment_length} frames leave no target after "
                              f"tau_i = {cfg.model.tau_i}")
        if cfg.val_data is None:
            train_recs, val_recs = split_records(info.records, cfg.val_fraction,
                                                 info.segment_length)
            val_root = info.root
        else:
            val_info = open_dataset(cfg.val_data)
            if val_info.preprocessing() != info.preprocessing():
                raise ConfigError(f"{cfg.val_data} was prepared with other grid/preprocessing "
                                  f"settings than {cfg.data}")
            train_recs, val_recs, val_root = info.records, val_info.records, val_info.root
        if not train_recs:
            raise ConfigError(f"{cfg.data}: no training segments left after the validation split")
        loader_features = cfg.model.features if cfg.loader_features is not False else "none"
        train_ds = SegmentDataset(info.root, train_recs, cfg.crop, loader_features,
                                  cfg.model.tau_i, info.farneback)
        val_ds = SegmentDataset(val_root, val_recs, None, loader_features, cfg.model.tau_i,
                                info.farneback)
        train_loader, train_sampler = _loader(train_ds, cfg, dist_info, True, gen)
        val_loader, _ = _loader(val_ds, cfg, dist_info, False, gen)

    net = build_model(cfg.model).to(dist_info.device)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, best = 0, math.inf
    if resume and (out / "latest.pt").is_file():
        ck = load_checkpoint(out / "latest.pt", map_location=dist_info.device)
        if ck.config != cfg.model:
            raise ConfigError(f"{out / 'latest.pt'} holds {ck.config}, this run is {cfg.model}")
        net.load_state_dict(ck.model.state_dict())
        if ck.optimizer_state is not None:
            optimizer.load_state_dict(ck.optimizer_state)
        step = ck.step
        stored_best = ck.metadata.get("best_val_loss")
        best = math.inf if stored_best is None else float(stored_best)
    init_step = None
    if cfg.init_from is not None and step == 0:
        ck = load_checkpoint(cfg.init_from, map_location=dist_info.device)
        fresh: list[str] = []
        if grows_skip(ck.config, cfg.model):
            # A paper-learner model grows the skip: all it has is kept, the decoder's new
            # layers start fresh (docs/TRAINING.md, "A skip connection in the learner").
            fresh = load_into_skip_learner(net, ck.model)
        elif replace(ck.config, fed_back_input=cfg.model.fed_back_input,
                     fed_back_features=cfg.model.fed_back_features,
                     compensation_prior=cfg.model.compensation_prior) != cfg.model:
            # The feedback rules change what a step is fed, not the weights.
            raise ConfigError(f"--init-from {cfg.init_from} holds {ck.config}, this run is "
                              f"{cfg.model}")
        else:
            net.load_state_dict(ck.model.state_dict())
        init_step = ck.step
    if isinstance(net, DiffNet):
        net.detach_compensation = cfg.detach_compensation
    if cfg.channels_last:
        net = net.to(memory_format=torch.channels_last)
    if cfg.compile:
        # In place, per step module: the rollout's Python loop and numpy features stay eager,
        # and the state_dict keeps its names (checkpoints load into an uncompiled model).
        for m in net.step_modules().values():
            m.compile(dynamic=False)
    model: torch.nn.Module = net
    if dist_info.world > 1:
        model = DistributedDataParallel(net)
    tf_gen = torch.Generator().manual_seed(cfg.seed * 1000 + dist_info.rank)

    metadata = {**info.preprocessing(), "dataset": str(info.root), "train_config": cfg.to_dict(),
                "train_segments": len(train_recs), "val_segments": len(val_recs)}
    if init_step is not None:
        metadata["init_from"] = {"checkpoint": str(cfg.init_from), "step": init_step,
                                 "fresh": fresh}
    log_file = writer = None
    if dist_info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=1) + "\n")
        log_path = out / "train_log.csv"
        new_log = not (resume and log_path.is_file())
        log_file = open(log_path, "w" if new_log else "a", newline="")
        writer = csv.DictWriter(log_file, fieldnames=LOG_FIELDS)
        if new_log:
            writer.writeheader()

    def checkpoint(val_loss: float) -> None:
        nonlocal best
        if not dist_info.is_main:
            return
        improved = val_loss < best
        if improved:
            best = val_loss
        meta = dict(metadata, best_val_loss=None if math.isinf(best) else best,
                    val_loss=None if math.isnan(val_loss) else val_loss)
        save_checkpoint(out / "latest.pt", net, optimizer, step, meta)
        if improved:
            save_checkpoint(out / "best.pt", net, None, step, meta)

    bar = tqdm(total=cfg.steps, initial=step, disable=not (progress and dist_info.is_main),
               desc=cfg.model.name, unit="step", dynamic_ncols=True)
    start = time.perf_counter()
    window_t, window_n = time.perf_counter(), 0
    samples_per_s = 0.0
    total_samples, val_time = 0, 0.0
    steps_per_epoch = max(1, len(train_loader))
    epoch = step // steps_per_epoch
    model.train()
    try:
        while step < cfg.steps:
            if train_sampler is not None:
                train_sampler.set_epoch(epoch)
            for batch in train_loader:
                lr, forcing = cfg.learning_rate(step), cfg.teacher_forcing_at(step)
                for group in optimizer.param_groups:
                    group["lr"] = lr
                optimizer.zero_grad(set_to_none=True)
                if streams:   # the rollout accumulates each truncated chunk's gradient
                    terms = stream_loss(net, batch, cfg, info, dist_info.device, True,
                                        cfg.precision)
                    n = len(batch)
                else:
                    terms = rollout_loss(model, batch, cfg, info, dist_info.device, cfg.precision,
                                         forcing, tf_gen)
                    terms.total.backward()
                    n = batch["grids"].shape[0]
                if cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
                optimizer.step()
                step += 1
                window_n += n * dist_info.world
                total_samples += n * dist_info.world
                val_loss = math.nan
                done = step >= cfg.steps
                if step % cfg.val_every == 0 or done:
                    val_start = time.perf_counter()
                    val_loss = math.nan if not len(val_ds) else (
                        validate_streams(net, val_loader, cfg, info, dist_info.device) if streams
                        else validate(net, val_loader, cfg, info, dist_info))
                    checkpoint(val_loss)
                    # Throughput counts training only.
                    window_t += time.perf_counter() - val_start
                    val_time += time.perf_counter() - val_start
                if step % cfg.log_every == 0 or done or not math.isnan(val_loss):
                    now = time.perf_counter()
                    samples_per_s = window_n / max(now - window_t, 1e-9)
                    window_t, window_n = now, 0
                    row = {"step": step, "epoch": epoch, "lr": lr, "teacher_forcing": forcing,
                           "samples_per_s": round(samples_per_s, 3),
                           "val_loss": "" if math.isnan(val_loss) else val_loss,
                           "elapsed_s": round(now - start, 2), **terms.as_floats()}
                    if writer is not None:
                        writer.writerow({k: row.get(k, "") for k in LOG_FIELDS})
                        log_file.flush()
                    bar.set_postfix(loss=f"{row['loss']:.4f}", sps=f"{samples_per_s:.2f}")
                bar.update(1)
                if done:
                    break
            epoch += 1
    finally:
        bar.close()
        if log_file is not None:
            log_file.close()
    train_time = time.perf_counter() - start - val_time
    return {"steps": step, "best_val_loss": None if math.isinf(best) else best,
            "samples_per_s": total_samples / max(train_time, 1e-9), "out": str(out)}


# --- command line --------------------------------------------------------------------------------

# Defaults shown in --help, read from the dataclass itself (data and out are required there).
_DEFAULTS = TrainConfig(data="", out="")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ogm-train", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="TrainConfig JSON; flags override its values")
    p.add_argument("--data", help="dataset folder written by ogm-prepare (manifest.json)")
    p.add_argument("--val-data", help="separate validation dataset (other drives); overrides "
                   "--val-fraction")
    p.add_argument("--out", help="run folder for checkpoints and logs")
    p.add_argument("--resume", action="store_true", help="continue from <out>/latest.pt")
    p.add_argument("--no-progress", action="store_true")
    m = p.add_argument_group("model")
    m.add_argument("--kind", choices=MODEL_KINDS)
    m.add_argument("--features", choices=FEATURE_KINDS)
    m.add_argument("--encoder-channels", type=int, nargs=2, metavar=("C1", "C2"))
    m.add_argument("--core-channels", type=int)
    m.add_argument("--classifier-channels", type=int)
    m.add_argument("--tau-i", type=int)
    m.add_argument("--learner-skip", action="store_true", default=None,
                   help="Diff learner with a full-resolution skip into its decoder (not in the paper)")
    m.add_argument("--fed-back-input", choices=FED_BACK_INPUTS,
                   help="what a Diff model's fed-back step takes (default probability, eq. 8; the "
                        "others are segment-only probes, not exportable)")
    m.add_argument("--fed-back-features", choices=FED_BACK_FEATURES,
                   help="a Diff Ext2 model's features on fed-back steps (default input, the paper; "
                        "advected: constant velocity's change, ogm_infer.advection)")
    m.add_argument("--compensation-prior", choices=COMPENSATION_PRIORS,
                   help="a Diff model's compensation plus constant velocity's change before the "
                        "classifier (default none, the paper; ogm_infer.advection)")
    lo = p.add_argument_group("loss")
    lo.add_argument("--l2-weight", type=float)
    lo.add_argument("--msssim-weight", type=float)
    lo.add_argument("--msssim-scales", type=int, help="1..5; default: as many as the crop allows")
    lo.add_argument("--msssim-observed-only", action="store_true", default=None,
                    help="MS-SSIM over the init-phase (observed-input) steps only (not in the paper)")
    lo.add_argument("--difference-weight", type=float,
                    help="weight of the compensation's balanced difference target (not in the "
                         "paper; default 0, see ogm_models.losses)")
    lo.add_argument("--dynamic-weight", type=float,
                    help="weight of the class-balanced cross-entropy over the dynamic cells, "
                         "those whose occupancy differs from the last observed grid (not in the "
                         "paper; default 0, see ogm_models.losses)")
    lo.add_argument("--dynamic-enter-share", type=float,
                    help="share of the dynamic-cell term given to the cells a mover enters, the "
                         "rest to those it leaves (default 0.5)")
    t = p.add_argument_group("training")
    t.add_argument("--steps", type=int)
    t.add_argument("--batch-size", type=int, help="per process")
    t.add_argument("--lr", type=float)
    t.add_argument("--weight-decay", type=float)
    t.add_argument("--grad-clip", type=float, help="max gradient norm, 0 = off")
    t.add_argument("--crop", type=int, nargs="+", metavar="N",
                   help="crop rows [cols] (multiples of 4); 0 = full grids")
    t.add_argument("--val-fraction", type=float)
    t.add_argument("--val-every", type=int)
    t.add_argument("--log-every", type=int)
    t.add_argument("--seed", type=int)
    t.add_argument("--threads", type=int, help="torch.set_num_threads")
    t.add_argument("--workers", type=int, help="DataLoader worker processes")
    t.add_argument("--detach-feedback", action="store_true", default=None,
                   help="cut the gradient at the fed-back grid")
    t.add_argument("--detach-compensation", action="store_true", default=None,
                   help="Diff models: cut the classifier's gradient at the compensation")
    t.add_argument("--lr-schedule", choices=LR_SCHEDULES,
                   help=f"default {_DEFAULTS.lr_schedule}")
    t.add_argument("--warmup-steps", type=int, help=f"linear LR warm-up (default {_DEFAULTS.warmup_steps})")
    t.add_argument("--min-lr-fraction", type=float,
                   help=f"cosine floor as a fraction of --lr (default {_DEFAULTS.min_lr_fraction})")
    t.add_argument("--teacher-forcing", type=float,
                   help="scheduled sampling: initial probability of feeding a fed-back step the "
                        f"observed grid (default {_DEFAULTS.teacher_forcing})")
    t.add_argument("--teacher-forcing-steps", type=int,
                   help=f"steps over which it decays to 0 (default {_DEFAULTS.teacher_forcing_steps})")
    t.add_argument("--far-edge-crop", type=float, metavar="P",
                   help="streams: chance that a crop starts at the far edge (row 0), where new "
                        "cells enter the rolling frame (default: uniform crops)")
    t.add_argument("--init-from", metavar="CKPT",
                   help="start from this checkpoint's weights (same architecture; not its "
                        "optimizer or step)")
    f = p.add_argument_group("throughput")
    f.add_argument("--precision", choices=tuple(PRECISIONS),
                   help=f"autocast dtype of the rollout (default {_DEFAULTS.precision})")
    f.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None,
                   help=f"NHWC convolutions (default {_DEFAULTS.channels_last})")
    f.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                   help=f"torch.compile the step modules (default {_DEFAULTS.compile})")
    f.add_argument("--loader-features", action=argparse.BooleanOptionalAction, default=None,
                   help="observed grids' motion features computed by the data loader "
                        "(default: on for segment datasets; not with a streams dataset)")
    st = p.add_argument_group("streams (the rolling formulation)")
    st.add_argument("--tbptt", type=int,
                    help=f"scans between truncations of backpropagation (default {_DEFAULTS.tbptt})")
    st.add_argument("--branch-every", type=int,
                    help=f"scans between prediction-phase branches (default {_DEFAULTS.branch_every})")
    st.add_argument("--drop-prob", type=float,
                    help=f"chance per scan of dropping 1-3 scans (default {_DEFAULTS.drop_prob})")
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    d: dict[str, Any] = {}
    if args.config is not None:
        try:
            d = json.loads(args.config.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"cannot read config {args.config}: {e}") from e
    model = dict(d.get("model", {}))
    loss = dict(d.get("loss", {}))
    for arg, key in (("kind", "kind"), ("features", "features"),
                     ("encoder_channels", "encoder_channels"), ("core_channels", "core_channels"),
                     ("classifier_channels", "classifier_channels"), ("tau_i", "tau_i"),
                     ("learner_skip", "learner_skip"),
                     ("fed_back_input", "fed_back_input"),
                     ("fed_back_features", "fed_back_features"),
                     ("compensation_prior", "compensation_prior")):
        if getattr(args, arg) is not None:
            model[key] = getattr(args, arg)
    for key in ("l2_weight", "msssim_weight", "msssim_scales", "difference_weight",
                "msssim_observed_only", "dynamic_weight", "dynamic_enter_share"):
        if getattr(args, key) is not None:
            loss[key] = getattr(args, key)
    for key in ("data", "val_data", "out", "steps", "batch_size", "lr", "weight_decay", "grad_clip",
                "val_fraction", "val_every", "log_every", "seed", "threads", "workers",
                "detach_feedback", "detach_compensation", "lr_schedule", "warmup_steps", "min_lr_fraction",
                "teacher_forcing", "teacher_forcing_steps", "precision", "channels_last",
                "compile", "loader_features", "tbptt", "branch_every", "drop_prob", "far_edge_crop",
                "init_from"):
        if getattr(args, key) is not None:
            d[key] = getattr(args, key)
    if args.crop is not None:
        if args.crop == [0]:
            d["crop"] = None
        elif len(args.crop) in (1, 2) and min(args.crop) > 0:
            d["crop"] = args.crop * 2 if len(args.crop) == 1 else args.crop
        else:
            raise ConfigError(f"--crop takes rows [cols] > 0 or 0, got {args.crop}")
    d["model"], d["loss"] = model, loss
    for key in ("data", "out"):
        if not d.get(key):
            raise ConfigError(f"--{key} is required (or '{key}' in --config)")
    return TrainConfig.from_dict(d)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        summary = train(cfg, resume=args.resume, progress=not args.no_progress)
    except ValueError as e:  # ConfigError, DatasetError, CheckpointError: bad input, not a crash
        print(f"ogm-train: error: {e}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
