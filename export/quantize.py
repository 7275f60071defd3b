"""An int8 variant of an export: convolutions statically quantised, calibrated on real rollouts.

    python -m ogm_export.quantize FP32_EXPORT --out DIR --segments DATASET [--graphs diff_learner]

onnxruntime's static quantisation in QDQ form, convolutions only (weights int8 per output
channel, activations uint8 per tensor from min/max over the calibration feeds); onnxruntime fuses
each QuantizeLinear/DequantizeLinear pair around a Conv into an int8 convolution at load (VNNI on
CPUs that have it). The ConvLSTM gate arithmetic stays fp32. Calibration feeds are the inputs
every graph actually receives in fp32 rollouts over the dataset's segments (init-phase and fed-
back steps, recurrent state included), sampled evenly.

By default only the Core RNN side (``net`` / ``diff_learner``) is quantised: Diff.2's
full-resolution classifier is dominated by elementwise gate arithmetic and measured no faster in
int8. The output carries ``ogm.precision = int8``; everything else in the metadata is the fp32
export's, so the runtime runs it unchanged.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import (CalibrationDataReader, QuantFormat, QuantType,
                                      quantize_static)
from onnxruntime.quantization.shape_inference import quant_pre_process

from ogm_infer.backends import SessionConfig
from ogm_infer.export_format import MANIFEST, read_export_manifest
from ogm_infer.exported_model import ExportedModel
from ogm_infer.step_loop import rollout_exact
from ogm_models.dataset import DatasetError, open_dataset, spread_grids

from .export import check_graph, set_metadata, write_export_dir
from .metadata import ExportError

MAX_FEEDS = 12   # onnxruntime's min/max calibrator keeps every intermediate output in memory


class _Feeds(CalibrationDataReader):
    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self._it = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)


class _Recorder:
    """A backend wrapper that records what each graph is fed."""

    def __init__(self, backend) -> None:
        self.backend, self.feeds = backend, {}
        self.props, self.io = backend.props, backend.io

    def run(self, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        self.feeds.setdefault(graph, []).append({k: v.copy() for k, v in feeds.items()})
        return self.backend.run(graph, feeds)


def calibration_feeds(model: ExportedModel, grids: np.ndarray, limit: int = MAX_FEEDS) -> dict[str, list]:
    """Feeds of every graph over full rollouts of ``grids`` ``(N, T, H, W)``, one sample each,
    ``limit`` per graph spread evenly over steps and segments."""
    rec = _Recorder(model.backend)
    model.backend = rec
    try:
        tau_i = model.metadata.tau_i
        for seq in grids:
            rollout_exact(model, seq[None, :tau_i])
    finally:
        model.backend = rec.backend
    out = {}
    for g, feeds in rec.feeds.items():
        idx = np.unique(np.linspace(0, len(feeds) - 1, min(limit, len(feeds))).round().astype(int))
        out[g] = [feeds[i] for i in idx]
    return out


def quantize_export(src: str | Path, out: str | Path, dataset: Path, graphs: tuple[str, ...] | None = None,
                    segments: int = 2) -> Path:
    src, out = Path(src), Path(out)
    model = ExportedModel.load(src, session=SessionConfig(warmup=False))
    md = model.metadata
    if md.precision != "fp32":
        raise ExportError(f"{src}: already {md.precision}; quantise the fp32 export")
    try:
        grids = spread_grids(open_dataset(dataset), segments)
    except DatasetError as e:
        raise ExportError(f"{dataset}: no segments to calibrate on: {e}") from None
    if grids.shape[2:] != md.grid_spec.shape or grids.shape[1] < md.tau_i + md.tau_p:
        raise ExportError(f"{dataset}: segments {grids.shape[1:]} do not fit the model "
                          f"({md.tau_i + md.tau_p} frames of {md.grid_spec.shape})")
    feeds = calibration_feeds(model, grids[:, :md.tau_i + md.tau_p])
    graphs = graphs or tuple(g.name for g in md.graphs if g.name != "classifier")
    unknown = set(graphs) - {g.name for g in md.graphs}
    if unknown:
        raise ExportError(f"{src}: the model has no graph {sorted(unknown)}")
    qmd = dataclasses.replace(md, precision="int8")
    src_manifest = read_export_manifest(src)

    def fill(tmp: Path) -> None:
        for g in md.graphs:
            dst = tmp / g.file
            if g.name in graphs:
                pre = tmp / f"{g.name}.pre.onnx"
                quant_pre_process(str(src / g.file), str(pre))
                quantize_static(str(pre), str(dst), _Feeds(feeds[g.name]),
                                quant_format=QuantFormat.QDQ, op_types_to_quantize=["Conv"],
                                per_channel=True, activation_type=QuantType.QUInt8,
                                weight_type=QuantType.QInt8)
                pre.unlink()
            else:
                shutil.copyfile(src / g.file, dst)
            set_metadata(dst, qmd, g.name)
            check_graph(dst, g)
        for f in src_manifest["files"]:
            if not f.endswith(".onnx"):
                shutil.copyfile(src / f, tmp / f)

    provenance = dict(src_manifest.get("provenance", {}), quantized_from={
        "export": str(src), "files": src_manifest["files"], "graphs": list(graphs),
        "calibration": {"dataset": str(dataset), "segments": int(len(grids)),
                        "feeds_per_graph": {g: len(v) for g, v in feeds.items()}}})
    exporter = dict(src_manifest.get("exporter", {}), quantization={
        "onnxruntime": ort.__version__, "onnx": onnx.__version__, "format": "QDQ",
        "ops": ["Conv"], "weights": "int8 per channel", "activations": "uint8 per tensor, min/max"})
    return write_export_dir(out, qmd, fill, provenance, exporter)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ogm_export.quantize", description=__doc__.splitlines()[0])
    ap.add_argument("export_dir", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--segments", type=Path, required=True, help="ogm-prepare dataset folder")
    ap.add_argument("--count", type=int, default=2, help="segments to calibrate on")
    ap.add_argument("--graphs", nargs="+", default=None)
    a = ap.parse_args(argv)
    try:
        out = quantize_export(a.export_dir, a.out, a.segments,
                              tuple(a.graphs) if a.graphs else None, a.count)
    except ValueError as e:
        print(f"ogm-export quantize: error: {e}", file=sys.stderr)
        return 2
    print(f"int8 export in {out} ({MANIFEST}: {json.loads((out / MANIFEST).read_text())['provenance']['quantized_from']['graphs']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
