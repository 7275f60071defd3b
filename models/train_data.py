"""A run's data: its dataset (segments or streams), the training/validation split and the
loaders, and the configuration with the model's grid taken from the dataset.

The training loader draws its samples in :class:`~ogm_models.train_order.EpochSampler`'s order,
each with its own generator, so that a run can stop and resume at any batch exactly. Options of
the segment rollout that the streaming rollout does not have are refused on a streams dataset,
not ignored.

A streams run may train segments beside its streams (``segment_data``, :class:`SegmentsBeside`):
one batch of them per step, drawn from their own :class:`EpochSampler` (seeded apart from the
streams'), at the position the step alone decides, ``divmod(step, batches)``; so a resumed run
draws the same segments as the run made in one go without the checkpoint holding a second
position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import torch
from torch.utils.data import DataLoader, DistributedSampler

from ogm_infer.errors import ConfigError

from .dataset import (DatasetInfo, SegmentDataset, StreamDataset, StreamDatasetInfo,
                      is_stream_dataset, open_dataset, open_stream_dataset, split_records)
from .distributed import DistInfo
from .train_config import TrainConfig
from .train_order import EpochSampler, Seeded, derived_seed
from .train_state import DataOrder


# The purpose word of the segments' order seed beside a streams run's own.
_SEGMENTS_BESIDE = 2


@dataclass
class SegmentsBeside:
    """The segments a streams run trains beside its streams: :meth:`batch` is step ``step``'s
    batch; ``val_loader`` (None without ``segment_val_data``) the validation segments of
    ``val_info``."""

    info: DatasetInfo
    loader: DataLoader
    order: EpochSampler
    val_info: DatasetInfo | None = None
    val_loader: DataLoader | None = None

    @property
    def count(self) -> int:
        return len(self.info.records)

    @property
    def val_count(self) -> int:
        return 0 if self.val_info is None else len(self.val_info.records)

    def batch(self, step: int) -> dict[str, torch.Tensor]:
        self.order.set_position(*divmod(step, self.order.batches))
        return next(iter(self.loader))


@dataclass
class TrainData:
    """``cfg`` is the run's configuration with the model's grid set from the dataset;
    ``train_order`` is the training loader's sampler: the loop sets its position (epoch, batch)
    before each pass; ``segments``: the segments a streams run trains beside its streams."""

    cfg: TrainConfig
    info: DatasetInfo | StreamDatasetInfo
    streams: bool
    train_loader: DataLoader
    val_loader: DataLoader
    train_count: int
    val_count: int
    train_order: EpochSampler
    segments: SegmentsBeside | None = None

    @property
    def order(self) -> DataOrder:
        o = self.train_order
        return DataOrder(o.samples, o.batch_size, o.world, o.seed)

    def metadata(self) -> dict[str, Any]:
        """What a checkpoint records of the data: the manifest's grid spec, preprocessing and
        Farneback settings (and formulation for streams), the dataset and the split's sizes."""
        out = {**self.info.preprocessing(), "dataset": str(self.info.root),
               "train_segments": self.train_count, "val_segments": self.val_count}
        if self.segments is not None:
            out.update(segment_dataset=str(self.segments.info.root),
                       segments_beside=self.segments.count,
                       val_segments_beside=self.segments.val_count)
        return out


def prepare_data(cfg: TrainConfig, dist_info: DistInfo = DistInfo()) -> TrainData:
    streams = is_stream_dataset(cfg.data)
    info: DatasetInfo | StreamDatasetInfo
    info = open_stream_dataset(cfg.data) if streams else open_dataset(cfg.data)
    rows, cols = info.grid_shape
    cfg = replace(cfg, model=replace(cfg.model, grid_rows=rows, grid_cols=cols))
    if streams:
        return _stream_data(cfg, info, dist_info)
    return _segment_data(cfg, info, dist_info)


def _stream_data(cfg: TrainConfig, info: StreamDatasetInfo, dist_info: DistInfo) -> TrainData:
    if dist_info.world > 1:
        raise ConfigError("streams train in one process (the rollout is not under DDP)")
    if cfg.loader_features:
        raise ConfigError(f"{cfg.data} is a streams dataset: loader_features does not apply "
                          "(the streaming rollout computes each step's motion features from "
                          "its shifted previous input); leave it unset or false")
    m = info.manifest
    if (int(m["tau_i"]), int(m["tau_p"])) != (cfg.model.tau_i, cfg.model.tau_p):
        raise ConfigError(f"{cfg.data}: streams planned for tau_i, tau_p = {m['tau_i']}, "
                          f"{m['tau_p']}; the model has {cfg.model.tau_i}, {cfg.model.tau_p}")
    train_ds, val_ds = _stream_datasets(cfg, info)
    train_loader, order = _train_loader(train_ds, cfg, dist_info, collate_fn=list)
    return TrainData(cfg, info, True, train_loader,
                     DataLoader(val_ds, batch_size=cfg.batch_size, collate_fn=list,
                                **_loader_options(cfg, workers=False)),
                     len(train_ds.records), len(val_ds.records), order,
                     None if cfg.segment_data is None else _segments_beside(cfg, info))


def _segments_beside(cfg: TrainConfig, streams: StreamDatasetInfo) -> SegmentsBeside:
    """The segments of ``segment_data`` (and ``segment_val_data``), refused unless they hold the
    streams' grids: the same grid, preprocessing and Farneback settings, the model's tau_i."""
    want = {k: v for k, v in streams.preprocessing().items() if k != "formulation"}

    def fitting(path: str) -> DatasetInfo:
        if is_stream_dataset(path):
            raise ConfigError(f"segment_data {path} is a streams dataset; it takes segments")
        seg = open_dataset(path)
        if seg.preprocessing() != want:
            raise ConfigError(f"{path} was prepared with other grid/preprocessing settings than "
                              f"the streams of {cfg.data}")
        if seg.segment_length <= cfg.model.tau_i:
            raise ConfigError(f"{path}: segments of {seg.segment_length} frames leave no target "
                              f"after tau_i = {cfg.model.tau_i}")
        return seg

    features, tau_i = cfg.model.features, cfg.model.tau_i
    info = fitting(cfg.segment_data)
    train = SegmentDataset(info.root, info.records, cfg.crop, features, tau_i, info.farneback)
    order = EpochSampler(len(train), cfg.batch_size, derived_seed(cfg.seed, _SEGMENTS_BESIDE))
    loader = DataLoader(Seeded(train), batch_size=cfg.batch_size, sampler=order,
                        **_loader_options(cfg, workers=False))
    if cfg.segment_val_data is None:
        return SegmentsBeside(info, loader, order)
    val_info = fitting(cfg.segment_val_data)
    val = SegmentDataset(val_info.root, val_info.records, None, features, tau_i,
                         val_info.farneback)
    return SegmentsBeside(info, loader, order, val_info,
                          DataLoader(val, batch_size=cfg.batch_size,
                                     **_loader_options(cfg, workers=False)))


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


def _segment_data(cfg: TrainConfig, info: DatasetInfo, dist_info: DistInfo) -> TrainData:
    if cfg.segment_data is not None:
        raise ConfigError(f"segment_data trains segments beside streams; {cfg.data} holds "
                          "segments already")
    if info.segment_length <= cfg.model.tau_i:
        raise ConfigError(f"segments of {info.segment_length} frames leave no target after "
                          f"tau_i = {cfg.model.tau_i}")
    if cfg.val_data is None:
        train_recs, val_recs = split_records(info.records, cfg.val_fraction, info.segment_length)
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
    train_ds = SegmentDataset(info.root, train_recs, cfg.crop, loader_features, cfg.model.tau_i,
                              info.farneback)
    val_ds = SegmentDataset(val_root, val_recs, None, loader_features, cfg.model.tau_i,
                            info.farneback)
    train_loader, order = _train_loader(train_ds, cfg, dist_info)
    val_sampler = (DistributedSampler(val_ds, num_replicas=dist_info.world, rank=dist_info.rank,
                                      shuffle=False, drop_last=False)
                   if dist_info.world > 1 else None)
    val_loader = DataLoader(val_ds, batch_size=cfg.batch_size, sampler=val_sampler,
                            **_loader_options(cfg))
    return TrainData(cfg, info, False, train_loader, val_loader, len(train_recs), len(val_recs),
                     order)


def _loader_options(cfg: TrainConfig, workers: bool = True) -> dict[str, Any]:
    # A loader's own generator seeds only its workers (whose draws come from each item's own
    # generator, or none): a loader that drew that seed from torch's global generator at every
    # pass would move it by the passes made, which a resumed run makes otherwise.
    out: dict[str, Any] = {"generator": torch.Generator().manual_seed(cfg.seed)}
    if workers and cfg.workers > 0:
        # Persistent workers with a deep prefetch queue: the step never waits for the next
        # batch, not even at an epoch boundary.
        out.update(num_workers=cfg.workers, persistent_workers=True, prefetch_factor=4)
    return out


def _train_loader(ds: SegmentDataset | StreamDataset, cfg: TrainConfig, dist_info: DistInfo,
                  **collate: Any) -> tuple[DataLoader, EpochSampler]:
    order = EpochSampler(len(ds), cfg.batch_size, cfg.seed, dist_info.rank, dist_info.world)
    loader = DataLoader(Seeded(ds), batch_size=cfg.batch_size, sampler=order,
                        **_loader_options(cfg), **collate)
    return loader, order
