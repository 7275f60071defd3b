"""The second edition's measures against their targets, from what ``evaluate.sh score`` wrote.

    python3 recipes/edition2/measures.py --runs ogm_runs2/test --presets hdl64e hdl32e ... \
        --checkpoint default=D.pt realtime=R.pt ed-base=E.pt edition1=OLD_DEFAULT.pt

Reads each setup's ``ogm-eval`` reports (``RUNS/<setup>/report.json`` on the paper's grid,
``RUNS/<setup>_128/`` the real-time profile's own) and the ``ogm-eval modes`` comparisons
(``RUNS/modes_<model>[_<rings>]/compare_modes.json``), and prints one Markdown table per measure:
the value, its interval and whether the target is met. The protocol is the paper's: prediction
frames, raw output at 0.5; calibration is scored on the calibrated rows. Intervals are 95 %
percentile bootstraps, paired where two predictors are compared (over segments in ``ogm-eval``,
over drives in ``ogm-eval modes``). A one-sided 95 % bound is read as the two-sided interval's
near end, which is 97.5 % one-sided: stricter than the target asks.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ogm_models.evaluate import table_sum

RINGS = (64, 32, 16)
MODELS = ("default", "realtime")
STREAMING_MEASURES = ("tp", "tn", "s100", "obj_tp", "obj_tn", "obj_s100")
STREAMING_TOLERANCE = 1.0        # points streaming may lose to exact
WHOLE_GRID_LEAD = 15.0           # TP + TN + S100 above persistence
MOVING_TARGET = 10.0             # the dynamic-cell margin over constant velocity aimed at
NO_REGRESSION = 0.5              # points a real 64-ring measure may drop
ECE_BOUND = 0.02


def _report(runs: Path, name: str) -> dict[str, Any] | None:
    path = runs / name / "report.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _row(report: dict[str, Any], checkpoint: str, calibrated: bool = False) -> dict[str, Any]:
    """The report's row of ``checkpoint`` (not an upsampled coarse row), raw or calibrated."""
    for p in report["predictors"]:
        if (p["kind"] == "model" and p.get("checkpoint") == checkpoint
                and "upsampled" not in p["name"]
                and ("calibration" in (p.get("config") or {})) == calibrated):
            return p
    raise SystemExit(f"{report['dataset']['root']}: no {'calibrated ' * calibrated}row of "
                     f"{checkpoint}")


def _fmt(e: dict[str, float | None], digits: int = 1) -> str:
    if e.get("value") is None:
        return "n/a"
    if e.get("low") is None:
        return f"{e['value']:+.{digits}f}"
    return f"{e['value']:+.{digits}f} [{e['low']:+.{digits}f}, {e['high']:+.{digits}f}]"


def _table(title: str, header: list[str], rows: list[list[str]]) -> str:
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows]) + "\n"


def _simulated_setups(presets: list[str]) -> list[tuple[str, str]]:
    """(label, run folder) of the simulated test sets: each preset's drives, the mixed ones."""
    return [(p, p) for p in presets] + [("mixed presets", "mixed")]


def _setups(presets: list[str]) -> list[tuple[str, str]]:
    """(label, run folder) of every setup scored per model: the simulated ones, then rings."""
    return _simulated_setups(presets) + [(f"real sample, {r} rings", f"kitti{r}") for r in RINGS]


def _folder(setup: str, model: str) -> str:
    return setup if model == "default" else f"{setup}_128"


def _scored(runs: Path, presets: list[str]):
    """(model, setup label, its report or None when not scored) for each model and setup, the
    real-time profile's on its own grid."""
    for model in MODELS:
        for label, setup in _setups(presets):
            yield model, label, _report(runs, _folder(setup, model))


def _met(ok: bool) -> str:
    return "yes" if ok else "**no**"


def streaming_against_exact(runs: Path) -> str:
    rows = []
    for model in MODELS:
        path = runs / f"modes_{model}" / "compare_modes.json"
        if not path.is_file():
            rows.append([model, "not scored", "", "", ""])
            continue
        [entry] = json.loads(path.read_text())["models"].values()
        paired = entry["modes"]["streaming"]["paired_vs_exact"]
        for m in STREAMING_MEASURES:
            e = paired[m]
            ok = e["low"] is not None and e["low"] >= -STREAMING_TOLERANCE
            rows.append([model, f"simulated test drives ({entry['drives']})", m, _fmt(e, 2),
                         _met(ok)])
        for r in RINGS:
            name = f"modes_{model}" if r == 64 else f"modes_{model}_{r}"
            path = runs / name / "compare_modes.json"
            if not path.is_file():
                continue
            [e] = json.loads(path.read_text())["models"].values()
            gap = e["modes"]["streaming"]["real"]["tp"] - e["modes"]["exact"]["real"]["tp"]
            rows.append([model, f"real sample, {r} rings", "tp", f"{gap:+.2f}",
                         _met(abs(gap) <= STREAMING_TOLERANCE)])
    return _table("Streaming against exact (streaming minus exact; target: lower bound >= -1 "
                  "point on the simulated drives, within 1 point of %TP on the sample)",
                  ["model", "drives", "measure", "streaming - exact", "met"], rows)


def leads(runs: Path, presets: list[str], ck: dict[str, str]) -> str:
    rows = []
    for model, label, report in _scored(runs, presets):
        if report is None:
            rows.append([model, label, "not scored", "", "", ""])
            continue
        paired = _row(report, ck[model])["paired_vs_baselines"]
        moving = paired["Constant velocity"]["prediction"]["dynamic_balanced"]
        whole = paired["Persistence"]["prediction"]["sum_all"]
        moving_ok = moving["low"] is not None and moving["low"] > 0
        rows.append([model, label, _fmt(moving), _met(moving_ok),
                     _fmt(whole), _met(whole["value"] >= WHOLE_GRID_LEAD)])
    return _table(f"Leads over the baselines, paired over segments (moving cells: lower bound "
                  f"above 0, aimed at +{MOVING_TARGET:.0f}; whole grid: at least "
                  f"+{WHOLE_GRID_LEAD:.0f})",
                  ["model", "setup", "moving cells over constant velocity", "met",
                   "whole grid over persistence", "met"], rows)


def no_regression(runs: Path, ck: dict[str, str]) -> str:
    report = _report(runs, "kitti64")
    if report is None:
        return "### No regression on the real sample at 64 rings\n\nnot scored: no kitti64 report\n"
    new, old = _row(report, ck["default"]), _row(report, ck["edition1"])
    second = report["second_region"]
    rows = []
    for region in ("all", second):
        for horizon in ("whole", "prediction"):
            for m in ("tp", "tn", "s100"):
                a = new["summary"]["regions"][region][horizon][m]["value"]
                b = old["summary"]["regions"][region][horizon][m]["value"]
                rows.append([f"{region}, {horizon}", m, f"{a:.2f}", f"{b:.2f}", f"{a - b:+.2f}",
                             _met(a - b >= -NO_REGRESSION)])
    return _table(f"No regression on the real sample at 64 rings (default; at most "
                  f"{NO_REGRESSION} below the first edition)",
                  ["region, frames", "measure", "second edition", "first edition", "change",
                   "met"], rows)


def paper_comparison(runs: Path, presets: list[str], ck: dict[str, str]) -> str:
    rows = []
    for label, setup in _simulated_setups(presets):
        report = _report(runs, setup)
        if report is None:
            rows.append([label, "not scored", "", "", ""])
            continue
        second = report["second_region"]
        diff = table_sum(_row(report, ck["default"]), second)
        ed = table_sum(_row(report, ck["ed-base"]), second)
        rows.append([label, f"{diff:.1f}", f"{ed:.1f}", f"{diff - ed:+.1f}", _met(diff > ed)])
    return _table("The paper's comparison: the sum of the twelve Table 2 values (Ord.), raw "
                  "output", ["setup", "Diff.2 Ext2", "ED Base", "difference", "met"], rows)


def calibration(runs: Path, presets: list[str], ck: dict[str, str]) -> str:
    rows = []
    for model, label, report in _scored(runs, presets):
        if report is None:
            continue
        summary = _row(report, ck[model], calibrated=True)["summary"]
        ece = [e for f, e in zip(summary["frames"], summary["per_frame"]["all"]["ece"])
               if f > summary["t0_frame"]]
        worst = max(e for e in ece if e is not None)
        rows.append([model, label, " ".join(f"{e:.3f}" for e in ece), f"{worst:.3f}",
                     _met(worst <= ECE_BOUND)])
    return _table(f"Calibration: ECE per horizon, calibrated rows (at most {ECE_BOUND})",
                  ["model", "setup", "horizons 1..10", "worst", "met"], rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--presets", nargs="+", required=True)
    ap.add_argument("--checkpoint", nargs="+", required=True, metavar="NAME=PATH",
                    help="the checkpoints as ogm-eval was given them: default, realtime, "
                         "ed-base and edition1 (the replaced default)")
    a = ap.parse_args(argv)
    ck = dict(item.split("=", 1) for item in a.checkpoint)
    missing = {"default", "realtime", "ed-base", "edition1"} - set(ck)
    if missing:
        ap.error(f"--checkpoint needs {sorted(missing)}")
    print("\n".join([streaming_against_exact(a.runs), leads(a.runs, a.presets, ck),
                     no_regression(a.runs, ck), paper_comparison(a.runs, a.presets, ck),
                     calibration(a.runs, a.presets, ck)]))
    latency = a.runs / "latency.txt"
    if latency.is_file():
        print("### Latency (ogm-bench runtime, the first edition's models beside the second's)\n")
        print(latency.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
