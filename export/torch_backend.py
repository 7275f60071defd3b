"""The PyTorch backend: runs an export directory's ``checkpoint.pt`` through the very wrapper
modules that were exported, behind the runtime's backend interface (parity checks, and the
"PyTorch eager" column of the benchmarks).

Registered under the ``ogm_infer.backends`` entry-point group as ``torch`` (pyproject.toml), so
the runtime finds it by name without importing the torch side itself.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ogm_infer.backends import SessionConfig, describe_graphs, fp32_only
from ogm_infer.export_format import CHECKPOINT, ExportFormatError

from .wrappers import step_wrappers_from_checkpoint


class TorchBackend:
    """PyTorch eager on the checkpoint shipped in the export directory (``ogm-export`` copies it)."""

    name = "torch"

    def __init__(self, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> None:
        self.precision = fp32_only(self.name, cfg)
        ckpt = export_dir / CHECKPOINT
        if not ckpt.is_file():
            raise ExportFormatError(f"{ckpt}: the torch backend needs the checkpoint copied by ogm-export")
        torch.set_num_threads(cfg.intra_op_threads)
        self.wrappers = step_wrappers_from_checkpoint(ckpt)
        self.props, self.io = describe_graphs(export_dir, graphs)
        missing = set(graphs) - set(self.wrappers)
        if missing:
            raise ExportFormatError(f"{ckpt}: the checkpoint has no step module for {sorted(missing)}")

    def run(self, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        inputs, outputs = self.io[graph]
        with torch.inference_mode():
            out = self.wrappers[graph](*(torch.from_numpy(np.ascontiguousarray(feeds[n]))
                                         for n in inputs))
        return {n: t.numpy() for n, t in zip(outputs, out)}
