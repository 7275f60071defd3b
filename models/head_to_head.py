"""``ogm-table head-to-head``: several seeds of two (or more) configurations, side by side, from one ``ogm-eval`` report.

    ogm-eval --data TEST --checkpoint RUNS/*/best.pt --baselines --out EVAL
    ogm-table head-to-head EVAL/report.json [--out EVAL/head_to_head.md]

Rows of the report are grouped by the model's paper name (``Diff.2 Ext2``, ``ED Base``, ...) and,
where the runs differ in their loss, by that too, so that each group is one configuration trained
with several seeds. For every Table 2 value (%TP, %TN, S100 over the whole grid and over the
second region, whole sequence and prediction phase), for the sum of those twelve values (the sum
``ogm-eval`` ranks ``Ord.`` by) and for the compensation measure, it prints the mean over seeds,
the spread (min-max) and each seed's value. Baselines (persistence, constant velocity) appear
as one-run groups. The figures are the report's own; nothing is recomputed.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ogm_models.evaluate import table_columns, table_sum
from ogm_models.losses import LossConfig

def _value(row: dict[str, Any], region: str, horizon: str, measure: str) -> float | None:
    return row["summary"]["regions"][region][horizon][measure]["value"]


def _group_key(row: dict[str, Any]) -> str:
    train = (row.get("config") or {}).get("train_config") or {}
    loss = train.get("loss")
    # ogm-eval tells rows of one configuration apart by appending their checkpoint to the name.
    name = f"{row['model']} {row['cfg']}" if row["cfg"] != "-" else row["model"]
    if ((row.get("config") or {}).get("model") or {}).get("learner_skip"):
        name += " skip learner"
    if loss:
        # Loss weights that differ from the paper's cost tell recipes apart.
        paper = LossConfig()
        changed = [f"{k.removesuffix('_weight')} {loss[k]:g}"
                   for k in ("l2_weight", "msssim_weight", "difference_weight")
                   if k in loss and loss[k] != getattr(paper, k)]
        if changed:
            name += f" ({', '.join(changed)})"
    return name


def _seed(row: dict[str, Any]) -> str:
    train = (row.get("config") or {}).get("train_config") or {}
    return str(train.get("seed", "-"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-table head-to-head", description=__doc__.split("\n\n")[0])
    ap.add_argument("report", type=Path)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    report = json.loads(args.report.read_text())
    second = report["second_region"]
    cols = table_columns(second)
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in report["predictors"]:
        groups[_group_key(row)].append(row)

    lines = [f"Dataset: `{report['dataset']['root']}`, {report['dataset']['segments']} segments; "
             f"second region: {second}. Mean over seeds [min-max] (seeds).", ""]
    header = ["measure"] + [f"{k} (n={len(v)})" for k, v in groups.items()]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]

    def cell(values: list[float | None], digits: int = 1) -> str:
        v = [x for x in values if x is not None]
        if not v:
            return "–"
        if len(v) == 1:
            return f"{v[0]:.{digits}f}"
        return (f"{np.mean(v):.{digits}f} [{min(v):.{digits}f}–{max(v):.{digits}f}] "
                f"({', '.join(f'{x:.{digits}f}' for x in v)})")

    for r, h, m in cols:
        label = f"{r} {h} %{m.upper()}" if m != "s100" else f"{r} {h} S100"
        lines.append(f"| {label} | " + " | ".join(
            cell([_value(row, r, h, m) for row in rows]) for rows in groups.values()) + " |")
    sums = {k: [table_sum(row, second) for row in rows] for k, rows in groups.items()}
    lines.append("| **sum of the twelve (Ord.)** | " + " | ".join(cell(s) for s in sums.values()) + " |")
    for field, digits in (("ratio", 2), ("changed_mean", 3), ("unchanged_mean", 3)):
        vals = []
        for rows in groups.values():
            vals.append(cell([row["compensation"][field]["value"] if row.get("compensation") else None
                              for row in rows], digits))
        lines.append(f"| compensation {field} | " + " | ".join(vals) + " |")
    lines.append("| seeds | " + " | ".join(", ".join(_seed(r) for r in rows)
                                          for rows in groups.values()) + " |")
    text = "\n".join(lines) + "\n"
    if args.out is not None:
        args.out.write_text(text)
    print(text)
    return 0
