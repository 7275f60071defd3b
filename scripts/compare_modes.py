"""Accuracy of the incremental state mode against exact, on the real sample and simulated drives.

    python scripts/compare_modes.py --model-dir DIR [--kitti-root ROOT] [--sim-seeds 1 2]
                                    [--reanchor 0 5 2] [--frames 60]

Every drive is replayed through ``exact`` and through ``incremental`` with each ``--reanchor``
period (0 = never re-anchor), scored like ``ogm-predict`` (the same ``replay``: forecasts
against the later observed grids, pooled over the predicted steps). Printed per drive and mode:
%TP, %TN, S100, NLL and Brier on all visible cells, %TP on dynamic cells, the mean and max
absolute probability difference to the exact forecast of the same scan, and the median
latency per scan. Prints figures; not a test.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ogm_infer.evaluation.replay import demo_drive, replay
from ogm_infer.data.kitti import KittiDrive
from ogm_infer.evaluation.metrics import summarize
from ogm_infer.predictor import Forecast, StreamConfig, StreamingPredictor
from ogm_infer.data.segments import DriveGrids

REPO = Path(__file__).resolve().parents[1]


def paired_forecasts(drive: KittiDrive, a: StreamingPredictor, b: StreamingPredictor,
                     frames: int) -> Iterator[tuple[Forecast, Forecast]]:
    """Both streams fed the same grids (built once, with ``a``'s preprocessing), scan by scan;
    yields their two forecasts of every scan that gives one."""
    grids = DriveGrids(drive, a.spec, a.model.preprocess)
    for j in range(frames):
        frame = grids.grids(range(j, j + 1))[0]
        t = float(drive.timestamps[j])
        fa = a.push_grid(frame, grids.poses[j], t).forecast
        fb = b.push_grid(frame, grids.poses[j], t).forecast
        if fa is not None:
            yield fa, fb


def prob_difference(drive: KittiDrive, base: StreamingPredictor, cfg: StreamConfig,
                    frames: int) -> tuple[float, float]:
    """Mean and max |p_mode - p_exact| of the raw output over every forecast, scan by scan."""
    d = np.stack([np.abs(a.raw_probs - b.raw_probs) for a, b in paired_forecasts(
        drive, base.new_stream(StreamConfig()), base.new_stream(cfg), frames)])
    return float(d.mean()), float(d.max())


def _v(m: dict, region: str, name: str) -> str:
    x = m["regions"][region]["prediction"][name]["value"]
    return "  n/a " if x is None else f"{x:6.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir", default=None)
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "data" / "kitti_raw")
    ap.add_argument("--sim-seeds", type=int, nargs="*", default=[1])
    ap.add_argument("--frames", type=int, default=60, help="scans per simulated drive")
    ap.add_argument("--reanchor", type=int, nargs="+", default=[0, 5, 2])
    a = ap.parse_args(argv)

    base = StreamingPredictor.from_export_dir(a.model_dir)
    md = base.model.metadata
    print(f"model {base.model.export_dir}: {md.model_kind}/{md.features} "
          f"{md.grid_spec.rows}x{md.grid_spec.cols}; prediction sequence, pooled over forecasts")
    with tempfile.TemporaryDirectory() as tmp:
        drives = [("kitti 0013", KittiDrive.open(a.kitti_root, "2011_09_26", "0013"))]
        drives += [(f"sim seed {s}", KittiDrive(demo_drive(Path(tmp), s, a.frames, True)))
                   for s in a.sim_seeds]
        modes = [("exact", StreamConfig())] + [
            (f"incremental/re{r}" if r else "incremental", StreamConfig(mode="incremental",
                                                                        reanchor_every=r))
            for r in a.reanchor]
        print(f"{'drive':12s} {'mode':18s} {'TP':>6s} {'TN':>6s} {'S100':>6s} {'NLL':>6s} "
              f"{'Brier':>6s} {'dynTP':>6s} {'mean|dp|':>9s} {'max|dp|':>8s} {'ms/scan':>8s}")
        for name, drive in drives:
            for mode, cfg in modes:
                stream = base.new_stream(cfg)
                run = replay(drive, stream, drive.num_frames, progress=False)
                m = summarize(run.scored)
                dmean, dmax = (0.0, 0.0) if mode == "exact" else \
                    prob_difference(drive, base, cfg, drive.num_frames)
                ms = np.median(np.add(run.grid_ms, run.predict_ms))
                print(f"{name:12s} {mode:18s} {_v(m, 'all', 'tp')} {_v(m, 'all', 'tn')} "
                      f"{_v(m, 'all', 's100')} {_v(m, 'all', 'nll')} {_v(m, 'all', 'brier')} "
                      f"{_v(m, 'dynamic', 'tp')} {dmean:9.4f} {dmax:8.3f} {ms:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
