"""``ogm-table curves``: the training curve of an ogm-train run, or of runs that continue one another (a segment stage,
then a stream fine-tune started with ``--init-from``), as one PNG.

    ogm-table curves RUN_DIR --out docs/img/default_training_curve.png
    ogm-table curves SEGMENT_RUN STREAM_RUN --out docs/img/models/realtime_curve.png

Each later run's steps continue after the one before it. Every stage's validation loss is drawn
on its own: a segment stage is validated on segments, a stream stage on streams, so the two
losses are not on one scale.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ogm_models.train_log import read_train_log

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def _kind(run: Path) -> str:
    """"streams" or "segments", from the run's own config (its training data)."""
    cfg = run / "train_config.json"
    data = cfg.read_text() if cfg.is_file() else ""
    return "streams" if "stream" in data else "segments"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-table curves", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, nargs="+", help="run folders, in training order")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--title", help="default: the runs' names")
    args = ap.parse_args(argv)
    fig, ax = plt.subplots(figsize=(7.5, 3.8), dpi=110)
    offset, wall_s, colours = 0, 0.0, ("black", "tab:red", "tab:green")
    for i, run in enumerate(args.runs):
        log = read_train_log(run / "train_log.csv")
        rows, kind = log.rows, _kind(run)
        step = [offset + int(r["step"]) for r in rows]
        ax.plot(step, [float(r["loss"]) for r in rows], lw=0.8, alpha=0.5, color=f"C{2 * i}",
                label=f"{run.name}: training loss ({kind}, crops)")
        val = [(offset + int(r["step"]), float(r["val_loss"])) for r in rows if r["val_loss"]]
        if val:
            ax.plot(*zip(*val), "o-", ms=3, color=colours[i % len(colours)],
                    label=f"{run.name}: validation loss ({kind}, full grids)")
        if i:
            ax.axvline(offset, color="grey", lw=0.8, ls="--")
        offset, wall_s = step[-1], wall_s + log.wall_s
    ax.set_xlabel("step (batch of 4: segments, then streams)" if len(args.runs) > 1
                  else "step (batch of 4)")
    ax.set_ylabel("loss")
    title = args.title or " + ".join(r.name for r in args.runs)
    ax.set_title(f"{title}: {offset} steps, {wall_s / 60:.0f} min of training", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}")
    return 0
