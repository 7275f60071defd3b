"""The whole grid against the dynamic cells: every predictor of one or more ``ogm-eval`` reports as
a point (prediction frames; x: dynamic-cell balanced accuracy (TP + TN) / 2, y: whole-grid
TP + TN + S100), with its 95 % bootstrap interval on both axes, one panel per report.

    python scripts/plot_tradeoff.py EVAL_VAL/report.json EVAL_TEST/report.json \\
        --titles "val128" "test128" --labels "w 0" "w 0.1" ... --out docs/img/tradeoff.png

``--labels`` names the predictors in report order (default: the report's names); a label
repeated across reports is the same model.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def points(report: dict) -> list[tuple[str, dict, dict]]:
    """``(name, dynamic_balanced, sum_all)`` of each predictor, prediction frames."""
    out = []
    for p in report["predictors"]:
        d = p["summary"]["derived"]["prediction"]
        out.append((p["name"], d["dynamic_balanced"], d["sum_all"]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", type=Path)
    ap.add_argument("--titles", nargs="*", default=None)
    ap.add_argument("--labels", nargs="*", default=None)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    titles = args.titles or [str(r.parent.name) for r in args.reports]
    if len(titles) != len(args.reports):
        ap.error("--titles needs one title per report")
    fig, axes = plt.subplots(1, len(args.reports), figsize=(5.2 * len(args.reports), 4.6),
                             squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, path, title in zip(axes[0], args.reports, titles):
        pts = points(json.loads(path.read_text()))
        labels = args.labels or [n for n, _, _ in pts]
        if len(labels) < len(pts):
            ap.error(f"{path}: {len(pts)} predictors, {len(labels)} labels")
        for i, ((_, dyn, whole), label) in enumerate(zip(pts, labels)):
            x, y = dyn["value"], whole["value"]
            ax.errorbar(x, y, xerr=[[x - dyn["low"]], [dyn["high"] - x]],
                        yerr=[[y - whole["low"]], [whole["high"] - y]], fmt="o",
                        color=colours[i % len(colours)], capsize=2, label=label)
        ax.set_title(title)
        ax.set_xlabel("dynamic cells (TP + TN) / 2, prediction frames")
        ax.set_ylabel("whole grid TP + TN + S100, prediction frames")
        ax.grid(alpha=0.3)
    # Below the panels, where it cannot cover a point.
    handles, names = axes[0][0].get_legend_handles_labels()
    ncol = min(4, len(names))
    rows = -(-len(names) // ncol)
    fig.legend(handles, names, fontsize=8, loc="lower center", ncol=ncol)
    fig.tight_layout(rect=(0, 0.05 * rows, 1, 1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
