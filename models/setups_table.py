"""``ogm-table setups``: one row per sensor setup from ``ogm-eval`` reports, the model beside
persistence and constant velocity.

    ogm-table setups hdl64e=/work/runs/setups/hdl64e kitti16=/work/runs/setups/kitti16 ... \\
        [--out docs/setups.md]

Each ``NAME=DIR`` is a folder ``ogm-eval --baselines`` wrote (its ``report.json``), usually one
dataset of one lidar preset or one ring count. The figures are the paper's protocol on the
prediction frames, raw output at 0.5: the whole grid's TP + TN + S100 and the dynamic cells'
balanced accuracy ((TP + TN) / 2), each with the report's 95 % interval over segments, and the
model's margin over constant velocity with its paired interval (reports that have one). The
setups column says which lidars and mounting heights the dataset's drives used, and a report
made with ``--outside-limits`` says so in the last column.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ogm_infer.errors import ConfigError

from .cli_errors import report_errors

PHASE = "prediction"
COLUMNS = ("setup", "segments", "lidars, heights", "model TP+TN+S100", "persistence",
           "model dynamic balanced", "constant velocity dynamic", "margin over c.v.",
           "outside the model's limits")


def _predictor(report: dict[str, Any], kind: str, name_starts: str) -> dict[str, Any]:
    for p in report["predictors"]:
        # The first (raw) model row, not its calibrated twin: the protocol scores raw output.
        if (p["kind"] == kind and p["name"].startswith(name_starts)
                and "calibration" not in (p.get("config") or {})):
            return p
    raise ConfigError(f"the report has no {kind} {name_starts!r} row (run ogm-eval --baselines)")


def _value(p: dict[str, Any], measure: str) -> dict[str, float]:
    return p["summary"]["derived"][PHASE][measure]


def _setups(report: dict[str, Any]) -> str:
    setups = report.get("sensor_setups") or {}
    if not setups:
        return "the dataset's own (one setup)"
    lidars = sorted({s["lidar"]["name"] for s in setups.values() if s.get("lidar")}) or ["-"]
    heights = [s["sensor_height"] for s in setups.values()]
    return f"{', '.join(lidars)}; {min(heights):.2f}-{max(heights):.2f} m"


def _margin(model: dict[str, Any], cv: dict[str, Any], unpaired: float) -> str:
    """The model's dynamic-cell lead over constant velocity, with its paired interval over the
    segments when the report has one."""
    paired = (model.get("paired_vs_baselines") or {}).get(cv["name"])
    if paired is None:
        return f"{unpaired:+.1f}"
    m = paired[PHASE]["dynamic_balanced"]
    return f"{m['value']:+.1f} [{m['low']:+.1f}, {m['high']:+.1f}]"


def setup_row(name: str, report: dict[str, Any]) -> list[str]:
    """The table's row for one report."""
    model = _predictor(report, "model", "")
    persistence = _predictor(report, "baseline", "Persistence")
    cv = _predictor(report, "baseline", "Constant velocity")
    whole, dyn = _value(model, "sum_all"), _value(model, "dynamic_balanced")
    cv_dyn = _value(cv, "dynamic_balanced")
    outside = report.get("outside_limits")
    return [name, str(report["dataset"]["segments"]), _setups(report),
            f"{whole['value']:.1f} [{whole['low']:.1f}, {whole['high']:.1f}]",
            f"{_value(persistence, 'sum_all')['value']:.1f}",
            f"{dyn['value']:.1f} [{dyn['low']:.1f}, {dyn['high']:.1f}]",
            f"{cv_dyn['value']:.1f} [{cv_dyn['low']:.1f}, {cv_dyn['high']:.1f}]",
            _margin(model, cv, dyn["value"] - cv_dyn["value"]),
            "yes: " + outside["reason"] if outside else "no"]


def setups_table(reports: list[tuple[str, dict[str, Any]]]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(setup_row(name, r)) + " |" for name, r in reports]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ogm-table setups", description=__doc__.split("\n\n")[0])
    p.add_argument("reports", nargs="+", metavar="NAME=DIR",
                   help="a row's name and the folder ogm-eval --baselines wrote")
    p.add_argument("--out", type=Path, help="write the table here (default: print it)")
    args = p.parse_args(argv)

    def run() -> int:
        reports = []
        for item in args.reports:
            name, sep, folder = item.partition("=")
            if not sep or not name or not folder:
                raise ConfigError(f"{item!r}: give NAME=DIR")
            path = Path(folder) / "report.json"
            try:
                reports.append((name, json.loads(path.read_text())))
            except (OSError, json.JSONDecodeError) as e:
                raise ConfigError(f"{path}: cannot read the report: {e}") from None
        table = setups_table(reports)
        if args.out:
            args.out.write_text(table)
        else:
            sys.stdout.write(table)
        return 0

    return report_errors("ogm-table setups", run)


if __name__ == "__main__":
    sys.exit(main())
