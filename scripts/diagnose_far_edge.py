"""Where streaming mode's forecasts go wrong that exact mode's do not: false positives and
negatives by distance ahead, per variant of how a rolling frame fills the state of the cells that
enter it. Prints figures and draws ``OUT/far_edge.png``; not a test.

    python scripts/diagnose_far_edge.py [--model default] [--sim-seeds 21 22 23 24]
        [--frames 64] [--blank-steps 10] [--no-exact] [--no-max-age] [--label NAME]
        [--out far_edge_out]
    python scripts/diagnose_far_edge.py --plot-from RUN1/far_edge.json RUN2/far_edge.json --out OUT

In the rolling frame the far edge (row 0, 51.2 m ahead) is where cells enter as the car moves,
with zero state (``ogm_infer.rolling``). In exact mode every cell starts from zero state tau_i
steps back, and cells at the far edge then step on blank input until the car comes near
enough to see them. The variants, pushed the same scans of the same drives:

* ``exact``: the model's exact mode, the reference;
* ``streaming``: the shipped behaviour (zero state shifted in);
* ``streaming, blank fill K``: the state shifted in is the state the model reaches from zero
  after K (``--blank-steps``) steps on blank input (what a cell that exact mode has not yet
  seen holds), the rest unchanged;
* ``streaming, max_age 5``: re-anchors three times as often.

Per variant, pooled over every forecast's prediction frames: the false-positive rate
(predicted occupied among visible free cells) and false-negative rate by 16-row band (3.2 m at
0.2 m), and %TP / %TN over the whole grid. The far band's rates and %TP / %TN also get 95 %
percentile bootstrap intervals over blocks of 10 consecutive forecasts of one drive. Simulated
drives only: the real sample is not used here, since what this finds may choose the runtime's
fill.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from ogm_infer.stream import track as track_module
from ogm_infer.allocator import keep_freed_memory
from ogm_datasets.kitti import KittiDrive
from ogm_datasets.segments import DriveGrids, build_segment
from ogm_evaluation.metrics import bootstrap
from ogm_evaluation.replay import demo_drive
from ogm_infer.exported_model import resolve_export_dir
from ogm_infer import StreamConfig, StreamingPredictor
from ogm_infer.rolling import shift_state

BAND = 16
BLOCK = 10   # forecasts per bootstrap block (1 s of scans)


def blank_state(stream: StreamingPredictor, steps: int) -> dict[str, np.ndarray]:
    """The state after ``steps`` steps on an all-blank grid from zero state (features zero)."""
    model = stream.model
    H, W = model.spec.shape
    grid = np.zeros((1, H, W), np.float32)
    feats = None if model.metadata.features == "none" else np.zeros((1, 2, H, W), np.float32)
    state = model.zero_state(1)
    for _ in range(steps):
        state = model.step(grid, feats, state).state
    return state


def filled_shift(blank: dict[str, np.ndarray]):
    """``shift_state`` that fills the cells shifted in from ``blank`` instead of zeros."""
    def shift(state, grid_shape, rows, cols):
        out = shift_state(state, grid_shape, rows, cols)
        inside = shift_state({k: np.ones_like(v) for k, v in state.items()}, grid_shape, rows, cols)
        for k in out:
            entered = inside[k] == 0
            out[k][entered] = blank[k][entered]
        return out
    return shift


class _Tally:
    """Counts per 16-row band, kept per block of ``BLOCK`` consecutive forecasts of one drive:
    consecutive forecasts share most of their future frames, so a block, not a forecast, is
    the unit the bootstrap resamples."""

    def __init__(self, rows: int) -> None:
        self.rows = rows
        self.blocks: dict[tuple[int, int], np.ndarray] = {}   # (4, bands): fp, free, fn, occ

    def add(self, probs: np.ndarray, occupied: np.ndarray, visible: np.ndarray,
            block: tuple[int, int]) -> None:
        pred = probs >= 0.5
        bands = lambda m: m.reshape(m.shape[0], -1, BAND, m.shape[-1]).sum(axis=(0, 2, 3))  # noqa: E731
        counts = self.blocks.setdefault(block, np.zeros((4, self.rows // BAND)))
        counts += np.stack([bands(pred & ~occupied & visible), bands(~occupied & visible),
                            bands(~pred & occupied & visible), bands(occupied & visible)])

    def summary(self) -> dict:
        per_block = np.stack(list(self.blocks.values()))
        fp, free, fn, occ = per_block.sum(axis=0)
        # Far band (the first, row 0 side), then the whole grid: fp, free, fn, occ each.
        additive = np.concatenate([per_block[:, :, 0], per_block.sum(axis=2)], axis=1)

        def rates(s: np.ndarray) -> np.ndarray:
            with np.errstate(invalid="ignore", divide="ignore"):
                return 100 * np.stack([s[:, 0] / s[:, 1], s[:, 2] / s[:, 3],
                                       1 - s[:, 6] / s[:, 7], 1 - s[:, 4] / s[:, 5]], axis=1)
        far_fp, far_fn, tp, tn = (e.to_dict() for e in bootstrap(additive, rates))
        return {"fp_rate": (fp / np.maximum(free, 1)).tolist(),
                "fn_rate": (fn / np.maximum(occ, 1)).tolist(),
                "tp": tp["value"], "tn": tn["value"], "blocks": len(per_block),
                "intervals": {"far_band_fp": far_fp, "far_band_fn": far_fn, "tp": tp, "tn": tn}}


def run(drive: KittiDrive, streams: dict[str, StreamingPredictor], fills: dict, frames: int,
        tallies: dict[str, _Tally], drive_id: int) -> None:
    any_stream = next(iter(streams.values()))
    md = any_stream.model.metadata
    grids = DriveGrids(drive, any_stream.spec, any_stream.model.preprocess)
    pending: dict[int, dict[str, np.ndarray]] = {}
    original = track_module.shift_state
    for j in range(min(frames, drive.num_frames)):
        points, pose, t = drive.scan(j), grids.poses[j], float(drive.timestamps[j])
        out = {}
        for name, s in streams.items():
            track_module.shift_state = fills.get(name, original)
            try:
                r = s.push(points, pose, t)
            finally:
                track_module.shift_state = original
            if r.forecast is not None:
                out[name] = r.forecast.raw_probs
        if out:
            pending[j] = out
        i = j - md.tau_p
        if i in pending and i - md.tau_i + 1 >= 0:
            seg = build_segment(grids, i - md.tau_i + 1, md.tau_i + md.tau_p, md.tau_i - 1)
            occ, vis = seg["ogm"][md.tau_i:].astype(bool), seg["visible"][md.tau_i:]
            for name, probs in pending.pop(i).items():
                tallies[name].add(probs, occ, vis, (drive_id, i // BLOCK))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--sim-seeds", type=int, nargs="+", default=[21, 22, 23, 24])
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--blank-steps", type=int, nargs="*", default=[10],
                    help="one blank-fill variant per count of blank steps (none: no such variant)")
    ap.add_argument("--no-exact", action="store_true", help="skip exact mode (the slowest)")
    ap.add_argument("--no-max-age", action="store_true", help="skip the max_age 5 variant")
    ap.add_argument("--label", default="",
                    help="prefix of every variant's name, to tell models apart under --plot-from")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("far_edge_out"))
    ap.add_argument("--plot-from", type=Path, nargs="+",
                    help="only redraw OUT/far_edge.png from earlier runs' far_edge.json, merged")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.plot_from:
        merged: dict = {}
        for path in a.plot_from:
            merged.update(json.loads(path.read_text()))
        metres = np.asarray(merged.pop("metres"))
        _plot(metres, merged, a.out / "far_edge.png")
        return 0
    keep_freed_memory()
    base = StreamingPredictor.from_export_dir(str(resolve_export_dir(a.model)), threads=a.threads)
    rolling = base.model.metadata.formulation.rolling
    fills = {f"streaming, blank fill {k}": filled_shift(blank_state(base, k))
             for k in a.blank_steps}
    names = (["exact"] * (not a.no_exact) + ["streaming"] + list(fills)
             + ["streaming, max_age 5"] * (not a.no_max_age))
    tallies = {n: _Tally(base.spec.rows) for n in names}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in a.sim_seeds:
            drive = KittiDrive(demo_drive(Path(tmp), seed, a.frames))
            # Re-anchors in slices (no worker): the patched shift must not reach another stream.
            streams = {n: base.new_stream(StreamConfig(mode="exact") if n == "exact" else
                                          StreamConfig(mode="streaming", reanchor_async=False))
                       for n in names}
            if "streaming, max_age 5" in streams:
                # max_age lives in the model's formulation: this stream's mode gets a copy.
                streams["streaming, max_age 5"].mode.rolling = replace(rolling, max_age=5)
            run(drive, streams, fills, a.frames, tallies, seed)
            print(f"seed {seed}: done")
    report = {a.label + n: t.summary() for n, t in tallies.items()}
    metres = base.spec.x_max - (np.arange(base.spec.rows // BAND) + 0.5) * BAND * base.spec.resolution
    print(f"\n{'band ahead (m)':>16s} " + " ".join(f"{m:6.1f}" for m in metres))
    for n, r in report.items():
        print(f"{n + ' FP %':>28s} " + " ".join(f"{100 * v:6.2f}" for v in r["fp_rate"]))
    for n, r in report.items():
        print(f"{n + ' FN %':>28s} " + " ".join(f"{100 * v:6.1f}" for v in r["fn_rate"]))
    print(f"\n95 % intervals: percentile bootstrap over blocks of {BLOCK} consecutive forecasts")
    for n, r in report.items():
        iv = r["intervals"]
        cell = lambda e: f"{e['value']:5.1f} [{e['low']:5.1f}, {e['high']:5.1f}]"  # noqa: E731
        print(f"{n:28s} far-band FP {cell(iv['far_band_fp'])}  FN {cell(iv['far_band_fn'])}  "
              f"%TP {cell(iv['tp'])}  %TN {cell(iv['tn'])}  ({r['blocks']} blocks)")
    (a.out / "far_edge.json").write_text(json.dumps({"metres": metres.tolist(), **report}, indent=1))
    _plot(metres, report, a.out / "far_edge.png")
    return 0


def _plot(metres, report, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for n, r in report.items():
        n = f"{n} (%TP {r['tp']:.1f}, %TN {r['tn']:.1f})"
        axes[0].plot(metres, 100 * np.asarray(r["fp_rate"]), marker="o", ms=3, label=n)
        axes[1].plot(metres, 100 * np.asarray(r["fn_rate"]), marker="o", ms=3, label=n)
    axes[0].set_ylabel("false positives, % of visible free cells")
    axes[1].set_ylabel("false negatives, % of visible occupied cells")
    for ax in axes:
        ax.set_xlabel("distance ahead of the sensor (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Prediction frames, pooled over forecasts: where streaming departs from exact")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
