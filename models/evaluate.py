"""``ogm-eval``: score checkpoints and the non-learned baselines on a prepared dataset (Table 2).

    ogm-eval --data /work/data/kitti_segments --checkpoint runs/diff2_ext2/best.pt runs/ed/best.pt \\
        --baselines --out /work/runs/eval --figures 2 --threads 2

Every predictor runs on the full grids of every segment (batch 1, ``torch.no_grad``): a model
through :func:`ogm_models.rollout.rollout` with ``tau_i = t0_index + 1`` observed frames, the
baselines through :mod:`ogm_evaluation.baselines`. The measures, their pooling and their bootstrap
intervals are defined in :mod:`ogm_evaluation.metrics`. Outputs in ``--out``:

* ``report.json``: configuration, dataset, and per predictor the full summary (every region,
  horizon and measure with its interval, reliability bins, per-frame values) and ``t/f``;
  with ``--baselines``, each model row's ``paired_vs_baselines``: per baseline and horizon the
  model's whole-grid TP + TN + S100 and dynamic-cell balanced accuracy minus the baseline's,
  with a paired bootstrap interval over the same segments
  (:func:`ogm_evaluation.metrics.paired_derived`);
* ``table.md``: the paper's Table 2 layout (whole OGM / objects only, or dynamic cells when no
  segment has ``objects`` masks; whole / prediction sequence; %TP, %TN, S100; t/f; Ord.), the
  same with 95% intervals, calibration (NLL, Brier, ECE) and, for Diff models, the compensation
  measure (:func:`ogm_evaluation.metrics.compensation_counts` over the init-phase steps
  ``1..t0_index + 1``; ``compensation`` in each row of ``report.json``);
* ``figures/``: for the ``--figures N`` segments with the most dynamic cells in the prediction
  frames, Figure 6 (``*_sequence.png``) and Figure 7 (``*_last.png``) layouts, plus
  ``reliability.png`` and ``per_frame.png`` over all segments.

``--coarse CKPT=DATA`` scores a model of a coarser grid over the same range (the real-time
profile, 128 x 128 at 0.4 m, beside the default's 256 x 256 at 0.2 m) on this dataset's targets:
it runs on ``DATA``'s segments of the same names (the same scans gridded at its scale), and each
of its cells' probabilities is given to the fine cells it covers. Its compensation is not
scored here, being on another grid; score it with ``--data DATA --checkpoint CKPT``.

A dataset whose drives were built for other sensor setups than a checkpoint's own (its manifest's
``sensor_setups``: simulated lidars and mounts, thinned drives) is scored only where the
checkpoint's sensor limits accept every setup (:func:`ogm_infer.sensor.check_setup`); otherwise
it is refused, naming each limit and value, unless ``--outside-limits REASON`` says why it is
scored anyway. That override is for evaluation only: ``report.json`` (``outside_limits``, per
checkpoint and drive) and ``table.md`` say what lay outside and why it was scored.

``t/f`` is the wall-clock time of a rollout divided by its output frames (``T - 1 = 19``; motion
features included, as in the paper), in milliseconds, after one untimed warm-up run, averaged
over segments with a bootstrap interval; it depends on ``--threads`` and ``--device``.
``Ord.`` ranks the rows by the sum of the table's twelve TP, TN and S100 values (1 = best),
the paper's criterion for its shaded rows.

``ogm-eval modes --model-dir EXPORT ...`` scores an export's stream modes against each other
instead, paired on the same scans (:mod:`ogm_evaluation.modes`; ``ogm-eval modes --help``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import InputError
from ogm_evaluation.baselines import constant_velocity, persistence
from ogm_infer.calibration import Calibration
from ogm_infer.features import FarnebackParams
from ogm_infer.scan_to_grid import PreprocessConfig
from ogm_infer.sensor import (EvaluationOverride, SensorLimits, SensorSetup, SetupOutsideLimits,
                              check_setup)
from ogm_evaluation.metrics import (FIELDS, HORIZONS, REGIONS, Estimate, MetricsConfig, SegmentCounts,
                               bootstrap_mean, compensation_counts, evaluate_predictions,
                               paired_derived, summarize, summarize_compensation)
from ogm_datasets.segments import DatasetError, SegmentRecord, read_segment

from .checkpoint import Checkpoint, load_checkpoint
from .cli_errors import report_errors
from .dataset import DatasetInfo, open_dataset, split_records
from .figures import (PanelSet, last_frame_figure, per_frame_figure, reliability_figure,
                      sequence_figure)
from .rollout import rollout

TABLE_MEASURES = ("tp", "tn", "s100")
REGION_TITLES = {"all": "Whole OGM", "objects": "Objects only", "dynamic": "Dynamic cells"}
HORIZON_TITLES = {"whole": "whole seq.", "prediction": "prediction seq."}
# Preprocessing that must agree between a checkpoint and the dataset it is scored on.
PREPROCESSING_KEYS = ("grid_spec", "preprocess", "farneback")


class EvaluationError(InputError):
    """The evaluation cannot run as asked (no predictors, mismatched preprocessing, ...)."""


@dataclass(frozen=True)
class CoarseModel(DictConfig):
    """A checkpoint of a coarser grid and the dataset of the same segments at its scale."""

    checkpoint: str
    data: str

    @classmethod
    def parse(cls, text: str) -> "CoarseModel":
        ckpt, sep, data = text.partition("=")
        if not sep or not ckpt or not data:
            raise EvaluationError(f"--coarse must be CKPT=DATA, got {text!r}")
        return cls(ckpt, data)


@dataclass(frozen=True)
class EvalConfig(DictConfig):
    """One ``ogm-eval`` run. ``val_fraction`` restricts scoring to the validation split that
    ``ogm-train`` computes with the same fraction; None scores every segment."""

    data: str
    out: str
    checkpoints: tuple[str, ...] = ()
    coarse: tuple[CoarseModel, ...] = ()
    baselines: bool = False
    figures: int = 0
    threads: int | None = None
    device: str = "cpu"
    limit: int | None = None
    val_fraction: float | None = None
    allow_preprocessing_mismatch: bool = False
    # Why checkpoints are scored on sensor setups outside their limits (evaluation only).
    outside_limits: str | None = None
    metrics: MetricsConfig = field(default_factory=MetricsConfig)

    def __post_init__(self) -> None:
        object.__setattr__(self, "checkpoints", tuple(str(c) for c in self.checkpoints))
        if not self.checkpoints and not self.coarse and not self.baselines:
            raise EvaluationError("nothing to evaluate: give --checkpoint CKPT ..., --coarse "
                                  "CKPT=DATA and/or --baselines")
        if self.figures < 0 or (self.limit is not None and self.limit <= 0):
            raise EvaluationError("--figures must be >= 0 and --limit > 0")
        if self.threads is not None and self.threads <= 0:
            raise EvaluationError(f"--threads must be positive, got {self.threads}")
        if self.val_fraction is not None and not 0.0 < self.val_fraction < 1.0:
            raise EvaluationError(f"--val-fraction must be in (0, 1), got {self.val_fraction}")


@dataclass(frozen=True)
class Prediction:
    probs: np.ndarray                # (T - 1, H, W) float32, frames 2..T
    compensation: np.ndarray | None  # likewise, Diff models only
    seconds: float
    prior: np.ndarray | None = None  # the compensation prior inside ``compensation``, or None


@dataclass
class Predictor:
    """A named way of turning a segment's grids ``(T, H, W)`` and ``t0_index`` into a Prediction."""

    name: str
    model: str
    cfg: str
    kind: str                        # "model" or "baseline"
    run: Callable[[np.ndarray, int], Prediction]
    source: str | None = None
    config: dict[str, Any] = field(default_factory=dict)
    # The grids it reads for a segment when they are not the dataset's own (a coarse model).
    inputs: Callable[[SegmentRecord], np.ndarray] | None = None

    def predict(self, record: SegmentRecord, grids: np.ndarray, t0_index: int) -> Prediction:
        return self.run(grids if self.inputs is None else self.inputs(record), t0_index)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "model": self.model, "cfg": self.cfg, "kind": self.kind,
                "checkpoint": self.source, "config": self.config}


# --- predictors -------------------------------------------------------------------------------

def checked_checkpoint(path: str, info: DatasetInfo, device: torch.device,
                       allow_mismatch: bool) -> Checkpoint:
    """The checkpoint at ``path``, refused when it was trained with other preprocessing than
    the dataset it is to be run on has."""
    ck = load_checkpoint(path, map_location=device)
    for key in PREPROCESSING_KEYS:
        trained, scored = ck.metadata.get(key), info.manifest.get(key)
        if trained is not None and trained != scored and not allow_mismatch:
            raise EvaluationError(
                f"checkpoint {path} was trained with {key} {trained}, the dataset {info.root} has "
                f"{scored}; pass --allow-preprocessing-mismatch to score it anyway")
    return ck


def setups_outside_limits(ck: Checkpoint, path: str, info: DatasetInfo,
                          override: EvaluationOverride | None) -> dict[str, list[str]]:
    """Per drive of the dataset built for a sensor setup the checkpoint does not accept, what
    lies outside its limits; without ``override`` such a dataset is refused."""
    setups = info.manifest.get("sensor_setups") or {}
    if not setups:          # every drive has the dataset's own preprocessing, checked above
        return {}
    preprocess = ck.metadata.get("preprocess")
    own = (PreprocessConfig.from_dict(preprocess) if preprocess else PreprocessConfig()).sensor_setup()
    limits = ck.metadata.get("sensor_limits")
    limits = SensorLimits.from_dict(limits) if limits else None
    outside = {}
    for drive, setup in sorted(setups.items()):
        try:
            violations = check_setup(SensorSetup.from_dict(setup), own, limits, override)
        except SetupOutsideLimits as e:
            raise EvaluationError(f"checkpoint {path} on drive {drive} of {info.root}: {e}; pass "
                                  "--outside-limits REASON to score it anyway (evaluation only, "
                                  "the report says so)") from None
        if violations:
            outside[drive] = [str(v) for v in violations]
    return outside


def model_predictors(ck: Checkpoint, path: str, info: DatasetInfo,
                     device: torch.device) -> list[Predictor]:
    """The checkpoint's model; and, when ``ogm-calibrate`` gave it a calibration, the same
    rollout with calibrated probabilities as a second row (run once, scored twice)."""
    farneback = FarnebackParams.from_dict(ck.metadata.get("farneback", info.manifest["farneback"]))
    net = ck.model.to(device).eval()

    def run(grids: np.ndarray, t0_index: int) -> Prediction:
        with torch.no_grad():
            x = torch.from_numpy(grids[None]).to(device)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            start = time.perf_counter()
            out = rollout(net, x, tau_i=t0_index + 1, farneback=farneback)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            seconds = time.perf_counter() - start
        comp = None if out.compensation is None else out.compensation[0].cpu().numpy()
        prior = None if out.prior is None else out.prior[0].cpu().numpy()
        return Prediction(out.probs[0].cpu().numpy(), comp, seconds, prior)

    model_name, cfg_name = ck.config.name.split(" ")
    # The training configuration (seed, loss weights) tells several runs of one model apart.
    config = {"model": ck.config.to_dict(), "step": ck.step,
              "train_config": ck.metadata.get("train_config")}
    raw = Predictor(name=ck.config.name, model=model_name, cfg=cfg_name, kind="model", run=run,
                    source=str(path), config=config)
    if "calibration" not in ck.metadata:
        return [raw]
    cal = Calibration.from_dict(ck.metadata["calibration"])
    last: dict[str, Any] = {}

    def run_once(grids: np.ndarray, t0_index: int) -> Prediction:
        if last.get("grids") is not grids or last.get("t0") != t0_index:
            last.update(grids=grids, t0=t0_index, pred=run(grids, t0_index))
        return last["pred"]

    def run_calibrated(grids: np.ndarray, t0_index: int) -> Prediction:
        pred = run_once(grids, t0_index)
        start = time.perf_counter()
        probs = cal.apply_rollout(pred.probs, t0_index)
        return Prediction(probs, pred.compensation, pred.seconds + time.perf_counter() - start)

    raw.run = run_once
    return [raw, Predictor(name=f"{ck.config.name} calibrated", model=model_name,
                           cfg=f"{cfg_name} cal.", kind="model", run=run_calibrated,
                           source=str(path), config={**config, "calibration": cal.to_dict()})]


def coarse_predictors(coarse: CoarseModel, info: DatasetInfo, device: torch.device,
                      allow_mismatch: bool) -> list[Predictor]:
    """``coarse.checkpoint`` run on ``coarse.data``'s segments named like ``info``'s, its
    forecasts upsampled to ``info``'s cells (see the module docstring)."""
    fine, lo = info, open_dataset(coarse.data)
    fs, cs = fine.manifest["grid_spec"], lo.manifest["grid_spec"]
    factor = fs["rows"] // cs["rows"]
    same_range = (fs["x_min"], fs["y_min"]) == (cs["x_min"], cs["y_min"])
    if (factor < 1 or fs["rows"] != factor * cs["rows"] or fs["cols"] != factor * cs["cols"]
            or abs(cs["resolution"] - factor * fs["resolution"]) > 1e-9 or not same_range):
        raise EvaluationError(f"{lo.root}: grid {cs} is not {info.root}'s grid {fs} coarsened by "
                              "a whole factor over the same range")
    if fine.manifest.get("source") != lo.manifest.get("source"):
        raise EvaluationError(f"{lo.root} and {info.root} were built from different drives")
    if (lo.segment_length, lo.manifest.get("t0_index")) != (fine.segment_length,
                                                           fine.manifest.get("t0_index")):
        raise EvaluationError(f"{lo.root}: segments of {lo.segment_length} frames, "
                              f"{info.root}: {fine.segment_length}")
    by_file = {r.file: r for r in lo.records}
    missing = [r.file for r in fine.records if r.file not in by_file]
    if missing:
        raise EvaluationError(f"{lo.root} lacks {len(missing)} of {info.root}'s segments, "
                              f"e.g. {missing[0]}")

    def inputs(record: SegmentRecord) -> np.ndarray:
        own = by_file[record.file]
        if own != record:
            raise EvaluationError(f"{lo.root}/{record.file} is {own}, {info.root}'s is {record}")
        return load_checked_segment(lo, own)["ogm"].astype(np.float32)

    def upsampled(p: Predictor) -> Predictor:
        def run(grids: np.ndarray, t0_index: int) -> Prediction:
            pred = p.run(grids, t0_index)
            probs = pred.probs.repeat(factor, axis=1).repeat(factor, axis=2)
            return Prediction(probs, None, pred.seconds)
        rows, cols = cs["rows"], cs["cols"]
        return Predictor(name=f"{p.name} ({rows}x{cols} upsampled)", model=p.model,
                         cfg=f"{p.cfg} @{rows}", kind=p.kind, run=run, source=p.source,
                         config={**p.config, "coarse_data": str(lo.root), "upsample": factor},
                         inputs=inputs)

    ck = checked_checkpoint(coarse.checkpoint, lo, device, allow_mismatch)
    return [upsampled(p) for p in model_predictors(ck, coarse.checkpoint, lo, device)]


def _baseline(fn: Callable[[np.ndarray, int], np.ndarray]) -> Callable[[np.ndarray, int], Prediction]:
    def run(grids: np.ndarray, t0_index: int) -> Prediction:
        start = time.perf_counter()
        probs = fn(grids[:t0_index + 1], len(grids) - t0_index - 1)
        return Prediction(probs, None, time.perf_counter() - start)
    return run


def baseline_predictors(farneback: FarnebackParams) -> list[Predictor]:
    return [
        Predictor(name="Persistence", model="Persistence", cfg="-", kind="baseline",
                  run=_baseline(persistence)),
        Predictor(name="Constant velocity", model="Const. vel.", cfg="Farneback", kind="baseline",
                  run=_baseline(lambda obs, tau_p: constant_velocity(obs, tau_p, farneback)),
                  config={"farneback": farneback.to_dict()}),
    ]


def _unique_names(predictors: list[Predictor]) -> None:
    """Every row is keyed by its name: rows of one name get their checkpoint's folder and stem,
    or where those are shared too (two ``default/checkpoint.pt``) its whole path."""
    seen = Counter(p.name for p in predictors)
    for label in (lambda src: f"{src.parent.name}/{src.stem}", str):
        names = [f"{p.name} ({label(Path(p.source))})" if seen[p.name] > 1 and p.source else p.name
                 for p in predictors]
        if len(set(names)) == len(names):
            break
    else:
        twice = sorted(n for n, k in Counter(names).items() if k > 1)
        raise EvaluationError(f"a checkpoint given twice: {twice}")
    for p, name in zip(predictors, names):
        p.name = name


# --- scoring ----------------------------------------------------------------------------------

def load_checked_segment(info: DatasetInfo, record: SegmentRecord) -> dict[str, np.ndarray]:
    path = info.root / record.file
    seg = read_segment(path)
    T, t0 = seg["ogm"].shape[0], int(seg["t0_index"])
    if T != info.segment_length or t0 != int(info.manifest.get("t0_index", t0)):
        raise DatasetError(f"{path}: {T} frames with t0_index {t0}, the manifest says "
                           f"{info.segment_length} frames with t0_index {info.manifest.get('t0_index')}")
    return seg


def dynamic_cells(counts: SegmentCounts) -> int:
    """Dynamic cells of the prediction frames: how much a segment moves (picks figure segments)."""
    sel = counts.horizon_frames("prediction")
    return int(counts.counts[sel, REGIONS.index("dynamic"), FIELDS.index("cells")].sum())


def table_columns(second: str) -> list[tuple[str, str, str]]:
    return [(r, h, m) for r in ("all", second) for h in HORIZONS for m in TABLE_MEASURES]


def table_sum(row: dict[str, Any], second: str) -> float:
    """The sum of a report row's twelve table values (TP, TN, S100), the score Ord. ranks."""
    return sum(v for v in (row["summary"]["regions"][r][h][m]["value"]
                           for r, h, m in table_columns(second)) if v is not None)


def order(rows: list[dict[str, Any]], second: str) -> list[int]:
    """Ord.: 1 for the largest sum of the table's TP, TN and S100 values."""
    scores = [table_sum(row, second) for row in rows]
    ranked = sorted(range(len(rows)), key=lambda i: -scores[i])
    out = [0] * len(rows)
    for rank, i in enumerate(ranked, start=1):
        out[i] = rank
    return out


def _fmt(v: float | None, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _fmt_ci(e: dict[str, float | None], digits: int = 2) -> str:
    if e["low"] is None:
        return "–"
    return f"{e['low']:.{digits}f}–{e['high']:.{digits}f}"


def _best(values: list[float | None], larger: bool) -> float | None:
    defined = [v for v in values if v is not None]
    if not defined:
        return None
    return max(defined) if larger else min(defined)


def markdown_report(report: dict[str, Any]) -> str:
    rows = report["predictors"]
    second = report["second_region"]
    cols = table_columns(second)
    ds = report["dataset"]
    mc = report["config"]["metrics"]
    lines = [f"# ogm-eval: {ds['root']}", "",
             f"{ds['segments']} segments ({ds['segments_with_objects']} with objects masks), "
             f"target frames 2..{ds['segment_length']} (whole seq.) and "
             f"{ds['t0_index'] + 2}..{ds['segment_length']} (prediction seq.). "
             "Counts pooled over frames and segments (ogm_evaluation.metrics); "
             f"{100 * mc['confidence']:.0f}% percentile bootstrap over segments, "
             f"{mc['bootstrap_resamples']} resamples, seed {mc['seed']}. "
             f"t/f: ms per output frame, {report['timing']['device']}, "
             f"{report['timing']['threads']} threads.", ""]
    if report.get("outside_limits"):
        o = report["outside_limits"]
        lines += [f"**Scored outside the models' sensor limits** (evaluation override: "
                  f"{o['reason']}):", ""]
        lines += [f"* {ckpt}, {drive}: {'; '.join(v)}" for ckpt, drives in o["checkpoints"].items()
                  for drive, v in drives.items()]
        lines.append("")

    def header(extra: list[str]) -> list[str]:
        groups = []
        for r in ("all", second):
            for h in HORIZONS:
                groups += [f"{REGION_TITLES[r]}, {HORIZON_TITLES[h]}", "", ""]
        names = ["TP", "TN", "S100"] * (len(cols) // 3)
        return [" | ".join(["| Model", "Cfg.", *groups, *extra]) + " |",
                "|" + "---|" * 2 + "---:|" * (len(cols) + len(extra)),
                " | ".join(["| ", "", *[f"**{n}**" for n in names], *["" for _ in extra]]) + " |"]

    def cell(row: dict[str, Any], c: tuple[str, str, str]) -> dict[str, float | None]:
        r, h, m = c
        return row["summary"]["regions"][r][h][m]

    best = [_best([cell(row, c)["value"] for row in rows], True) for c in cols]
    best_t = _best([row["ms_per_frame"]["value"] for row in rows if row["kind"] == "model"], False)
    lines += ["## Accuracy (Table 2 layout)", ""] + header(["t/f (ms)", "Ord."])
    for row in rows:
        vals = []
        for c, b in zip(cols, best):
            v = cell(row, c)["value"]
            vals.append(f"**{_fmt(v)}**" if v is not None and v == b and len(rows) > 1 else _fmt(v))
        t = row["ms_per_frame"]["value"]
        ts = f"**{_fmt(t, 1)}**" if row["kind"] == "model" and t == best_t and len(rows) > 1 else _fmt(t, 1)
        lines.append(" | ".join([f"| {row['model']}", row["cfg"], *vals, ts, str(row["order"])]) + " |")
    lines += ["", f"## {100 * mc['confidence']:.0f}% bootstrap intervals", ""] + header(["t/f (ms)"])
    for row in rows:
        lines.append(" | ".join([f"| {row['model']}", row["cfg"],
                                 *[_fmt_ci(cell(row, c)) for c in cols],
                                 _fmt_ci(row["ms_per_frame"], 1)]) + " |")
    def value_table(title: str, region: str, measures: Sequence[str], digits: int) -> list[str]:
        """One row per model: value (interval) of each measure at both horizons."""
        cs = [(region, h, m) for h in HORIZONS for m in measures]
        names = {"s100": "S100", "brier": "Brier"}
        out = ["", title, "",
               "| Model | Cfg. | " + " | ".join(f"{names.get(m, m.upper())} ({HORIZON_TITLES[h]})"
                                              for _, h, m in cs) + " |",
               "|---|---|" + "---:|" * len(cs)]
        for row in rows:
            out.append(" | ".join([f"| {row['model']}", row["cfg"],
                                   *[f"{_fmt(cell(row, c)['value'], digits)} "
                                     f"({_fmt_ci(cell(row, c), digits)})" for c in cs]]) + " |")
        return out

    if second == "objects":
        lines += value_table("## Dynamic cells (label-free: visible in the target and the last "
                             "observed grid, occupancy changed)", "dynamic", TABLE_MEASURES, 2)
    lines += value_table("## Calibration over visible cells (NLL in nats per cell)", "all",
                         ("nll", "brier", "ece"), 4)
    diff_rows = [row for row in rows if row.get("compensation")]
    if diff_rows:
        lines += ["", "## Compensation measure (init-phase steps; cells visible in input and target)",
                  "", "| Model | Cfg. | ratio changed / unchanged | mean abs. on changed | "
                  "mean abs. on unchanged | changed cells |", "|---|---|---:|---:|---:|---:|"]
        for row in diff_rows:
            for key, label in (("compensation", row["cfg"]),
                               ("learned_compensation", f"{row['cfg']}, learned share (without the prior)")):
                c = row.get(key)
                if c:
                    lines.append(" | ".join([f"| {row['model']}", label,
                                             *[f"{_fmt(c[m]['value'], 3)} ({_fmt_ci(c[m], 3)})"
                                               for m in ("ratio", "changed_mean", "unchanged_mean")],
                                             str(c["changed_cells"])]) + " |")
    if report["figures"]:
        lines += ["", "## Figures", ""] + [f"* `{f}`" for f in report["figures"]]
    return "\n".join(lines) + "\n"


def _figures(cfg: EvalConfig, info: DatasetInfo, records: list[SegmentRecord],
             predictors: list[Predictor], picks: list[int], rows: list[dict[str, Any]],
             out: Path) -> list[str]:
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for i in picks:
        seg = load_checked_segment(info, records[i])
        grids = seg["ogm"].astype(np.float32)
        t0 = int(seg["t0_index"])
        panels = []
        for p in predictors:
            pred = p.predict(records[i], grids, t0)
            panels.append(PanelSet(p.name, pred.probs, pred.compensation))
        stem = Path(records[i].file).stem
        written.append(sequence_figure(seg, panels, fig_dir / f"{stem}_sequence.png", title=stem))
        written.append(last_frame_figure(seg, panels, fig_dir / f"{stem}_last.png", title=stem))
    written.append(reliability_figure(
        {row["name"]: row["summary"]["regions"]["all"]["prediction"]["reliability"] for row in rows},
        fig_dir / "reliability.png", title="Reliability, visible cells, prediction frames"))
    first = rows[0]["summary"]
    written.append(per_frame_figure({row["name"]: row["summary"]["per_frame"]["all"] for row in rows},
                                    first["frames"], first["t0_frame"], fig_dir / "per_frame.png",
                                    title="Whole OGM, pooled over segments"))
    return [str(p.relative_to(out)) for p in written]


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict[str, Any]:
    """Run the evaluation described by ``cfg``; writes and returns the report."""
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
        cv2.setNumThreads(cfg.threads)
    device = torch.device(cfg.device)
    info = open_dataset(cfg.data)
    records = info.records
    if cfg.val_fraction is not None:
        records = split_records(records, cfg.val_fraction, info.segment_length)[1]
    if cfg.limit is not None:
        records = records[:cfg.limit]
    if not records:
        raise EvaluationError(f"no segments to evaluate in {info.root}")
    override = EvaluationOverride(cfg.outside_limits) if cfg.outside_limits else None
    predictors, outside = [], {}
    for c in cfg.checkpoints:
        ck = checked_checkpoint(c, info, device, cfg.allow_preprocessing_mismatch)
        if (lying_outside := setups_outside_limits(ck, c, info, override)):
            outside[c] = lying_outside
        predictors += model_predictors(ck, c, info, device)
    for c in cfg.coarse:
        predictors += coarse_predictors(c, info, device, cfg.allow_preprocessing_mismatch)
    if cfg.baselines:
        predictors += baseline_predictors(info.farneback)
    _unique_names(predictors)

    first = load_checked_segment(info, records[0])
    for p in predictors:  # warm-up: allocator, thread pools, lazy initialisation
        p.predict(records[0], first["ogm"].astype(np.float32), int(first["t0_index"]))
    counts: dict[str, list[SegmentCounts]] = {p.name: [] for p in predictors}
    ms: dict[str, list[float]] = {p.name: [] for p in predictors}
    comp: dict[str, list[np.ndarray]] = {p.name: [] for p in predictors}
    learned: dict[str, list[np.ndarray]] = {p.name: [] for p in predictors}
    with_objects = 0
    for record in tqdm(records, desc="ogm-eval", unit="segment", disable=not progress):
        seg = load_checked_segment(info, record)
        with_objects += "objects" in seg
        grids = seg["ogm"].astype(np.float32)
        t0 = int(seg["t0_index"])
        for p in predictors:
            pred = p.predict(record, grids, t0)
            counts[p.name].append(evaluate_predictions(pred.probs, seg, cfg.metrics))
            ms[p.name].append(1000.0 * pred.seconds / len(pred.probs))
            if pred.compensation is not None and len(pred.compensation) == len(grids) - 1:
                # Init-phase steps 1..t0+1: observed input, observed target.
                comp[p.name].append(compensation_counts(pred.compensation[:t0 + 1], seg["ogm"],
                                                        seg["visible"], range(1, t0 + 2)))
                if pred.prior is not None:   # the learner's own share of the field
                    learned[p.name].append(compensation_counts(
                        (pred.compensation - pred.prior)[:t0 + 1], seg["ogm"], seg["visible"],
                        range(1, t0 + 2)))

    rows = []
    for p in predictors:
        e: Estimate = bootstrap_mean(ms[p.name], cfg.metrics)
        rows.append({**p.describe(), "ms_per_frame": e.to_dict(),
                     "summary": summarize(counts[p.name], cfg.metrics),
                     "compensation": (summarize_compensation(comp[p.name], cfg.metrics)
                                      if comp[p.name] else None),
                     "learned_compensation": (summarize_compensation(learned[p.name], cfg.metrics)
                                              if learned[p.name] else None)})
    baselines = [p for p in predictors if p.kind == "baseline"]
    for p, row in zip(predictors, rows):
        if p.kind == "model" and baselines:
            row["paired_vs_baselines"] = {b.name: paired_derived(counts[p.name], counts[b.name],
                                                                 cfg.metrics)
                                          for b in baselines}
    second = "objects" if with_objects else "dynamic"
    for row, rank in zip(rows, order(rows, second)):
        row["order"] = rank

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    movement = [dynamic_cells(c) for c in counts[predictors[0].name]]
    picks = sorted(range(len(records)), key=lambda i: -movement[i])[:cfg.figures]
    report = {
        "tool": "ogm-eval",
        "config": cfg.to_dict(),
        "dataset": {"root": str(info.root), "source": info.manifest.get("source"),
                    "grid_spec": info.manifest["grid_spec"], "segment_length": info.segment_length,
                    "t0_index": int(first["t0_index"]), "segments": len(records),
                    "segments_with_objects": with_objects,
                    "files": [r.file for r in records]},
        "second_region": second,
        "timing": {"device": str(device) if device.type != "cuda" else torch.cuda.get_device_name(device),
                   "threads": torch.get_num_threads(),
                   "unit": "ms per output frame of a batch-1 rollout, after one warm-up run"},
        "predictors": rows,
        "sensor_setups": info.manifest.get("sensor_setups"),
        "outside_limits": ({"reason": cfg.outside_limits, "checkpoints": outside}
                           if outside else None),
        "figures": [],
    }
    report["figures"] = _figures(cfg, info, records, predictors, picks, rows, out)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "table.md").write_text(markdown_report(report))
    return report


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ogm-eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="ogm-eval modes --help: the stream modes of an export, "
                                       "paired on the same scans")
    p.add_argument("--data", required=True, help="dataset folder written by ogm-prepare")
    p.add_argument("--checkpoint", nargs="*", default=[], metavar="CKPT",
                   help="checkpoints written by ogm-train")
    p.add_argument("--coarse", nargs="*", default=[], metavar="CKPT=DATA",
                   help="a checkpoint of a coarser grid over the same range, run on DATA (the same "
                        "segments at its scale) and scored upsampled on --data's targets")
    p.add_argument("--baselines", action="store_true", help="also score persistence and constant velocity")
    p.add_argument("--out", required=True, help="folder for report.json, table.md and figures/")
    p.add_argument("--figures", type=int, default=0, metavar="N",
                   help="draw Figures 6 and 7 for the N segments with the most dynamic cells")
    p.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads")
    p.add_argument("--device", default="cpu", help="torch device for the models (cpu, cuda)")
    p.add_argument("--limit", type=int, default=None, help="score only the first N segments")
    p.add_argument("--val-fraction", type=float, default=None,
                   help="score only the validation split ogm-train makes with this fraction")
    p.add_argument("--bootstrap", type=int, default=MetricsConfig.bootstrap_resamples,
                   help="bootstrap resamples")
    p.add_argument("--seed", type=int, default=MetricsConfig.seed, help="bootstrap seed")
    p.add_argument("--allow-preprocessing-mismatch", action="store_true",
                   help="score checkpoints trained with another grid spec / preprocessing")
    p.add_argument("--outside-limits", metavar="REASON",
                   help="score checkpoints on sensor setups outside their limits (evaluation "
                        "only; REASON goes into the report beside what lay outside)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _run(args: argparse.Namespace) -> int:
    cfg = EvalConfig(data=args.data, out=args.out, checkpoints=tuple(args.checkpoint),
                     coarse=tuple(CoarseModel.parse(c) for c in args.coarse),
                     baselines=args.baselines, figures=args.figures, threads=args.threads,
                     device=args.device, limit=args.limit, val_fraction=args.val_fraction,
                     allow_preprocessing_mismatch=args.allow_preprocessing_mismatch,
                     outside_limits=args.outside_limits,
                     metrics=MetricsConfig(bootstrap_resamples=args.bootstrap, seed=args.seed))
    report = evaluate(cfg, progress=not args.no_progress)
    print((Path(cfg.out) / "table.md").read_text())
    print(f"ogm-eval: wrote {Path(cfg.out) / 'report.json'} and {len(report['figures'])} figures")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["modes"]:
        from ogm_evaluation import modes
        return report_errors("ogm-eval modes", lambda: modes.main(argv[1:]))
    args = _parser().parse_args(argv)
    return report_errors("ogm-eval", lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main())
