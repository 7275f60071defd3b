"""Segments written by ``ogm-prepare`` as PyTorch datasets (format: ``ogm_datasets.segments`` and
docs/ARCHITECTURE.md), and the whole-drive streams of the rolling formulation
(``ogm_datasets.streams``, :class:`StreamDataset`).

Training uses random crops (the networks are fully convolutional; a crop side must be a
multiple of 4, the encoder's downsampling, and the same window is cut from every frame of a
segment so that motion stays consistent); validation uses full grids. The validation split is
the last ``val_fraction`` of each drive's segments in time order, and training segments whose
frames overlap a validation segment of the same drive are dropped, so no frame is in both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from ogm_datasets.segments import DatasetError, SegmentRecord, read_dataset_manifest, read_segment
from ogm_datasets.streams import KIND as STREAMS_KIND
from ogm_datasets.streams import StreamRecord, read_stream
from ogm_infer.features import FarnebackParams
from ogm_infer.formulation import Formulation
from ogm_infer.geometry import GridSpec

from .config import DOWNSAMPLE
from .rollout import observed_features
from .streaming import StreamSample, droppable


@dataclass(frozen=True)
class DatasetInfo:
    """What a trained model must remember of its dataset (copied into checkpoints)."""

    root: Path
    manifest: dict[str, Any]

    @property
    def records(self) -> list[SegmentRecord]:
        return [SegmentRecord.from_dict(d) for d in self.manifest.get("segments", [])]

    @property
    def grid_shape(self) -> tuple[int, int]:
        spec = self.manifest["grid_spec"]
        return int(spec["rows"]), int(spec["cols"])

    @property
    def farneback(self) -> FarnebackParams:
        return FarnebackParams.from_dict(self.manifest["farneback"])

    @property
    def segment_length(self) -> int:
        return int(self.manifest["segment_length"])

    def preprocessing(self) -> dict[str, Any]:
        """grid_spec, preprocess and farneback: what the exported model and runtime need."""
        return {k: self.manifest[k] for k in ("grid_spec", "preprocess", "farneback")}


def open_dataset(root: str | Path) -> DatasetInfo:
    root = Path(root)
    manifest = read_dataset_manifest(root)
    for key in ("grid_spec", "preprocess", "farneback", "segment_length", "segments"):
        if key not in manifest:
            raise DatasetError(f"{root / 'manifest.json'}: lacks {key!r}")
    if not manifest["segments"]:
        raise DatasetError(f"{root / 'manifest.json'}: lists no segments")
    return DatasetInfo(root, manifest)


def spread_grids(info: DatasetInfo, count: int) -> np.ndarray:
    """The model-input grids ``(count, T, H, W)`` float32 of ``count`` segments spread evenly over
    the dataset (int8 calibration, quick checks)."""
    records = info.records
    picks = np.unique(np.linspace(0, len(records) - 1, min(count, len(records))).round().astype(int))
    return np.stack([read_segment(info.root / records[i].file)["ogm"].astype(np.float32)
                     for i in picks])


def split_records(records: list[SegmentRecord], val_fraction: float,
                  segment_length: int) -> tuple[list[SegmentRecord], list[SegmentRecord]]:
    """``(train, val)``: per drive, the last ``val_fraction`` of segments (at least one overall
    when ``val_fraction > 0`` and there are two or more) go to validation; training segments
    sharing frames with them are dropped."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    by_drive: dict[str, list[SegmentRecord]] = {}
    for r in records:
        by_drive.setdefault(r.drive, []).append(r)
    for segs in by_drive.values():
        segs.sort(key=lambda r: r.start_frame)
    n_val = {d: int(math.floor(val_fraction * len(s) + 0.5)) for d, s in by_drive.items()}
    if val_fraction > 0 and len(records) >= 2 and sum(n_val.values()) == 0:
        n_val[max(by_drive, key=lambda d: len(by_drive[d]))] = 1
    train, val = [], []
    for d, segs in by_drive.items():
        v = segs[len(segs) - n_val[d]:] if n_val[d] else []
        first_val = min((r.start_frame for r in v), default=None)
        val += v
        train += [r for r in segs[:len(segs) - n_val[d]]
                  if first_val is None or r.start_frame + segment_length <= first_val]
    return train, val


class SegmentDataset(Dataset):
    """Items are dicts of ``grids`` ``(T, H, W)`` float32 (``ogm``, the model input encoding),
    ``visible`` ``(T, H, W)`` float32 and ``index``. ``crop=(rows, cols)`` cuts one random
    window per item, drawn from the generator :meth:`item` is given (torch's global one when
    indexed; training draws each item from its own, ``ogm_models.train_order``).
    ``features`` (a motion-feature kind other than "none") adds ``features`` ``(tau_i, 2, H, W)``,
    the init-phase steps' motion features (:func:`ogm_models.rollout.observed_features`), so that
    DataLoader workers compute them while the model trains."""

    def __init__(self, root: str | Path, records: list[SegmentRecord],
                 crop: tuple[int, int] | None = None, features: str = "none", tau_i: int = 10,
                 farneback: FarnebackParams = FarnebackParams()) -> None:
        self.features, self.tau_i, self.farneback = features, int(tau_i), farneback
        self.root = Path(root)
        self.records = list(records)
        if crop is not None:
            crop = (int(crop[0]), int(crop[1]))
            if min(crop) <= 0 or crop[0] % DOWNSAMPLE or crop[1] % DOWNSAMPLE:
                raise ValueError(f"crop sides must be positive multiples of {DOWNSAMPLE}, got {crop}")
        self.crop = crop

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.item(index)

    def item(self, index: int, generator: torch.Generator | None = None) -> dict[str, Any]:
        path = self.root / self.records[index].file
        seg = read_segment(path)
        ogm, visible = seg["ogm"], seg["visible"]
        if self.crop is not None:
            rows, cols = ogm.shape[1:]
            cr, cc = self.crop
            if cr > rows or cc > cols:
                raise DatasetError(f"{path}: crop {cr}x{cc} larger than the {rows}x{cols} grid")
            r0 = int(torch.randint(0, rows - cr + 1, (), generator=generator))
            c0 = int(torch.randint(0, cols - cc + 1, (), generator=generator))
            ogm = ogm[:, r0:r0 + cr, c0:c0 + cc]
            visible = visible[:, r0:r0 + cr, c0:c0 + cc]
        grids = np.ascontiguousarray(ogm, dtype=np.float32)
        item = {"grids": torch.from_numpy(grids),
                "visible": torch.from_numpy(np.ascontiguousarray(visible, dtype=np.float32)),
                "index": index}
        feats = observed_features(self.features, grids, self.tau_i, self.farneback)
        if feats is not None:
            item["features"] = torch.from_numpy(feats)
        return item


# --- whole-drive streams (the rolling formulation) -----------------------------------------------

@dataclass(frozen=True)
class StreamDatasetInfo:
    """A streams dataset (``ogm-prepare streams``): what training and its checkpoints need."""

    root: Path
    manifest: dict[str, Any]

    @property
    def records(self) -> list[StreamRecord]:
        return [StreamRecord.from_dict(d) for d in self.manifest["streams"]]

    @property
    def grid_spec(self) -> GridSpec:
        return GridSpec.from_dict(self.manifest["grid_spec"])

    @property
    def grid_shape(self) -> tuple[int, int]:
        return self.grid_spec.shape

    @property
    def farneback(self) -> FarnebackParams:
        return FarnebackParams.from_dict(self.manifest["farneback"])

    @property
    def formulation(self) -> Formulation:
        return Formulation.from_dict(self.manifest["formulation"])

    @property
    def stream_length(self) -> int:
        return int(self.manifest["stream_length"])

    def preprocessing(self) -> dict[str, Any]:
        """grid_spec, preprocess, farneback and the formulation: what the export records."""
        return {k: self.manifest[k] for k in ("grid_spec", "preprocess", "farneback", "formulation")}


def is_stream_dataset(root: str | Path) -> bool:
    return read_dataset_manifest(Path(root)).get("kind") == STREAMS_KIND


def open_stream_dataset(root: str | Path) -> StreamDatasetInfo:
    root = Path(root)
    manifest = read_dataset_manifest(root)
    if manifest.get("kind") != STREAMS_KIND:
        raise DatasetError(f"{root / 'manifest.json'}: not a streams dataset (ogm-prepare streams)")
    for key in ("grid_spec", "preprocess", "farneback", "formulation", "tau_i", "tau_p",
                "stream_length", "streams"):
        if key not in manifest:
            raise DatasetError(f"{root / 'manifest.json'}: lacks {key!r}")
    if not manifest["streams"]:
        raise DatasetError(f"{root / 'manifest.json'}: lists no streams")
    return StreamDatasetInfo(root, manifest)


class StreamDataset(Dataset):
    """Items are :class:`~ogm_models.streaming.StreamSample` (collate with ``list``). ``crop``
    cuts one random window (sides and corner multiples of the encoder's stride, so pooling stays
    aligned and every state shift stays whole cells) from every grid of a stream; ``drop_prob``
    drops runs of 1-3 scans (gaps of 2-4 periods) where the stream's frames allow it
    (:func:`~ogm_models.streaming.droppable`), drawn like the crop from the generator
    :meth:`item` is given (torch's global one when indexed). ``far_edge_prob`` is the
    chance that a crop starts at row 0, the far edge, where the rolling frame's new cells enter
    (otherwise the row is uniform like the column)."""

    def __init__(self, info: StreamDatasetInfo, records: list[StreamRecord],
                 crop: tuple[int, int] | None = None, drop_prob: float = 0.0,
                 far_edge_prob: float = 0.0) -> None:
        self.info = info
        self.records = list(records)
        if crop is not None and (min(crop) <= 0 or crop[0] % DOWNSAMPLE or crop[1] % DOWNSAMPLE):
            raise ValueError(f"crop sides must be positive multiples of {DOWNSAMPLE}, got {crop}")
        if not 0.0 <= far_edge_prob <= 1.0:
            raise ValueError(f"far_edge_prob must be a probability, got {far_edge_prob}")
        self.crop = crop
        self.drop_prob = drop_prob
        self.far_edge_prob = far_edge_prob
        m = info.manifest
        self._args = (info.grid_spec, info.formulation, int(m["tau_i"]), int(m["tau_p"]))

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> StreamSample:
        return self.item(index)

    def item(self, index: int, generator: torch.Generator | None = None) -> StreamSample:
        s = read_stream(self.info.root / self.records[index].file, *self._args)
        ogm, visible = s.ogm, s.visible
        if self.crop is not None:
            rows, cols = ogm.shape[1:]
            cr, cc = self.crop
            if cr > rows or cc > cols:
                raise DatasetError(f"crop {cr}x{cc} larger than the {rows}x{cols} grid")
            lattice = ((rows - cr) // DOWNSAMPLE + 1, (cols - cc) // DOWNSAMPLE + 1)
            r0 = DOWNSAMPLE * int(torch.randint(0, lattice[0], (), generator=generator))
            c0 = DOWNSAMPLE * int(torch.randint(0, lattice[1], (), generator=generator))
            edge = self.far_edge_prob
            if edge > 0 and float(torch.rand((), generator=generator)) < edge:
                r0 = 0
            ogm, visible = ogm[:, r0:r0 + cr, c0:c0 + cc], visible[:, r0:r0 + cr, c0:c0 + cc]
        drops: set[int] = set()
        if self.drop_prob > 0:
            for j in range(s.plan.tau_i, len(s.plan.frames) - 4):
                if float(torch.rand((), generator=generator)) < self.drop_prob:
                    run = range(j, j + int(torch.randint(1, 4, (), generator=generator)))
                    if all(droppable(s.plan, k) and k - 1 not in drops for k in run):
                        drops.update(run)
        return StreamSample(s.plan, s.index,
                            torch.from_numpy(np.ascontiguousarray(ogm, dtype=np.float32)),
                            torch.from_numpy(np.ascontiguousarray(visible, dtype=np.float32)),
                            frozenset(drops))
