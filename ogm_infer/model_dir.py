"""Where export directories are found: an explicit path, or the model shipped with the package."""

from __future__ import annotations

from pathlib import Path

from .exported_model import MANIFEST, ExportFormatError

DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "default_model"


def resolve_export_dir(path: str | Path | None = None) -> Path:
    """``path`` as an export directory, or the shipped default (``ogm_infer/default_model``)
    when ``path`` is None."""
    d = DEFAULT_MODEL_DIR if path is None else Path(path)
    if not (d / MANIFEST).is_file():
        what = "the shipped default model" if path is None else "export directory"
        raise ExportFormatError(f"{d}: {what} has no {MANIFEST} (run ogm-export CHECKPOINT --out {d})")
    return d
