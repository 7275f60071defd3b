"""Tiny exported models for the runtime and export tests, built once per test session.

Random-weight networks are enough: the tests check plumbing (shapes, state, parity, timing),
not accuracy. At PyTorch's default initialisation a tiny net's output barely depends on its input
(differences near 1e-5, below the parity tolerance), so the weights are scaled by :data:`GAIN`:
outputs then move by tenths when the input grids change, and a 1e-4 comparison means something.
Each export is cached on disk under the session's temporary directory.
"""

from __future__ import annotations

import functools
from pathlib import Path

from ogm_infer.features import FarnebackParams
from ogm_infer.formulation import ROLLING, Formulation
from ogm_infer.geometry import GridSpec
from ogm_infer.scan_to_grid import PreprocessConfig

# 64 x 64 cells of 0.8 m: the paper's 51.2 m x 51.2 m area at a test-friendly size.
SPEC = GridSpec.centered(64, 64, 0.8)
GAIN = 3.0
# The rolling formulation of the tiny streaming export: a 6 degree threshold re-anchors often on
# a turning test drive.
TINY_ROLLING = Formulation.make_rolling(stride_cells=4, reanchor_deg=6.0, reanchor_lag=2)


def tiny_config(kind: str, features: str, rows: int = 64, **model_options):
    from ogm_models.config import ModelConfig
    return ModelConfig(kind=kind, features=features, grid_rows=rows, grid_cols=rows,
                       encoder_channels=(4, 8), core_channels=8, classifier_channels=4,
                       **model_options)


def write_checkpoint(path: Path, kind: str, features: str, spec: GridSpec = SPEC,
                     metadata: dict | None = None, seed: int = 0,
                     formulation: str = "segment", **model_options) -> Path:
    import torch
    from ogm_models.checkpoint import save_checkpoint
    from ogm_models.nets import build_model

    torch.manual_seed(seed)
    model = build_model(tiny_config(kind, features, spec.rows, **model_options))
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(GAIN)
    if metadata is None:
        metadata = {"grid_spec": spec.to_dict(), "preprocess": PreprocessConfig().to_dict(),
                    "farneback": FarnebackParams().to_dict(), "dt": 0.1}
        if formulation == ROLLING:
            metadata["formulation"] = TINY_ROLLING.to_dict()
    return save_checkpoint(path, model, metadata=metadata)


@functools.lru_cache(maxsize=None)
def _export(base: str, kind: str, features: str, formulation: str,
            options: tuple[tuple[str, str], ...], spec: GridSpec = SPEC) -> Path:
    from ogm_export.export import export_checkpoint

    root = Path(base) / "tiny_exports"
    root.mkdir(parents=True, exist_ok=True)
    name = "_".join([kind, features, *(v for _, v in options)] +
                    ([] if spec == SPEC else [f"{spec.rows}x{spec.cols}"]))
    if formulation != "segment":
        # The graphs of a step do not depend on how the state was carried in training: one ONNX
        # export (the slow part) serves both formulations' tests.
        from ogm_export.export import relabel_formulation
        return relabel_formulation(_export(base, kind, features, "segment", options, spec),
                                   root / f"{name}_{formulation}", TINY_ROLLING)
    ckpt = write_checkpoint(root / f"{name}.pt", kind, features, spec, **dict(options))
    return export_checkpoint(ckpt, root / name)


def tiny_export(tmp_path_factory, kind: str = "diff2", features: str = "diff",
                formulation: str = "segment", spec: GridSpec = SPEC, **options: str) -> Path:
    """The export directory of a tiny ``kind``/``features`` model on ``spec`` (default
    :data:`SPEC`), trained (so its metadata says) in ``formulation`` (rolling:
    :data:`TINY_ROLLING`), with the string ``ModelConfig`` options ``options`` (e.g.
    ``fed_back_features="advected"``)."""
    return _export(str(tmp_path_factory.getbasetemp()), kind, features, formulation,
                   tuple(sorted(options.items())), spec)


def with_metadata(src: Path, dst: Path, md) -> Path:
    """A copy of the export ``src`` at ``dst`` whose graphs and manifest carry the metadata
    ``md``, written by the exporter's own metadata writer (checksums updated)."""
    import json
    import shutil

    from ogm_export.export import set_metadata
    from ogm_infer.export_format import MANIFEST, sha256_file

    shutil.copytree(src, dst)
    for g in md.graphs:
        set_metadata(dst / g.file, md, g.name)
    manifest = json.loads((dst / MANIFEST).read_text())
    manifest["metadata"] = md.to_dict()
    manifest["files"] = {f: sha256_file(dst / f) for f in manifest["files"]}
    (dst / MANIFEST).write_text(json.dumps(manifest))
    return dst
