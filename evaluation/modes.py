"""Accuracy of the carried-state mode (streaming) against the same model's exact
mode, paired on the same scans, on simulated drives and the real sample.

    ogm-eval modes --model-dir ROLLING_EXPORT [--model-dir SEGMENT_EXPORT ...]
        [--sim-root ROOT ... | --sim-seeds 1 2 ...] [--frames 64] [--kitti-root ROOT]
        [--long-run ROOT_OF_ONE_LONG_DRIVE] [--out DIR]

Each model runs every mode its formulation allows (``ogm_infer.formulation``): a rolling model
``streaming`` and ``exact``, a segment model ``exact``. Every scan of a drive is pushed into all of a model's streams, so the
modes see the same scans; each forecast whose future lies in the drive is scored like
``ogm-predict`` (prediction frames 11..20 against the later observed grids, model input encoding,
raw output at 0.5). Per mode, pooled over forecasts: %TP, %TN, S100 over the whole grid and
over the objects (drives with object masks: the simulated ones), the dynamic-cell balanced
accuracy (TP + TN) / 2, NLL, and the mean and max |p - p_exact| of the
raw output; and the paired difference to exact with a paired percentile bootstrap over drives
(1000 resamples of whole drives, both modes' counts pooled per resample). The target:
every simulated-drive interval within +-1 point. Every later ``--model-dir``'s modes are also
paired with the first model's exact mode (e.g. a streaming-trained model against the
segment-trained one it was fine-tuned from), on the same scans.

``--baseline`` also scores constant velocity (``ogm_evaluation.baselines``, from the same
segment's last two observed grids, the model's Farneback settings) on exactly the forecasts
the modes are scored on, and pairs every mode with it: the model in its own mode against
constant velocity, like for like, where ``ogm-eval`` compares exact-mode rollouts only.

Each drive is rasterised for the sensor setup it records (a simulated drive's mount, a thinned
drive's lidar; :mod:`ogm_datasets.drive_setup`), in both modes and for the scored futures, as
``ogm-prepare`` built the model's training data; a setup outside the model's sensor limits is
refused (``SetupOutsideLimits``, naming each limit) unless ``--outside-limits REASON`` scores it
anyway, and ``compare_modes.json`` records every drive's setup (``drive_setups``).

``--long-run`` drives one long simulated route (600+ scans) in streaming and exact mode and
reports the streaming-minus-exact gap over the first and the last 100 forecasts (paired, same
scans, bootstrap over forecasts), the carried state's RMS over time, and plots both
(``OUT/long_run_<model>.png``). Steps per scan (mean and max, with the re-anchors' background steps)
are printed for every drive and mode. Prints figures and writes ``OUT/compare_modes.json``;
not a test.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ogm_datasets.drive_setup import drive_sensor_setup
from ogm_datasets.kitti import KittiDrive, find_drives
from ogm_datasets.segments import DriveGrids, build_segment
from ogm_evaluation.metrics import (
    FIELDS,
    REGIONS,
    MetricsConfig,
    SegmentCounts,
    bootstrap,
    evaluate_predictions,
    measures,
)
from ogm_evaluation.baselines import constant_velocity
from ogm_evaluation.replay import demo_drive
from ogm_infer import StreamConfig, StreamingPredictor
from ogm_infer.sensor import EvaluationOverride

REPO = Path(__file__).resolve().parents[1]
# The prediction frames' share of Table 2 (the whole grid's and, on drives with object masks,
# the objects' %TP, %TN and S100), the dynamic cells' balanced accuracy and the NLL.
MEASURES = ("tp", "tn", "s100", "obj_tp", "obj_tn", "obj_s100", "dyn_bal", "nll")
CV = "constant velocity"   # the baseline's row, beside the modes' (``--baseline``)
_F = {n: i for i, n in enumerate(FIELDS)}


@dataclass
class ModeRun:
    """One mode on one drive: per-forecast counts of the prediction frames, |p - p_ref| and the
    share of cells on the other side of 0.5 than the reference's, steps per scan, and the
    carried state's RMS per scan (and its distance to the reference's state)."""

    counts: list[np.ndarray] = field(default_factory=list)        # (R, K) each
    reliability: list[np.ndarray] = field(default_factory=list)
    t0s: list[int] = field(default_factory=list)
    dp_mean: list[float] = field(default_factory=list)
    dp_max: list[float] = field(default_factory=list)
    flips: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    background: list[int] = field(default_factory=list)
    state_rms: list[float] = field(default_factory=list)
    state_drift: list[float] = field(default_factory=list)   # RMS of state - reference state

    def pooled(self, idx: slice | None = None) -> np.ndarray:
        c = self.counts if idx is None else self.counts[idx]
        r = self.reliability if idx is None else self.reliability[idx]
        return np.concatenate([np.sum(c, axis=0).ravel(), np.sum(r, axis=0).ravel()])


def _measures(pooled: np.ndarray, shape: tuple[int, int], rel_shape: tuple[int, ...]) -> np.ndarray:
    """(N, D) pooled rows -> (N, len(MEASURES))."""
    n = int(np.prod(shape))
    c = pooled[:, :n].reshape(-1, *shape)
    rel = pooled[:, n:].reshape(-1, *rel_shape)
    m = measures(c, rel)
    a, o, d = REGIONS.index("all"), REGIONS.index("objects"), REGIONS.index("dynamic")
    return np.stack([m["tp"][:, a], m["tn"][:, a], m["s100"][:, a],
                     m["tp"][:, o], m["tn"][:, o], m["s100"][:, o],
                     0.5 * (m["tp"][:, d] + m["tn"][:, d]), m["nll"][:, a]], axis=1)


def _flat_state(s: StreamingPredictor) -> np.ndarray | None:
    st = s.carried_state()
    return np.concatenate([st[k].ravel() for k in sorted(st)]) if st else None


def run_drive(drive: KittiDrive, streams: dict[str, StreamingPredictor], frames: int,
              metrics: MetricsConfig, track_state: bool = False,
              reference: str = "exact", baseline: bool = False,
              visit: Callable[[dict, dict[str, np.ndarray]], None] | None = None
              ) -> dict[str, ModeRun]:
    """Push every scan of ``drive`` into each stream (``streams[reference]`` the reference) and
    score every forecast whose ``tau_p`` future scans are in the drive; with ``baseline``, also
    constant velocity's forecast from the same observed grids (``runs[CV]``). ``visit(segment,
    forecasts)`` is called with each scored forecast's segment and every stream's output."""
    any_stream = next(iter(streams.values()))
    md = any_stream.model.metadata
    tau_i, tau_p = md.tau_i, md.tau_p
    # The streams' own preprocessing (the drive's setup), so that exact mode's grids, the
    # scored futures and streaming's rasters are the same setup's.
    grids = DriveGrids(drive, any_stream.spec, any_stream.preprocess)
    runs = {name: ModeRun() for name in [*streams, *([CV] if baseline else [])]}
    pending: dict[int, dict[str, np.ndarray]] = {}
    n = min(frames, drive.num_frames)
    for j in range(n):
        frame = grids.grids(range(max(0, j - tau_i - tau_p + 1), j + 1))[-1]
        points = drive.scan(j)
        pose, t = grids.poses[j], float(drive.timestamps[j])
        out, states = {}, {}
        for name, s in streams.items():
            r = s.push(points, pose, t) if not s.mode.needs_grids else s.push_grid(frame, pose, t)
            runs[name].steps.append(r.steps)
            runs[name].background.append(r.background_steps)
            if track_state:
                states[name] = _flat_state(s)
                st = states[name]
                runs[name].state_rms.append(np.nan if st is None else float(np.sqrt(np.mean(st ** 2))))
            if r.forecast is not None:
                out[name] = r.forecast.raw_probs
        for name in states:
            st, ref = states[name], states[reference]
            same = st is not None and ref is not None and st.shape == ref.shape
            runs[name].state_drift.append(float(np.sqrt(np.mean((st - ref) ** 2))) if same else np.nan)
        if out:
            if set(out) != set(streams):
                raise RuntimeError(f"scan {j}: only {sorted(out)} forecast")
            pending[j] = out
        i = j - tau_p
        if i in pending and i - tau_i + 1 >= 0:
            segment = build_segment(grids, i - tau_i + 1, tau_i + tau_p, tau_i - 1)
            fc = pending.pop(i)
            if baseline:
                observed = segment["ogm"][:tau_i].astype(np.float32)
                fc[CV] = constant_velocity(observed, tau_p, md.farneback)[-tau_p:]
            if visit is not None:
                visit(segment, fc)
            for name, probs in fc.items():
                c: SegmentCounts = evaluate_predictions(probs, segment, metrics)
                sel = c.horizon_frames("prediction")
                runs[name].counts.append(c.counts[sel].sum(axis=0))
                runs[name].reliability.append(c.reliability[sel].sum(axis=0))
                runs[name].t0s.append(i)
                d = np.abs(probs - fc[reference])
                runs[name].dp_mean.append(float(d.mean()))
                runs[name].dp_max.append(float(d.max()))
                runs[name].flips.append(float(np.mean((probs >= 0.5) != (fc[reference] >= 0.5))))
    return runs


def paired(per_drive: list[tuple[np.ndarray, np.ndarray]], shape, rel_shape,
           metrics: MetricsConfig) -> list[dict]:
    """Paired bootstrap over drives of ``measure(mode) - measure(exact)``."""
    rows = np.stack([np.concatenate([a, b]) for a, b in per_drive])
    width = rows.shape[1] // 2

    def stat(pooled: np.ndarray) -> np.ndarray:
        return (_measures(pooled[:, :width], shape, rel_shape)
                - _measures(pooled[:, width:], shape, rel_shape))

    return [e.to_dict() for e in bootstrap(rows, stat, metrics)]


def pooled_row(runs: list[ModeRun], shape, rel_shape) -> dict:
    """Every measure over ``runs`` (drives of one mode) pooled, with |p - p_ref|, the share of
    cells crossing 0.5 against the reference, and the number of forecasts."""
    pooled = np.sum([r.pooled() for r in runs], axis=0)[None]
    # None where a measure has no cells (objects on a drive without masks).
    row = {m: (float(v) if np.isfinite(v) else None)
           for m, v in zip(MEASURES, _measures(pooled, shape, rel_shape)[0])}
    row["dp_mean"] = float(np.mean([np.mean(r.dp_mean) for r in runs]))
    row["dp_max"] = float(np.max([np.max(r.dp_max) for r in runs]))
    row["crossed_0.5"] = float(np.mean([np.mean(r.flips) for r in runs]))
    row["forecasts"] = int(sum(len(r.t0s) for r in runs))
    return row


def paired_with(runs: list[ModeRun], reference: list[ModeRun], metrics: MetricsConfig) -> dict:
    """Each measure of ``runs`` minus ``reference`` (the same drives, in order), paired."""
    ref = reference[0]
    return dict(zip(MEASURES, paired([(r.pooled(), x.pooled()) for r, x in zip(runs, reference)],
                                     ref.counts[0].shape, ref.reliability[0].shape, metrics)))


def streams_for(base: StreamingPredictor, drive: KittiDrive | None = None,
                override: EvaluationOverride | None = None) -> dict[str, StreamingPredictor]:
    """Every mode's stream over ``base``'s model, building grids for ``drive``'s recorded
    setup (the model's own for a drive that records none)."""
    own = base.model.preprocess.sensor_setup()
    setup = own if drive is None else drive_sensor_setup(drive.path, own)
    sensor = None if setup == own else setup
    modes = ["exact"] + (["streaming"] if "streaming" in base.model.metadata.formulation.modes
                         else [])
    return {m: base.new_stream(StreamConfig(mode=m), sensor=sensor, override=override)
            for m in modes}


def setup_entry(stream: StreamingPredictor) -> dict:
    """What ``compare_modes.json`` records of a drive's setup."""
    report = stream.setup_report()
    setup = report["setup"]
    return {"lidar": setup["lidar"]["name"],
            "beams": stream.preprocess.sensor_setup().lidar.beams.count,
            "sensor_height": setup["sensor_height"], "extrinsic": setup["extrinsic"],
            "outside_limits": report["outside_limits"], "override": report["override"]}


def interval_text(e: dict) -> str:
    if e["value"] is None:
        return "   n/a"
    return f"{e['value']:+6.2f} [{e['low']:+6.2f}, {e['high']:+6.2f}]"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-eval modes", description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir", action="append", required=True,
                    help="an export directory; repeat for several models")
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "data" / "kitti_raw")
    ap.add_argument("--sim-root", type=Path, action="append", default=[],
                    help="simulated drives (ogm-prepare synth) to use; repeat to pool several "
                         "roots (one per lidar preset, say) into one paired comparison")
    ap.add_argument("--sim-seeds", type=int, nargs="*", default=[],
                    help="or: demo drives of these seeds (simulated here)")
    ap.add_argument("--frames", type=int, default=64, help="scans per drive")
    ap.add_argument("--baseline", action="store_true",
                    help="also score constant velocity on the same forecasts, paired with each mode")
    ap.add_argument("--long-run", type=Path, help="root holding one long simulated drive")
    ap.add_argument("--outside-limits", metavar="REASON",
                    help="score drives whose setup lies outside the model's sensor limits anyway "
                         "(evaluation only; the reason and what was outside go into the report)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("compare_modes_out"))
    a = ap.parse_args(argv)
    override = EvaluationOverride(a.outside_limits) if a.outside_limits else None
    a.out.mkdir(parents=True, exist_ok=True)
    metrics = MetricsConfig()
    report: dict = {"models": {}}
    with tempfile.TemporaryDirectory() as tmp:
        sim = [(root.name, p) for root in a.sim_root for p in find_drives(root)]
        sim += [("demo", demo_drive(Path(tmp), s, a.frames, False)) for s in a.sim_seeds]
        drives = [(f"sim {root} {p.name.split('_drive_')[-1][:4]}", KittiDrive(p))
                  for root, p in sim]
        kitti = a.kitti_root / "2011_09_26" / "2011_09_26_drive_0013_sync"
        real = KittiDrive(kitti) if kitti.is_dir() else None
        report["drives"] = [label for label, _ in drives] + (["real 0013"] if real else [])
        # Every model takes every drive's setup, or nothing runs: a refusal names its drive
        # before the first is scored, not after an hour of them.
        bases = {m: StreamingPredictor.from_export_dir(m, threads=a.threads)
                 for m in a.model_dir}
        for base in bases.values():
            for drive in [d for _, d in drives] + ([real] if real is not None else []):
                streams_for(base, drive, override)
        reference = None   # the first model's exact mode, per drive
        # With neither drives nor the real sample (a --long-run alone) only the long run runs.
        for model_dir in a.model_dir if drives or real is not None else []:
            base = bases[model_dir]
            md = base.model.metadata
            names = list(streams_for(base)) + ([CV] if a.baseline else [])
            print(f"\nmodel {model_dir}: {md.model_kind}/{md.features} {md.grid_spec.rows}x"
                  f"{md.grid_spec.cols}, formulation {md.formulation.kind}; modes {names}")
            per_drive: dict[str, list[ModeRun]] = {n: [] for n in names}
            real_runs = None
            setups = {}
            for label, drive in drives:
                streams = streams_for(base, drive, override)
                setups[label] = setup_entry(streams["exact"])
                runs = run_drive(drive, streams, a.frames, metrics, baseline=a.baseline)
                for n in names:
                    per_drive[n].append(runs[n])
                setup = setups[label]
                print(f"  {label}: {setup['lidar']} at {setup['sensor_height']:.2f} m, "
                      f"{len(runs['exact'].t0s)} forecasts scored")
            if real is not None:
                streams = streams_for(base, real, override)
                setups["real 0013"] = setup_entry(streams["exact"])
                real_runs = run_drive(real, streams, real.num_frames, metrics,
                                      baseline=a.baseline)
            entry = _summarise(names, per_drive, real_runs, metrics)
            entry["drive_setups"] = setups
            if reference is None:
                reference = (str(model_dir), per_drive["exact"])
            elif reference[1]:
                entry["paired_vs_reference"] = {"reference": reference[0] + " exact", **{
                    n: paired_with(per_drive[n], reference[1], metrics)
                    for n in names if per_drive[n] and n != CV}}   # the baseline is every model's
            report["models"][str(model_dir)] = entry
            _print(entry)
            for n, p in entry.get("paired_vs_reference", {}).items():
                if n != "reference":
                    print(f"  {n:16s} paired {entry['drives']} drives, mode - "
                          f"{entry['paired_vs_reference']['reference']}, 95% CI: "
                          + "; ".join(f"{m} {interval_text(p[m])}" for m in MEASURES))
        if a.long_run is not None:
            report["long_run"] = _long_run(a, metrics, override)
    (a.out / "compare_modes.json").write_text(json.dumps(report, indent=1) + "\n")
    return 0


def _summarise(names, per_drive, real_runs, metrics) -> dict:
    first = per_drive["exact"][0] if per_drive["exact"] else real_runs["exact"]
    shape, rel_shape = first.counts[0].shape, first.reliability[0].shape
    entry: dict = {"drives": len(per_drive["exact"]), "modes": {}}
    for n in names:
        runs = per_drive[n]
        e: dict = {}
        if runs:
            e["sim"] = pooled_row(runs, shape, rel_shape)
            if n != CV:   # the baseline takes no network steps
                steps = np.concatenate([r.steps for r in runs])
                bg = np.concatenate([r.background for r in runs])
                e["steps"] = {"mean": float(steps.mean()), "max": int(steps.max()),
                              "background_mean": float(bg.mean()), "background_max": int(bg.max()),
                              "reanchors": int((bg > 0).sum())}
            if n != "exact":
                e["paired_vs_exact"] = paired_with(runs, per_drive["exact"], metrics)
            if CV in per_drive and n != CV:
                e["paired_vs_baseline"] = paired_with(runs, per_drive[CV], metrics)
        if real_runs is not None:
            e["real"] = pooled_row([real_runs[n]], shape, rel_shape)
        entry["modes"][n] = e
    return entry


def _print(entry: dict) -> None:
    print(f"  {'mode':16s} {'data':5s} {'TP':>6s} {'TN':>6s} {'S100':>6s} {'oTP':>6s} "
          f"{'oTN':>6s} {'oS100':>6s} {'dynBA':>6s} "
          f"{'NLL':>6s} {'mean|dp|':>9s} {'max|dp|':>8s} {'steps mean/max':>15s} {'bg max':>6s}")
    for n, e in entry["modes"].items():
        for data in ("sim", "real"):
            if data not in e:
                continue
            v = e[data]
            st = e.get("steps", {}) if data == "sim" else {}
            steps = f"{st['mean']:.1f}/{st['max']}" if st else ""
            bgm = str(st.get("background_max", "")) if st else ""
            print(f"  {n:16s} {data:5s} " + " ".join("   n/a" if v[m] is None else f"{v[m]:6.2f}"
                                                      for m in MEASURES)
                  + f" {v['dp_mean']:9.4f} {v['dp_max']:8.3f} {steps:>15s} {bgm:>6s}")
        for key, other in (("paired_vs_exact", "exact"), ("paired_vs_baseline", CV)):
            if key in e:
                p = e[key]
                print(f"  {'':16s} paired {entry['drives']} drives, mode - {other}, 95% CI: "
                      + "; ".join(f"{m} {interval_text(p[m])}" for m in MEASURES))


def _long_run(a, metrics: MetricsConfig, override: EvaluationOverride | None) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    [path] = find_drives(a.long_run)
    drive = KittiDrive(path)
    out: dict = {"drive": str(path), "scans": drive.num_frames, "models": {}}
    for model_dir in a.model_dir:
        base = StreamingPredictor.from_export_dir(model_dir, threads=a.threads)
        if "streaming" not in base.model.metadata.formulation.modes:
            continue
        streams = streams_for(base, drive, override)
        runs = run_drive(drive, streams, drive.num_frames, metrics, track_state=True)
        s, x = runs["streaming"], runs["exact"]
        shape, rel_shape = s.counts[0].shape, s.reliability[0].shape
        windows = {}
        for name, idx in (("first_100", slice(0, 100)), ("last_100", slice(-100, None))):
            per_forecast = [(np.concatenate([cs.ravel(), rs.ravel()]),
                             np.concatenate([cx.ravel(), rx.ravel()]))
                            for cs, rs, cx, rx in zip(s.counts[idx], s.reliability[idx],
                                                      x.counts[idx], x.reliability[idx])]
            windows[name] = dict(zip(MEASURES, paired(per_forecast, shape, rel_shape, metrics)))
            windows[name]["dp_mean"] = float(np.mean(s.dp_mean[idx]))
        rms = np.asarray(s.state_rms)
        out["models"][str(model_dir)] = {
            "windows": windows, "state_rms": {"first_100": float(np.nanmean(rms[:100])),
                                              "last_100": float(np.nanmean(rms[-100:])),
                                              "max": float(np.nanmax(rms))},
            "steps": {"mean": float(np.mean(s.steps)), "max": int(np.max(s.steps)),
                      "background_max": int(np.max(s.background)),
                      "reanchors": int((np.asarray(s.background) > 0).sum())}}
        fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
        t0 = np.asarray(s.t0s)
        ax[0].plot(t0, s.dp_mean, lw=0.8)
        ax[0].set_ylabel("mean |p - p_exact|")
        tp = [_measures(np.concatenate([c.ravel(), r.ravel()])[None], shape, rel_shape)[0]
              for c, r in zip(s.counts, s.reliability)]
        tpx = [_measures(np.concatenate([c.ravel(), r.ravel()])[None], shape, rel_shape)[0]
               for c, r in zip(x.counts, x.reliability)]
        ax[1].plot(t0, [v[0] for v in tp], lw=0.8, label="streaming %TP")
        ax[1].plot(t0, [v[0] for v in tpx], lw=0.8, label="exact %TP")
        ax[1].legend()
        ax[2].plot(np.arange(len(rms)), rms, lw=0.8)
        ax[2].set_ylabel("carried state RMS")
        ax[2].set_xlabel("scan")
        fig.suptitle(f"{Path(model_dir).name}: {path.name}, {drive.num_frames} scans")
        fig.tight_layout()
        fig.savefig(a.out / f"long_run_{Path(model_dir).name}.png", dpi=110)
        plt.close(fig)
        w = windows
        print(f"\nlong run {path.name} ({drive.num_frames} scans), {model_dir}: streaming - exact, "
              f"first 100: " + "; ".join(f"{m} {interval_text(w['first_100'][m])}" for m in MEASURES)
              + "\n  last 100: " + "; ".join(f"{m} {interval_text(w['last_100'][m])}" for m in MEASURES)
              + f"\n  state RMS first/last 100 {out['models'][str(model_dir)]['state_rms']}")
    return out

