"""``ogm-predict``: run a model on a drive, score its forecasts and draw them.

    ogm-predict [--drive PATH/<date>_drive_<nnnn>_sync | --kitti-root ROOT --drive 0013 [--date D]
                 | --bag BAG [--cloud-topic T --odom-topic T --odom-frame F --sensor-frame F ...]]
                [--model NAME|DIR] [--mode exact|streaming] [--out DIR] [--frames N] [--seed S]
                [--images K] [--gif] [--bag-out BAG_OUT]
                [--sensor-height M --fov-center-deg D --fov-width-deg D]
                [--sensor PRESET | --sensor-metadata OUSTER.json] [--extrinsic X,Y,Z,R,P,Y]
                [--no-camera-crop] [--outside-limits REASON]
                [--backend auto|onnxruntime|openvino] [--realtime [--reanchor idle|worker|slices]]

Without a drive a short simulated drive is generated first (seeded, into
``OUT/sim/seed<S>_<F>frames``, reused by a later run with the same seed and length), so a machine
without data still gets real predictions. ``--model`` takes an export directory or
the name of a shipped model (``default``, ``realtime``); without it ``default`` runs.

The drive is replayed scan by scan through :class:`~ogm_infer.StreamingPredictor`, as a
car would feed it. Each forecast made at ``t0`` whose ``tau_P`` future scans exist in the drive is
scored against the grids observed later: the ``tau_I + tau_P`` frames around ``t0`` are turned
into exactly the segment ``ogm-prepare`` would build (:func:`ogm_datasets.segments.build_segment`:
same grid builder, warped into ``t0``'s frame), the forecast is scored on its prediction frames
with :func:`ogm_evaluation.metrics.evaluate_predictions`, and so is the persistence baseline of the
same observed grids. For a Diff model the compensation of each scored forecast's last init-phase
step (input the observed grid of ``t0``, target the grid observed at ``t0 + 1``) enters the
compensation measure (:func:`ogm_evaluation.metrics.compensation_counts`, ``compensation``
in the report; in streaming mode that compensation was computed in the rolling frame and warped
bilinearly into ``t0``'s frame with the forecast, so the measure is approximate there). A
forecast is not scored when a scan in its window was rejected, the stream
restarted inside it, or the future scans are not ``dt`` apart (the forecast's own timestamps).

The model's raw output (``Forecast.raw_probs``, the paper's class-balanced decision at 0.5) is
what gets scored and drawn; a calibrated model's returned probabilities (``Forecast.probs``) are
scored too, for their NLL, Brier score and ECE (``calibration`` in the report).

A ROS bag (``--bag``: a ROS 2 folder, ``.mcap``, ``.db3`` or ROS 1 ``.bag``) is read by
:class:`ogm_datasets.bags.BagDrive`: ``sensor_msgs/PointCloud2`` scans, the sensor's pose in
the odometry frame from ``tf`` or ``--odom-topic``. Its recorded sensor setup (mounting height,
camera field of view) must match the model's, or be given with ``--sensor-height`` /
``--fov-*-deg`` and accepted by the model's sensor limits. The lidar (``--sensor vlp16``, an
Ouster's ``--sensor-metadata``), its ``--extrinsic`` and ``--no-camera-crop`` complete the setup
(:mod:`ogm_infer.sensor`); a simulated or thinned drive says its own lidar and mount
(:mod:`ogm_datasets.drive_setup`), and so does a bag from Ouster's ROS driver, whose metadata
topic (``--lidar-metadata-topic``, ``/ouster/metadata``) gives the unit's own beam angles; a
lidar named on the command line wins, and ``metrics.json`` (``sensor_setup.lidar``) and the log
say which was used and where it came from. A setup outside the model's limits is refused, naming
the limit and the value, unless ``--outside-limits REASON`` scores it anyway (an
:class:`~ogm_infer.sensor.EvaluationOverride`: ``metrics.json`` ``sensor_setup`` then records
``outside_limits`` and the ``override`` reason). With ``--bag`` (or ``--bag-out``
for any drive) the forecasts are also written as an MCAP bag for Foxglove
(:mod:`ogm_evaluation.forecast_bag`), by default ``OUT/forecast_bag``.

Writes ``OUT/metrics.json`` (:func:`ogm_evaluation.metrics.summarize` of the model and of persistence:
pooled measures over the ``tau_P`` steps with bootstrap intervals over forecasts, per-step values;
latency per scan; for a model of the rolling formulation ``rolling_frame``, %TP by streaming
mode's rolling-frame heading offset from the sensor, :mod:`ogm_evaluation.rolling_frame`),
``OUT/forecast_<frame>.png`` for ``--images`` evenly spaced ``t0`` and prints one summary line. Forecasts of neighbouring ``t0`` share most of their frames, so the bootstrap
intervals (which treat forecasts as independent) are narrower than the truth.

``--realtime`` replays the drive at its recorded rate instead, latest wins, as a sensor would
feed a busy runtime (:mod:`ogm_evaluation.sensor_replay`): ``metrics.json`` then holds per-scan
latency and deadline misses, re-anchor scans apart, the scans the stream refused by error type
(the replay goes on past them), and nothing is scored or drawn.

No torch: only the exported graphs run (``--backend auto``, the default: OpenVINO bf16 where
the CPU has bf16 in hardware, onnxruntime fp32 elsewhere).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Collection, Sequence

import numpy as np
from tqdm import tqdm

from ogm_infer.allocator import keep_freed_memory
from ogm_infer.backends import AUTO, PRECISIONS, SessionConfig
from ogm_infer.config_dict import DictConfig
from ogm_infer.cpu_features import CpuFeatures
from ogm_infer.errors import InputError, OGMError, StreamError
from ogm_infer.exported_model import DEFAULT_MODEL, shipped_models
from ogm_infer.stream import MODES, Forecast, StreamConfig, StreamingPredictor
from ogm_infer.scan_to_grid import GridFrame, SensorSetup
from ogm_infer.sensor import EvaluationOverride
from ogm_datasets.bags import BagDrive, BagTopics, SetupTolerance, resolve_setup
from ogm_datasets.drive_setup import drive_sensor_setup
from ogm_datasets.kitti import KittiDrive, find_drives
from ogm_datasets.prepare_args import add_sensor_arguments, sensor_from_args
from ogm_datasets.segments import DriveGrids, DriveSource, build_segment
from ogm_datasets.sim.drive import SIMULATOR_VERSION, SimConfig, simulate_drive
from ogm_datasets.sim.record import made_with
from .baselines import persistence
from .forecast_bag import ForecastBagConfig, ForecastBagWriter
from .forecast_images import ForecastPicture, write_forecast_images
from .sensor_replay import drive_scans, replay_stream, summary
from .metrics import (REGIONS, MetricsConfig, SegmentCounts, compensation_counts,
                      evaluate_predictions, measures, summarize, summarize_compensation)
from .rolling_frame import FrameOffset, FrameOffsets, summarize_rolling_frame

# --reanchor: StreamConfig's (reanchor_async, reanchor_idle).
REANCHOR = {"idle": (False, True), "worker": (True, False), "slices": (False, False)}
SUMMARY_MEASURES = ("tp", "tn", "s100", "nll", "brier", "ece")
# Timestamps of a forecast's future scans may differ from t0 + k dt by sensor jitter only.
TIMESTAMP_TOLERANCE = 0.5


class PredictError(InputError):
    """Arguments that name no drive, a drive too short to score, or an unusable output folder."""


@dataclass(frozen=True)
class PredictConfig(DictConfig):
    """What one run does, apart from where the drive and the model come from."""

    mode: str | None = None          # None: the model's native mode (its formulation's)
    frames: int | None = None        # replay only the first N scans (simulated: generate N)
    seed: int = 0                    # simulated drive's seed
    sim_frames: int = 60             # length of the simulated demo drive without --frames
    images: int = 3                  # forecast pictures, evenly spaced over the scored t0s
    gif: bool = False
    # Intra-op threads of the one stream: 2, as ogm-bench stream. With one, realtime at 10 Hz
    # missed 10 % of deadlines on a 600-scan drive on the 2-core Zen 5; with two, 0-0.8 %
    # (docs/PERFORMANCE.md, "One stream at a sensor's rate").
    threads: int = 2
    # "auto": OpenVINO bf16 where the CPU has bf16 in hardware, onnxruntime fp32 elsewhere.
    backend: str = AUTO
    precision: str | None = None     # None: fp32 on a named backend, auto with "auto"
    progress: bool = True
    # Push each scan at its recorded time, latest wins (ogm_evaluation.sensor_replay): latency
    # and deadline misses instead of scores.
    realtime: bool = False
    # Where a streaming re-anchor runs: "idle" (between scans), "worker" (a second thread
    # beside the forecasts), "slices" (a share of each push up to the switch). None: idle when
    # scans arrive at their recorded times, the worker when they are pushed back to back (no
    # time passes between them, so a re-anchor left for the idle time would all land on its
    # switch scan).
    reanchor: str | None = None

    def __post_init__(self) -> None:
        if self.frames is not None and self.frames < 1:
            raise PredictError(f"--frames must be at least 1, got {self.frames}")
        if self.sim_frames < 1 or self.images < 0 or self.threads < 1:
            raise PredictError("sim_frames and threads must be positive, images non-negative")
        if self.reanchor is None:   # recorded resolved, so that metrics.json says where it ran
            object.__setattr__(self, "reanchor", "idle" if self.realtime else "worker")
        if self.reanchor not in REANCHOR:
            raise PredictError(f"--reanchor must be one of {sorted(REANCHOR)}, "
                               f"got {self.reanchor!r}")

    def stream_config(self) -> StreamConfig:
        async_, idle = REANCHOR[self.reanchor]
        return StreamConfig(mode=self.mode, reanchor_async=async_, reanchor_idle=idle)

# --- the drive ------------------------------------------------------------------------------------


def kitti_drive_dir(root: Path, drive: str, date: str | None = None) -> Path:
    """The ``<date>_drive_<nnnn>_sync`` folder numbered ``drive`` under a KITTI raw root."""
    try:
        number = int(drive)
    except ValueError:
        raise PredictError(f"--drive with --kitti-root is a drive number such as 0013, got {drive!r}") from None
    found = [p for p in find_drives(root, date) if p.name.endswith(f"_drive_{number:04d}_sync")]
    if not found:
        raise PredictError(f"{root}: no drive {number:04d}" + (f" on {date}" if date else ""))
    if len(found) > 1:
        raise PredictError(f"{root}: drive {number:04d} exists on several dates "
                           f"({', '.join(p.parent.name for p in found)}); pass --date")
    return found[0]


def demo_drive(out_root: Path, seed: int, frames: int, progress: bool = True) -> Path:
    """Drive 1 of ``seed``, ``frames`` scans long, in the KITTI raw layout under
    ``out_root/seed<S>_<F>frames`` (one folder per seed and length, so no stale scans of another
    length mix in); reused when its ``synth.json`` records the same simulator version, seed and
    configuration (a drive cached by an older simulator is simulated again)."""
    cfg = SimConfig(frames=frames)
    root = out_root / f"seed{seed}_{frames}frames"
    drive_dir = root / cfg.date / f"{cfg.date}_drive_0001_sync"
    if made_with(drive_dir, SIMULATOR_VERSION, seed, cfg.to_dict()):
        return drive_dir
    with tqdm(total=frames, desc="simulating a demo drive", unit="scan", disable=not progress) as bar:
        truth = simulate_drive(cfg, seed, 1, root, on_frame=lambda _f: bar.update(1))
    return Path(truth.path)


# --- replay and scoring -------------------------------------------------------------------------

@dataclass
class ScoredForecast:
    """A forecast with the segment it was scored against."""

    t0: int                             # drive frame of t0
    forecast: Forecast
    segment: dict[str, np.ndarray]
    baseline: np.ndarray                # (tau_p, H, W) persistence
    model_counts: SegmentCounts
    baseline_counts: SegmentCounts


@dataclass
class Replay:
    """Everything one pass over a drive produced."""

    frames: int = 0
    forecasts: int = 0
    scored: list[SegmentCounts] = field(default_factory=list)
    baseline_scored: list[SegmentCounts] = field(default_factory=list)
    calibrated_scored: list[SegmentCounts] = field(default_factory=list)
    compensation: list[np.ndarray] = field(default_factory=list)
    frame_offsets: list[FrameOffset] = field(default_factory=list)   # rolling: per scored
    unscored: dict[str, int] = field(default_factory=dict)
    rejected: list[dict[str, Any]] = field(default_factory=list)
    resets: list[dict[str, Any]] = field(default_factory=list)
    grid_ms: list[float] = field(default_factory=list)      # scans that produced a forecast
    predict_ms: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)          # network steps of every push
    background_steps: list[int] = field(default_factory=list)
    pictures: list[ScoredForecast] = field(default_factory=list)


def picture_t0s(num_frames: int, tau_i: int, tau_p: int, count: int) -> set[int]:
    """``count`` evenly spaced t0 frames among those whose whole window lies in the drive."""
    first, last = tau_i - 1, num_frames - tau_p - 1
    if count == 0 or last < first:
        return set()
    return {int(round(x)) for x in np.linspace(first, last, min(count, last - first + 1))}


def replay(drive: DriveSource, predictor: StreamingPredictor, num_frames: int,
           picture_at: Collection[int] = (), metrics: MetricsConfig = MetricsConfig(),
           progress: bool = True,
           on_push: Callable[[int, GridFrame, Forecast | None], None] | None = None) -> Replay:
    """Feed the first ``num_frames`` scans of ``drive`` into ``predictor`` and score every
    forecast whose future lies in the drive (see the module docstring). ``on_push(j, grid,
    forecast)`` sees every scan the stream accepted, with its forecast (None while warming up)."""
    md = predictor.model.metadata
    tau_i, tau_p = md.tau_i, md.tau_p
    length = tau_i + tau_p
    # The segment builder's grid cache doubles as the stream's input: each scan is gridded once,
    # with the model's own preprocessing, and the scored segments see the very same grids.
    grids = DriveGrids(drive, predictor.spec, predictor.preprocess)
    poses, stamps = grids.poses, drive.timestamps
    out = Replay(frames=num_frames)
    pending: dict[int, Forecast] = {}
    rolling = md.formulation.rolling
    frames = None if rolling is None else FrameOffsets(predictor.spec, rolling)
    offsets: dict[int, FrameOffset] = {}
    broken: set[int] = set()     # frames rejected, or where the stream restarted

    def skip(reason: str) -> None:
        out.unscored[reason] = out.unscored.get(reason, 0) + 1

    # Streaming mode rasterises each scan's points into its rolling frame itself (inside push).
    scans = not predictor.mode.needs_grids
    for j in tqdm(range(num_frames), desc=f"ogm-predict {drive.name}", unit="scan",
                  disable=not progress):
        t = time.perf_counter()
        frame = grids.grids(range(max(0, j - length + 1), j + 1))[-1]
        points = drive.scan(j) if scans else None
        grid_ms = 0.0 if scans else 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        try:
            result = (predictor.push(points, poses[j], float(stamps[j])) if scans
                      else predictor.push_grid(frame, poses[j], float(stamps[j])))
        except StreamError as e:
            out.rejected.append({"frame": j, "error": type(e).__name__, "message": str(e)})
            broken.add(j)
        else:
            predict_ms = 1e3 * (time.perf_counter() - t)
            out.steps.append(result.steps)
            out.background_steps.append(result.background_steps)
            if result.reset:
                out.resets.append({"frame": j, "reason": result.reason})
                broken.add(j)
            if frames is not None:
                if result.reset:
                    frames.restart()
                scan_offset = frames.push(poses[j])
                if result.forecast is not None:
                    offsets[j] = scan_offset
            if result.forecast is not None:
                out.forecasts += 1
                out.grid_ms.append(grid_ms)
                out.predict_ms.append(predict_ms)
                pending[j] = result.forecast
            if on_push is not None:
                on_push(j, frame, result.forecast)

        i = j - tau_p  # the forecast whose last target frame just arrived
        fc = pending.pop(i, None)
        offset = offsets.pop(i, None)
        if fc is None:
            continue
        start = i - tau_i + 1
        if start < 0 or any(k in broken for k in range(start + 1, j + 1)):
            skip("scan rejected or stream restarted in the window")
            continue
        if np.max(np.abs(stamps[i + 1:j + 1] - fc.timestamps)) > TIMESTAMP_TOLERANCE * md.dt:
            skip("future scans not dt apart")
            continue
        segment = build_segment(grids, start, length, tau_i - 1)
        observed = segment["ogm"][:tau_i].astype(np.float32)
        baseline = persistence(observed, tau_p)[tau_i - 1:]
        model_counts = evaluate_predictions(fc.raw_probs, segment, metrics)
        baseline_counts = evaluate_predictions(baseline, segment, metrics)
        out.scored.append(model_counts)
        if offset is not None:
            out.frame_offsets.append(offset)
        out.baseline_scored.append(baseline_counts)
        if fc.calibrated:
            out.calibrated_scored.append(evaluate_predictions(fc.probs, segment, metrics))
        if fc.compensation is not None:
            # The forecast's first output comes from step tau_i, the last with an observed input.
            out.compensation.append(compensation_counts(fc.compensation[:1], segment["ogm"],
                                                        segment["visible"], [tau_i]))
        if i in picture_at:
            out.pictures.append(ScoredForecast(i, fc, segment, baseline, model_counts,
                                               baseline_counts))
    for i in pending:  # forecasts made within tau_p of the end: their future is not in the drive
        skip("future beyond the end of the drive")
    return out


# --- the report -----------------------------------------------------------------------------------

def _stats(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p95": None, "mean": None, "n": 0}
    a = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "mean": float(a.mean()), "n": int(len(a))}


def compare(model: dict[str, Any], baseline: dict[str, Any]) -> dict[str, Any]:
    """Per region: every measure of the model and of persistence, pooled over the predicted
    steps (with interval) and per step, plus ``score = %TP + %TN + S100`` (the criterion the
    replay is judged by)."""
    out: dict[str, Any] = {}
    for region in REGIONS:
        m = model["regions"][region]["prediction"]
        if m["cells"] == 0:
            continue
        b = baseline["regions"][region]["prediction"]
        entry: dict[str, Any] = {"cells": m["cells"], "occupied_cells": m["occupied_cells"]}
        for name in SUMMARY_MEASURES:
            entry[name] = {
                "model": m[name], "persistence": b[name],
                "model_per_step": model["per_frame"][region][name],
                "persistence_per_step": baseline["per_frame"][region][name]}
        score = {}
        for who, d in (("model", m), ("persistence", b)):
            parts = [d[k]["value"] for k in ("tp", "tn", "s100")]
            score[who] = None if any(p is None for p in parts) else float(sum(parts))
        entry["score_tp_tn_s100"] = score
        out[region] = entry
    return out


def report(run: Replay, drive: DriveSource, source: str, predictor: StreamingPredictor,
           config: PredictConfig, metrics: MetricsConfig) -> dict[str, Any]:
    md = predictor.model.metadata
    doc: dict[str, Any] = {
        "drive": {"path": str(drive.path), "name": drive.name, "source": source,
                  "frames_in_drive": drive.num_frames, "frames_replayed": run.frames},
        "model": {"export_dir": str(predictor.model.export_dir), "kind": md.model_kind,
                  "features": md.features, "feedback": md.feedback, "tau_i": md.tau_i,
                  "tau_p": md.tau_p, "dt": md.dt, "grid_spec": md.grid_spec.to_dict(),
                  "precision": md.precision},
        # What ran, and what the request resolved to and why (the CPU features it read).
        "backend": {"name": predictor.model.backend.name,
                    "precision": predictor.model.backend.precision,
                    "cpu": CpuFeatures.detect().to_dict(),
                    "choice": predictor.model.backend_choice.to_dict()},
        "config": config.to_dict(),
        "mode": predictor.mode_name,
        "formulation": md.formulation.to_dict(),
        "steps_per_scan": {"caller": _stats(run.steps), "max": max(run.steps, default=None),
                           "background": _stats(run.background_steps),
                           "background_max": max(run.background_steps, default=None)},
        "forecasts": run.forecasts,
        "scored_forecasts": len(run.scored),
        "step_horizons_s": [round(md.dt * (k + 1), 6) for k in range(md.tau_p)],
        "unscored_forecasts": run.unscored,
        "rejected_scans": run.rejected,
        "resets": run.resets,
        "latency_ms": {
            "what": "per scan that produced a forecast, on this machine: scan_to_grid is the grid "
                    "builder, predict the stream's push_grid (warp, features, every step graph); "
                    "in streaming mode predict is the whole push (rasterising the scan into its "
                    "rolling frame included) and scan_to_grid 0",
            "threads": config.threads,
            "scan_to_grid": _stats(run.grid_ms), "predict": _stats(run.predict_ms),
            "total": _stats([a + b for a, b in zip(run.grid_ms, run.predict_ms)])},
    }
    if run.scored:
        model = summarize(run.scored, metrics)
        baseline = summarize(run.baseline_scored, metrics)
        doc["comparison"] = compare(model, baseline)
        doc["model_metrics"] = model
        doc["persistence_metrics"] = baseline
    if run.frame_offsets:
        doc["rolling_frame"] = summarize_rolling_frame(run.scored, run.frame_offsets)
    if run.compensation:
        doc["compensation"] = {
            "what": "mean |compensation| on cells whose occupancy changes from t0 to t0 + 1 (both "
                    "visible) over the same mean on cells that do not change, at the last "
                    "init-phase step of every scored forecast",
            **summarize_compensation(run.compensation, metrics)}
    if run.calibrated_scored:
        cal = summarize(run.calibrated_scored, metrics)
        doc["calibrated_model_metrics"] = cal
        doc["calibration"] = {
            region: {name: {"raw": doc["model_metrics"]["regions"][region]["prediction"][name],
                            "calibrated": cal["regions"][region]["prediction"][name]}
                     for name in ("nll", "brier", "ece")}
            for region in doc["comparison"]}
    return doc


def summary_line(doc: dict[str, Any], out_dir: Path) -> str:
    lat = doc["latency_ms"]["total"]
    parts = [f"ogm-predict: {doc['drive']['name']} ({doc['drive']['source']}), "
             f"{doc['model']['kind']}/{doc['model']['features']} {doc['mode']}: "
             f"{doc['scored_forecasts']} of {doc['forecasts']} forecasts scored"]

    def fmt(x: float | None) -> str:
        return "n/a" if x is None else f"{x:.1f}"

    def fmt3(x: float | None) -> str:
        return "n/a" if x is None else f"{x:.3f}"

    cmp = doc.get("comparison", {})
    if "all" in cmp:
        s = cmp["all"]["score_tp_tn_s100"]
        parts.append(f"all cells TP+TN+S100 model {fmt(s['model'])} vs persistence {fmt(s['persistence'])}")
    if "dynamic" in cmp:
        tp = cmp["dynamic"]["tp"]
        parts.append(f"dynamic %TP model {fmt(tp['model']['value'])} vs persistence "
                     f"{fmt(tp['persistence']['value'])}")
    if "objects" in cmp:
        tp = cmp["objects"]["tp"]
        parts.append(f"objects %TP model {fmt(tp['model']['value'])} vs persistence "
                     f"{fmt(tp['persistence']['value'])}")
    if "compensation" in doc:
        c = doc["compensation"]
        parts.append(f"compensation changed/unchanged {fmt(c['ratio']['value'])} (mean on changed "
                     f"cells {fmt3(c['changed_mean']['value'])})")
    if "rolling_frame" in doc:
        first, *rest = doc["rolling_frame"]["tp_by_heading_offset"]
        turned = [b for b in rest if b["tp"] is not None]
        if first["tp"] is not None and turned:
            n = sum(b["forecasts"] for b in turned)
            parts.append(f"rolling frame %TP {first['tp']:.1f} under 1 deg off the heading "
                         f"({first['forecasts']} forecasts), " + ", ".join(
                             f"{b['tp']:.1f} at {b['heading_deg_min']:g}+" for b in turned)
                         + f" ({n})")
    if "calibration" in doc:
        ece = doc["calibration"]["all"]["ece"]
        parts.append(f"ECE raw {ece['raw']['value']:.3f} -> calibrated {ece['calibrated']['value']:.3f}")
    if lat["n"]:
        parts.append(f"latency median {lat['median']:.1f} ms, p95 {lat['p95']:.1f} ms per scan")
    parts.append(f"-> {out_dir}")
    return "; ".join(parts)


def draw(run: Replay, out_dir: Path, gif: bool) -> list[Path]:
    """The forecast pictures of the chosen t0s."""
    written = []
    for p in run.pictures:
        seg = p.segment
        tau_i = int(seg["t0_index"]) + 1
        title = (f"t0 = frame {p.t0}: %TP over visible cells, model {_pooled_tp(p.model_counts):.1f}"
                 f" / persistence {_pooled_tp(p.baseline_counts):.1f}")
        pic = ForecastPicture(probs=p.forecast.raw_probs, no_evidence=p.forecast.no_evidence,
                              observed=seg["ogm"][tau_i - 1].astype(np.float32),
                              target_occupied=seg["ogm"][tau_i:].astype(bool),
                              target_visible=seg["visible"][tau_i:], baseline=p.baseline,
                              compensation=p.forecast.compensation, title=title)
        written += write_forecast_images(pic, out_dir, f"forecast_{p.t0:06d}", gif=gif)
    return written


def _pooled_tp(c: SegmentCounts) -> float:
    m = measures(c.counts.sum(axis=0), c.reliability.sum(axis=0))
    return float(m["tp"][REGIONS.index("all")])


# --- command line ---------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ogm-predict", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--drive", help="a <date>_drive_<nnnn>_sync folder, or with --kitti-root the "
                                   "drive number (e.g. 0013); without it a simulated drive")
    p.add_argument("--kitti-root", type=Path, help="KITTI raw root holding <date>/<date>_drive_*_sync")
    p.add_argument("--date", help="with --kitti-root: the date folder, when a number is ambiguous")
    p.add_argument("--model", "--model-dir", dest="model", metavar="NAME|DIR",
                   help="export directory, or a shipped model's name "
                        f"({', '.join(shipped_models())}; default {DEFAULT_MODEL})")
    defaults = PredictConfig()
    p.add_argument("--mode", choices=tuple(MODES), default=defaults.mode,
                   help="stream mode (default: the model's, from its formulation)")
    p.add_argument("--out", type=Path, default=Path("ogm-predict-out"),
                   help="output folder (default %(default)s)")
    p.add_argument("--frames", type=int, help="replay only the first N scans (simulated drive: "
                                              f"its length, default {PredictConfig.sim_frames})")
    p.add_argument("--seed", type=int, default=defaults.seed,
                   help="simulated drive's seed (default %(default)s)")
    p.add_argument("--images", type=int, default=defaults.images,
                   help="forecast pictures (default %(default)s)")
    p.add_argument("--gif", action="store_true", help="also an animated GIF per picture (Pillow)")
    p.add_argument("--threads", type=int, default=defaults.threads,
                   help="inference intra-op threads (default %(default)s)")
    p.add_argument("--backend", default=defaults.backend,
                   help="auto (default: OpenVINO bf16 where the CPU has bf16 in hardware, "
                        "onnxruntime fp32 elsewhere), onnxruntime or openvino")
    p.add_argument("--precision", choices=PRECISIONS,
                   help="run-time precision (default: auto with --backend auto, fp32 with a "
                        "named backend)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--realtime", action="store_true",
                   help="push each scan at its recorded time, as a sensor or ros2 bag play "
                        "would; latest wins while the runtime is busy: reports per-scan latency "
                        "and deadline misses (re-anchor scans apart) instead of scores")
    p.add_argument("--reanchor", choices=sorted(REANCHOR), default=None,
                   help="streaming mode: where a re-anchor runs: idle (between scans; the "
                        "default with --realtime), worker (a second thread; the default "
                        "otherwise), slices (a share of each push)")

    bag = p.add_argument_group("ROS bag input (a ROS 2 folder, .mcap, .db3 or ROS 1 .bag)")
    topics = BagTopics()
    bag.add_argument("--bag", type=Path, help="read the drive from this bag instead")
    bag.add_argument("--cloud-topic", default=topics.cloud_topic,
                     help="sensor_msgs/PointCloud2 topic (default: the bag's only one)")
    bag.add_argument("--odom-topic", default=topics.odom_topic,
                     help="nav_msgs/Odometry topic for the pose (default: poses from tf)")
    bag.add_argument("--tf-topic", default=topics.tf_topic, help="default %(default)s")
    bag.add_argument("--tf-static-topic", default=topics.tf_static_topic, help="default %(default)s")
    bag.add_argument("--odom-frame", default=topics.odom_frame,
                     help="fixed frame the sensor's pose is taken in (default %(default)s)")
    bag.add_argument("--sensor-frame", default=topics.sensor_frame,
                     help="the lidar's frame (default: the clouds' header.frame_id)")
    bag.add_argument("--ground-frame", default=topics.ground_frame,
                     help="frame on the road under the car, for the mounting height "
                          "(default %(default)s)")
    bag.add_argument("--camera-info-topic", default=topics.camera_info_topic,
                     help="sensor_msgs/CameraInfo of the camera bounding the grids, for the "
                          "field of view (default: the bag's only one)")
    bag.add_argument("--lidar-metadata-topic", default=topics.lidar_metadata_topic,
                     help="std_msgs/String topic with an Ouster unit's metadata JSON (ouster-ros), "
                          "the lidar used unless --sensor or --sensor-metadata names one "
                          "(default %(default)s; a bag without it records no lidar)")
    bag.add_argument("--bag-out", type=Path,
                     help="write the forecasts as an MCAP bag here (default with --bag: "
                          "OUT/forecast_bag)")

    setup = p.add_argument_group(
        "sensor setup (default: the model's; a bag's recorded setup must match it)")
    setup.add_argument("--sensor-height", type=float, help="lidar above the road, m")
    setup.add_argument("--fov-center-deg", type=float,
                       help="centre of the camera field of view bounding the grids, degrees "
                            "counter-clockwise from the lidar's +x")
    setup.add_argument("--fov-width-deg", type=float, help="width of that field of view, degrees")
    setup.add_argument("--outside-limits", metavar="REASON",
                       help="score a setup outside the model's sensor limits anyway, saying why "
                            "(evaluation only: metrics.json records what lay outside and REASON)")
    add_sensor_arguments(p, height=False)
    return p


def _open_drive(args: argparse.Namespace, config: PredictConfig,
                out_dir: Path) -> tuple[KittiDrive | BagDrive, str]:
    if args.bag is not None:
        if args.drive is not None or args.kitti_root is not None:
            raise PredictError("--bag replaces --drive and --kitti-root; give one of them")
        topics = BagTopics(cloud_topic=args.cloud_topic, odom_topic=args.odom_topic,
                           tf_topic=args.tf_topic, tf_static_topic=args.tf_static_topic,
                           odom_frame=args.odom_frame, sensor_frame=args.sensor_frame,
                           ground_frame=args.ground_frame, camera_info_topic=args.camera_info_topic,
                           lidar_metadata_topic=args.lidar_metadata_topic)
        return BagDrive(args.bag, topics, max_frames=config.frames), "bag"
    if args.kitti_root is not None:
        if args.drive is None:
            raise PredictError("--kitti-root needs --drive NUMBER")
        return KittiDrive(kitti_drive_dir(args.kitti_root, args.drive, args.date)), "kitti"
    if args.drive is not None:
        return KittiDrive(Path(args.drive)), "kitti"
    frames = config.frames or config.sim_frames
    return KittiDrive(demo_drive(out_dir / "sim", config.seed, frames, config.progress)), "simulated"


def run(args: argparse.Namespace) -> int:
    config = PredictConfig(mode=args.mode, frames=args.frames, seed=args.seed, images=args.images,
                           gif=args.gif, threads=args.threads, backend=args.backend,
                           precision=args.precision, progress=not args.no_progress,
                           realtime=args.realtime, reanchor=args.reanchor)
    out_dir: Path = args.out
    if out_dir.exists() and not out_dir.is_dir():
        raise PredictError(f"{out_dir}: --out exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    # Load the model first: a missing model must fail before minutes of simulation.
    loaded = StreamingPredictor.from_export_dir(
        args.model, backend=config.backend, config=config.stream_config(),
        session=SessionConfig(intra_op_threads=config.threads, precision=config.precision))
    print(f"ogm-predict: {loaded.model.backend_choice.summary()}", file=sys.stderr)
    drive, source = _open_drive(args, config, out_dir)
    try:
        return _run(args, config, out_dir, loaded, drive, source)
    finally:
        if isinstance(drive, BagDrive):
            drive.close()


def _drive_setup(args: argparse.Namespace, drive: KittiDrive | BagDrive,
                 base: SensorSetup) -> tuple[SensorSetup, str]:
    """``base`` (the model's setup with the bag's or the command line's height and field of
    view) with the lidar, extrinsic and crop: the command line's, else what a simulated or
    thinned drive or a bag's Ouster metadata records, else the model's; and where the lidar
    came from."""
    named = bool(args.sensor or args.sensor_metadata)
    source = "the model's own"
    if isinstance(drive, KittiDrive):
        recorded = drive_sensor_setup(drive.path, base)
        if recorded.lidar != base.lidar:
            source = "the drive's own record (synth.json or thin.json)"
        base = recorded
    elif not named and (recorded_lidar := drive.recorded_lidar()) is not None:
        base, source = replace(base, lidar=recorded_lidar.lidar), recorded_lidar.source
    if named:
        source = (f"command line --sensor {args.sensor}" if args.sensor
                  else f"command line --sensor-metadata {args.sensor_metadata}")
    return sensor_from_args(args, base), source


def _run(args: argparse.Namespace, config: PredictConfig, out_dir: Path,
         loaded: StreamingPredictor, drive: KittiDrive | BagDrive, source: str) -> int:
    md = loaded.model.metadata
    given = {"sensor_height": args.sensor_height, "fov_center_deg": args.fov_center_deg,
             "fov_width_deg": args.fov_width_deg}
    recorded = drive.recorded_setup() if isinstance(drive, BagDrive) else None
    own = md.preprocess.sensor_setup()
    sensor, setup_report = resolve_setup(own, recorded, given, SetupTolerance())
    setup, lidar_source = _drive_setup(args, drive, sensor if sensor is not None else own)
    print(f"ogm-predict: lidar {setup.lidar.name} ({setup.lidar.beams.count} beams) from "
          f"{lidar_source}", file=sys.stderr)
    sensor = None if setup == own else setup
    # The stream builds its grids for that setup; the runtime refuses one the model does not
    # accept, unless an evaluation override says why it is scored anyway.
    override = EvaluationOverride(args.outside_limits) if args.outside_limits is not None else None
    predictor = StreamingPredictor(loaded.model, loaded.config, sensor=sensor, override=override)
    accepted = predictor.setup_report()
    if accepted["override"] is not None:
        print(f"ogm-predict: scored outside the model's sensor limits (evaluation override: "
              f"{accepted['override']}): {'; '.join(accepted['outside_limits'])}", file=sys.stderr)
    sensor_doc = {"fields": setup_report, "lidar": {"name": setup.lidar.name,
                                                    "beams": setup.lidar.beams.count,
                                                    "source": lidar_source},
                  "used": accepted["setup"], "outside_limits": accepted["outside_limits"],
                  "override": accepted["override"],
                  "model": md.preprocess.sensor_setup().to_dict(),
                  "model_limits": None if md.sensor_limits is None
                  else md.sensor_limits.to_dict()}
    num_frames = min(drive.num_frames, config.frames or drive.num_frames)
    if num_frames < md.tau_i + md.tau_p:
        raise PredictError(f"{drive.path}: {num_frames} scans; scoring a forecast needs at least "
                           f"tau_i + tau_p = {md.tau_i + md.tau_p}")
    if config.realtime:
        return _run_realtime(config, out_dir, predictor, drive, source, num_frames, sensor_doc)
    bag_out = args.bag_out if args.bag_out is not None else (
        out_dir / "forecast_bag" if source == "bag" else None)
    writer = None
    if bag_out is not None:
        frames = ({"odom_frame": drive.odom_frame, "sensor_frame": drive.sensor_frame}
                  if isinstance(drive, BagDrive) else {})
        writer = ForecastBagWriter(bag_out, predictor.spec, md.tau_p,
                                   predictor.preprocess.sensor_height, ForecastBagConfig(**frames))
    on_push = None
    if writer is not None:
        poses, stamps = drive.poses_matrix(), drive.timestamps

        def on_push(j: int, frame: GridFrame, forecast: Forecast | None) -> None:
            writer.scan(float(stamps[j]), poses[j], frame)
            if forecast is not None:
                writer.forecast(forecast, poses[j], frame)

    metrics = MetricsConfig()
    try:
        result = replay(drive, predictor, num_frames,
                        picture_t0s(num_frames, md.tau_i, md.tau_p, config.images), metrics,
                        config.progress, on_push)
    finally:
        if writer is not None:
            writer.close()
    doc = report(result, drive, source, predictor, config, metrics)
    doc["sensor_setup"] = sensor_doc
    if isinstance(drive, BagDrive):
        doc["bag"] = {"path": str(drive.path), "cloud_topic": drive.cloud_topic,
                      "pose_source": drive.pose_source, "odom_frame": drive.odom_frame,
                      "sensor_frame": drive.sensor_frame, "scans_without_pose": drive.skipped}
    if writer is not None:
        doc["forecast_bag"] = {"path": str(bag_out), "messages": writer.counts}
    doc["images"] = [str(p) for p in draw(result, out_dir, config.gif)]
    (out_dir / "metrics.json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    print(summary_line(doc, out_dir))
    return 0


def _run_realtime(config: PredictConfig, out_dir: Path, predictor: StreamingPredictor,
                  drive: KittiDrive | BagDrive, source: str, num_frames: int,
                  sensor_doc: dict[str, Any]) -> int:
    """The drive at its recorded rate (:func:`ogm_evaluation.sensor_replay.replay_stream`), its
    latency report in ``metrics.json``."""
    rep = replay_stream(predictor, drive_scans(drive, num_frames, config.progress)).report()
    model = predictor.model
    doc = {"drive": {"path": str(drive.path), "name": drive.name, "source": source,
                     "frames_replayed": num_frames},
           "model": {"export_dir": str(model.export_dir), "kind": model.metadata.model_kind,
                     "grid_spec": model.spec.to_dict()},
           "backend": {"name": model.backend.name, "precision": model.backend.precision,
                       "cpu": CpuFeatures.detect().to_dict(),
                       "choice": model.backend_choice.to_dict()},
           "config": config.to_dict(), "mode": predictor.mode_name, "sensor_setup": sensor_doc,
           "realtime": rep}
    (out_dir / "metrics.json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    print(f"{drive.name}: {rep['scans']} scans at the recorded rate, {summary(rep)} "
          f"({model.backend.name} {model.backend.precision}) -> {out_dir / 'metrics.json'}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    keep_freed_memory()   # our own process: see ogm_infer.allocator
    try:
        return run(args)
    except OGMError as e:   # ours to report in one line; anything else is a bug: its traceback
        print(f"ogm-predict: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
