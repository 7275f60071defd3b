"""A run's data: its dataset (segments or streams), the training/validation split and the
loaders, and the configuration with the model's grid taken from the dataset.

The training loader draws its samples in :class:`~ogm_models.train_order.EpochSampler`'s order,
each with its own generator, so that a run can stop and resume at any batch exactly. Options of
the segment rollout that the streaming rollout does not have are refused on a streams dataset,
not ignored.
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
from .train_order import EpochSampler, Seeded
from .train_state import DataOrder


@dataclass
class TrainData:
    """``cfg`` is the run's configuration with the model's grid set from the dataset;
    ``train_order`` is the training loader's sampler: the loop sets its position (epoch, batch)
    before each pass."""

    cfg: TrainConfig
    info: DatasetInfo | StreamDatasetInfo
    streams: bool
    train_loader: DataLoader
    val_loader: DataLoader
    train_count: int
    val_count: int
    train_order: EpochSampler

    @property
    def order(self) -> DataOrder:
        o = self.train_order
        return DataOrder(o.samples, o.batch_size, o.world, o.seed)

    def metadata(self) -> dict[str, Any]:
        """What a checkpoint records of the data: the manifest's grid spec, preprocessing and
        Farneback settings (and formulation for streams), the dataset and the split's sizes."""
        return {**self.info.preprocessing(), "dataset": str(self.info.root),
                "train_segments": self.train_count, "val_segments": self.val_count}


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
                     len(train_ds.records), len(val_ds.records), order)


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
