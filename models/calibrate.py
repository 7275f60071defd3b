"""``ogm-calibrate``: fit a checkpoint's probability calibration on validation drives.

    ogm-calibrate CKPT --data /work/data/val256 --out runs/default/calibrated.pt
    ogm-calibrate streaming EXPORT --sim-root VAL_DRIVES --out streaming_offset.json

Runs the model over every segment of ``--data`` exactly as ``ogm-eval`` does (full grids,
``tau_i = t0_index + 1``), fits the per-step Platt scaling of :mod:`ogm_infer.calibration` on the
visible cells of the prediction frames, and writes a copy of the checkpoint whose metadata
carries it (``calibration``). ``ogm-export`` puts it into the graphs' metadata, the runtime
applies it to the probabilities it returns, and ``ogm-eval`` scores the checkpoint twice: raw
(the paper's decision) and calibrated. Fit on validation drives, never on the test drives.

``ogm-calibrate streaming`` fits the other output map, a rolling export's streaming offset, on
validation drives run through the runtime (:mod:`ogm_models.streaming_offset`), for
``ogm-export --streaming-offset``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ogm_infer.calibration import CalibrationFit

from .checkpoint import save_checkpoint
from .cli_errors import report_errors
from .dataset import open_dataset
from .evaluate import checked_checkpoint, load_checked_segment, model_predictors


def calibrate(checkpoint: str, data: str, out: str, threads: int | None = None,
              limit: int | None = None, progress: bool = True) -> dict:
    if threads is not None:
        torch.set_num_threads(threads)
    info = open_dataset(data)
    records = info.records[:limit] if limit else info.records
    device = torch.device("cpu")
    ck = checked_checkpoint(checkpoint, info, device, allow_mismatch=False)
    raw = model_predictors(ck, checkpoint, info, device)[0]
    fit = CalibrationFit(ck.config.tau_p)
    for record in tqdm(records, desc="ogm-calibrate", unit="segment", disable=not progress):
        seg = load_checked_segment(info, record)
        t0 = int(seg["t0_index"])
        pred = raw.run(seg["ogm"].astype(np.float32), t0)
        steps = slice(t0 + 1, t0 + 1 + ck.config.tau_p)
        fit.add(pred.probs[t0:], seg["ogm"][steps].astype(bool) & seg["visible"][steps],
                seg["visible"][steps].astype(bool))
    cal = fit.fit(source=f"{info.root} ({len(records)} segments)")
    save_checkpoint(out, ck.model, None, ck.step, {**ck.metadata, "calibration": cal.to_dict()})
    return {"checkpoint": checkpoint, "out": out, "calibration": cal.to_dict(),
            "on_fit_data": {"raw": fit.quality(), "calibrated": fit.quality(cal)}}


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["streaming"]:
        from . import streaming_offset
        return streaming_offset.main(argv[1:])
    p = argparse.ArgumentParser(prog="ogm-calibrate", description=__doc__.split("\n\n")[0],
                                epilog="ogm-calibrate streaming --help: a rolling export's "
                                       "streaming offset, fitted on validation drives")
    p.add_argument("checkpoint", help="checkpoint written by ogm-train")
    p.add_argument("--data", required=True, help="validation dataset (ogm-prepare), not the test drives")
    p.add_argument("--out", required=True, help="calibrated checkpoint to write")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--limit", type=int, default=None, help="use only the first N segments")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if Path(args.out).resolve() == Path(args.checkpoint).resolve():
        print("ogm-calibrate: error: --out must differ from the checkpoint", file=sys.stderr)
        return 2
    def run() -> int:
        report = calibrate(args.checkpoint, args.data, args.out, args.threads, args.limit,
                           progress=not args.no_progress)
        print(json.dumps(report, indent=1))
        return 0

    return report_errors("ogm-calibrate", run)


if __name__ == "__main__":
    sys.exit(main())
