"""Milliseconds per predicted frame through onnxruntime, for export directories (Table 2's t/f).

    ogm-bench rollout --data /work/data/test128 EXPORT_DIR [EXPORT_DIR ...] --threads 1

Per export: the runtime's exact rollout (``ogm_infer.step_loop.rollout_exact``: tau_i observed
steps and tau_p - 1 fed-back steps, motion features included, as ``ogm-eval``'s t/f) on the first
segments of a prepared dataset, batch 1, after one untimed warm-up; the time divided by the
tau_i + tau_p - 1 output frames. Prints one JSON line per export (median and p95 over segments).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from ogm_infer.backends import SessionConfig
from ogm_infer.cpu_features import CpuFeatures
from ogm_infer.exported_model import ExportedModel
from ogm_datasets.segments import read_dataset_manifest, read_segment
from ogm_infer.step_loop import rollout_exact


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="ogm-bench rollout", description=__doc__.split("\n\n")[0])
    ap.add_argument("exports", nargs="+", type=Path)
    ap.add_argument("--data", type=Path, required=True, help="prepared dataset (ogm-prepare)")
    ap.add_argument("--segments", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    cv2.setNumThreads(args.threads)
    manifest = read_dataset_manifest(args.data)
    files = [args.data / s["file"] for s in manifest["segments"][: args.segments]]
    for export in args.exports:
        model = ExportedModel.load(str(export), session=SessionConfig(intra_op_threads=args.threads))
        tau_i = model.metadata.tau_i
        frames = tau_i + model.metadata.tau_p - 1
        times = []
        for i, f in enumerate([files[0], *files]):
            seg = read_segment(f)
            x = seg["ogm"][:tau_i].astype(np.float32)[None]
            start = time.perf_counter()
            rollout_exact(model, x)
            if i:  # the first run warms up
                times.append((time.perf_counter() - start) / frames * 1e3)
        print(json.dumps({"export": str(export), "threads": args.threads,
                          "cpu": CpuFeatures.detect().describe(),
                          "ms_per_frame_median": float(np.median(times)),
                          "ms_per_frame_p95": float(np.percentile(times, 95)),
                          "segments": len(times)}))

