"""A toy dataset of three 32 x 32 segments with known motion, and tiny checkpoints for it, for the
evaluation and calibration tests (the segment format of ``ogm_datasets.segments``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ogm_infer.features import FarnebackParams
from ogm_infer.geometry import GridSpec
from ogm_models.checkpoint import save_checkpoint
from ogm_models.config import ModelConfig
from ogm_models.nets import build_model

T, T0, N = 20, 9, 32
SPEC = GridSpec.centered(N, N, 0.2)


def write_toy_dataset(root: Path, with_objects: bool) -> Path:
    """Three segments: a box moving right at 1 and 2 cells per frame, and a static scene."""
    root.mkdir(parents=True)
    records = []
    for i, speed in enumerate((1, 2, 0)):
        ogm = np.zeros((T, N, N), np.uint8)
        objects = np.zeros((T, N, N), bool)
        for k in range(T):
            c = 2 + speed * k
            ogm[k, 10:14, c:c + 4] = 1
            objects[k, 9:15, c - 1:c + 5] = True
        ogm[:, 25:28, 20:23] = 1
        visible = np.ones((T, N, N), bool)
        visible[:, :, :3] = False
        arrays = {"ogm": ogm * visible, "visible": visible, "poses": np.zeros((T, 3)),
                  "timestamps": np.arange(T) * 0.1, "t0_index": np.int64(T0)}
        if with_objects:
            arrays["objects"] = objects
        name = f"toy_{i:06d}.npz"
        np.savez_compressed(root / name, **arrays)
        records.append({"file": name, "drive": "toy", "start_frame": 20 * i})
    manifest = {"version": 1, "source": {"kind": "test"}, "grid_spec": SPEC.to_dict(),
                "preprocess": {"test": True}, "farneback": FarnebackParams().to_dict(),
                "segment_length": T, "t0_index": T0, "segments": records}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def toy_checkpoint(path: Path, kind: str, features: str, metadata: dict, **options) -> Path:
    cfg = ModelConfig(kind=kind, features=features, grid_rows=N, grid_cols=N, encoder_channels=(4, 4),
                      core_channels=4, core_layers=2, classifier_channels=4, **options)
    return save_checkpoint(path, build_model(cfg), metadata=metadata)


def toy_metadata() -> dict:
    return {"grid_spec": SPEC.to_dict(), "preprocess": {"test": True},
            "farneback": FarnebackParams().to_dict()}
