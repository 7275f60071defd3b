"""What a precision costs: each variant of a model (an int8 export, another backend or run-time
precision) against the fp32 model on onnxruntime, in the same mode on the same scans.

    python -m ogm_export.quantize MODEL --out INT8 --segments VAL --graphs diff_learner classifier
    ogm-bench precision --model-dir MODEL --variant int8=INT8 \\
        [--variant ov_fp32=MODEL@openvino/fp32 ...] [--mode streaming] \\
        [--sim-root ROOT --frames 70] [--kitti-root ROOT] [--long-run ROOT] [--out DIR]

A variant is ``NAME=DIR[@BACKEND[/PRECISION]]``. Every scan of every drive is pushed into the
reference stream and one stream per variant (full fed-back rollouts in the model's own mode
unless ``--mode``); each forecast whose future lies in the drive is scored as
``ogm-eval modes`` scores it (prediction frames 11..20, raw output at 0.5). Per
variant: %TP, %TN, S100 over the whole grid, dynamic-cell balanced accuracy, NLL, the paired
difference to the reference with a percentile bootstrap over drives, the mean and max
|p - p_fp32| and the share of cells on the other side of 0.5. The rule: a precision
becomes a default only if it costs at most 0.5 points on every measure.

``--long-run`` pushes one long simulated drive (600+ scans) through the reference and every
variant and reports, over the first and the last 100 forecasts, |dp| and the share of crossed
cells, and over every scan the RMS distance between the variant's carried state and the
reference's (``OUT/precision_drift.png``). Writes ``OUT/compare_precisions.json``; prints
figures; not a test.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ogm_infer.backends import SessionConfig
from ogm_infer.cpu_features import CpuFeatures
from ogm_datasets.kitti import KittiDrive, find_drives
from ogm_evaluation.metrics import MetricsConfig
from ogm_infer import StreamConfig, StreamingPredictor

from ogm_evaluation.modes import MEASURES, interval_text, paired_with, pooled_row, run_drive

REPO = Path(__file__).resolve().parents[1]
REFERENCE = "fp32"


@dataclass(frozen=True)
class Variant:
    name: str
    export_dir: str
    backend: str = "onnxruntime"
    precision: str = "fp32"

    @classmethod
    def parse(cls, text: str) -> "Variant":
        name, sep, rest = text.partition("=")
        if not sep or not name or not rest or name == REFERENCE:
            raise SystemExit(f"--variant must be NAME=DIR[@BACKEND[/PRECISION]] with NAME not "
                             f"{REFERENCE!r}, got {text!r}")
        d, _, be = rest.partition("@")
        backend, _, precision = be.partition("/")
        return cls(name, d, backend or "onnxruntime", precision or "fp32")

    def open(self, threads: int, mode: str | None) -> StreamingPredictor:
        return StreamingPredictor.from_export_dir(
            self.export_dir, mode=mode, backend=self.backend,
            session=SessionConfig(intra_op_threads=threads, precision=self.precision))


def _streams(protos: dict[str, StreamingPredictor], mode: str) -> dict[str, StreamingPredictor]:
    return {n: p.new_stream(StreamConfig(mode=mode)) for n, p in protos.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-bench precision", description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir", required=True, help="the fp32 export (directory or shipped name)")
    ap.add_argument("--variant", action="append", required=True, metavar="NAME=DIR[@BACKEND[/P]]")
    ap.add_argument("--mode", help="stream mode (default: the model's own)")
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "data" / "kitti_raw")
    ap.add_argument("--sim-root", type=Path, help="simulated drives (ogm-prepare synth)")
    ap.add_argument("--frames", type=int, default=70, help="scans per simulated drive")
    ap.add_argument("--long-run", type=Path, help="root holding one long simulated drive")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("compare_precisions_out"))
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    metrics = MetricsConfig()
    variants = [Variant(REFERENCE, a.model_dir)] + [Variant.parse(v) for v in a.variant]
    protos = {v.name: v.open(a.threads, a.mode) for v in variants}
    ref = protos[REFERENCE]
    mode = ref.mode_name
    for v in variants:
        p = protos[v.name]
        if (p.spec, p.model.metadata.formulation) != (ref.spec, ref.model.metadata.formulation):
            raise SystemExit(f"{v.name}: {v.export_dir} is not a variant of {a.model_dir} "
                             "(other grid or formulation)")
    report: dict = {"model": a.model_dir, "mode": mode, "cpu": CpuFeatures.detect().describe(),
                    "variants": {v.name: {"export": v.export_dir, "backend": v.backend,
                                          "precision": protos[v.name].model.backend.precision,
                                          "export_precision": protos[v.name].model.metadata.precision}
                                 for v in variants}}
    print(f"{a.model_dir} in {mode} mode; {report['cpu']}")

    sim = [KittiDrive(p) for p in find_drives(a.sim_root)] if a.sim_root else []
    per_drive: dict[str, list] = {v.name: [] for v in variants}
    for drive in sim:
        runs = run_drive(drive, _streams(protos, mode), a.frames, metrics, reference=REFERENCE)
        for n, r in runs.items():
            per_drive[n].append(r)
    kitti = a.kitti_root / "2011_09_26" / "2011_09_26_drive_0013_sync"
    real = (run_drive(KittiDrive(kitti), _streams(protos, mode), 10 ** 6, metrics,
                      reference=REFERENCE) if kitti.is_dir() else None)
    first = (per_drive[REFERENCE] or [real[REFERENCE]])[0]
    shape, rel_shape = first.counts[0].shape, first.reliability[0].shape
    print(f"{'variant':10s} {'data':5s} " + " ".join(f"{m:>7s}" for m in MEASURES)
          + f" {'mean|dp|':>9s} {'max|dp|':>8s} {'crossed':>8s}")
    for v in variants:
        e: dict = {}
        if sim:
            e["sim"] = pooled_row(per_drive[v.name], shape, rel_shape)
            if v.name != REFERENCE:
                e["paired_vs_fp32"] = paired_with(per_drive[v.name], per_drive[REFERENCE], metrics)
        if real is not None:
            e["real"] = pooled_row([real[v.name]], shape, rel_shape)
        report["variants"][v.name].update(e)
        for data in ("sim", "real"):
            if data in e:
                r = e[data]
                print(f"{v.name:10s} {data:5s} " + " ".join(f"{r[m]:7.2f}" for m in MEASURES)
                      + f" {r['dp_mean']:9.4f} {r['dp_max']:8.3f} {100 * r['crossed_0.5']:7.3f}%")
        if "paired_vs_fp32" in e:
            p = e["paired_vs_fp32"]
            print(f"{'':10s} paired over {len(sim)} drives, {v.name} - fp32, 95% CI: "
                  + "; ".join(f"{m} {interval_text(p[m])}" for m in MEASURES))
    if a.long_run is not None:
        report["long_run"] = _long_run(a, protos, mode, metrics)
    (a.out / "compare_precisions.json").write_text(json.dumps(report, indent=1) + "\n")
    return 0


def _long_run(a, protos: dict[str, StreamingPredictor], mode: str, metrics: MetricsConfig) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    [path] = find_drives(a.long_run)
    drive = KittiDrive(path)
    runs = run_drive(drive, _streams(protos, mode), drive.num_frames, metrics, track_state=True,
                     reference=REFERENCE)
    out: dict = {"drive": str(path), "scans": drive.num_frames, "variants": {}}
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for name, r in runs.items():
        if name == REFERENCE:
            continue
        drift = np.asarray(r.state_drift)
        rms = np.asarray(runs[REFERENCE].state_rms)
        out["variants"][name] = {
            w: {"dp_mean": float(np.mean(r.dp_mean[idx])), "crossed_0.5": float(np.mean(r.flips[idx]))}
            for w, idx in (("first_100", slice(0, 100)), ("last_100", slice(-100, None)))}
        out["variants"][name]["state_drift"] = {
            "first_100": float(np.nanmean(drift[:100])), "last_100": float(np.nanmean(drift[-100:])),
            "max": float(np.nanmax(drift)), "reference_state_rms": float(np.nanmean(rms))}
        ax[0].plot(r.t0s, r.dp_mean, lw=0.8, label=name)
        ax[1].plot(np.arange(len(drift)), drift, lw=0.8, label=name)
        w = out["variants"][name]
        print(f"long run {path.name} ({drive.num_frames} scans), {name} - fp32: |dp| first/last "
              f"100 {w['first_100']['dp_mean']:.4f}/{w['last_100']['dp_mean']:.4f}, crossed "
              f"{100 * w['first_100']['crossed_0.5']:.3f}%/{100 * w['last_100']['crossed_0.5']:.3f}%,"
              f" state drift RMS {w['state_drift']['first_100']:.4f}/{w['state_drift']['last_100']:.4f}"
              f" (max {w['state_drift']['max']:.4f}; fp32 state RMS {w['state_drift']['reference_state_rms']:.3f})")
    ax[0].set_ylabel("mean |p - p_fp32|")
    ax[1].set_ylabel("RMS(state - state_fp32)")
    ax[1].set_xlabel("scan")
    ax[0].legend()
    fig.suptitle(f"{a.model_dir} in {mode} mode: {path.name}, {drive.num_frames} scans")
    fig.tight_layout()
    fig.savefig(a.out / "precision_drift.png", dpi=110)
    plt.close(fig)
    return out

