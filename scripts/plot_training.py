"""Training curve of an ogm-train run (loss and validation loss against steps), as a PNG.

    python scripts/plot_training.py RUN_DIR --out docs/img/default_training_curve.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ogm_models.train import read_train_log

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    log = read_train_log(args.run / "train_log.csv")
    rows = log.rows
    step = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    ax.plot(step, [float(r["loss"]) for r in rows], lw=0.8, alpha=0.6, label="training loss (crops)")
    if "ce" in rows[0]:
        ax.plot(step, [float(r["ce"]) for r in rows], lw=0.8, alpha=0.6, label="cross-entropy term")
    val = [(int(r["step"]), float(r["val_loss"])) for r in rows if r["val_loss"]]
    if val:
        ax.plot(*zip(*val), "o-", color="black", label="validation loss (full grids)")
    ax.set_xlabel("step (batch of 4 segments)")
    ax.set_ylabel("loss")
    ax.set_title(f"{args.run.name}: {rows[-1]['step']} steps, {log.wall_s / 60:.0f} min of training "
                 f"on one CPU thread")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
