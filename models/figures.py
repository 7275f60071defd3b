"""Figures of an evaluation, laid out like the paper's Figures 6 and 7, plus calibration plots.

Colours (the paper's): a predicted grid is compared cell by cell with its target, true positive
green, false positive blue, false negative red, true negative black; cells the target did not see
are grey (lighter where the prediction says occupied: a guess into the occlusion). Observed grids
are white (occupied) on black (free), grey where unseen. Compensation matrices are green where
positive (occupancy added), red where negative (occupancy cleared), brightness ``|value|``.

Uses matplotlib's object API (``matplotlib.figure.Figure``), never pyplot, so no global backend
or figure state is touched.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ogm_datasets.images import compensation_image, observed_image, outcome_image


@dataclass(frozen=True)
class PanelSet:
    """What one predictor produced for one segment: ``probs`` ``(T - 1, H, W)`` for frames 2..T,
    ``compensation`` likewise (Diff models) or None."""

    name: str
    probs: np.ndarray
    compensation: np.ndarray | None


def _show(ax: Any, img: np.ndarray) -> None:
    ax.imshow(img, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])


def sequence_figure(segment: Mapping[str, np.ndarray], panels: Sequence[PanelSet], path: Path,
                    title: str = "") -> Path:
    """Figure 6: row ``i`` shows observed frame ``i + 1`` (init-phase) and, for every predictor,
    its prediction of frame ``t0 + 1 + i`` (and its compensation matrix, when it has one)."""
    ogm, visible = segment["ogm"].astype(bool), segment["visible"].astype(bool)
    t0 = int(segment["t0_index"])
    T = ogm.shape[0]
    tau_i, tau_p = t0 + 1, T - t0 - 1
    columns: list[tuple[str, Any]] = [("Init-phase", None)]
    for p in panels:
        columns.append((p.name, ("probs", p)))
        if p.compensation is not None:
            columns.append(("Comp. mat.", ("comp", p)))
    rows = max(tau_i, tau_p)
    fig = Figure(figsize=(1.6 * len(columns) + 0.4, 1.6 * rows + 0.6))
    axes = fig.subplots(rows, len(columns), squeeze=False)
    for i in range(rows):
        for j, (name, what) in enumerate(columns):
            ax = axes[i, j]
            if what is None:
                if i < tau_i:
                    _show(ax, observed_image(ogm[i], visible[i]))
                    ax.set_ylabel(f"frame {i + 1}", fontsize=7)
                else:
                    ax.axis("off")
            elif i < tau_p:
                kind, p = what
                f = t0 + i  # prediction of frame t0 + 2 + i (1-based) is probs index t0 + i
                frame = f + 2
                if kind == "probs":
                    _show(ax, outcome_image(p.probs[f], ogm[frame - 1], visible[frame - 1]))
                else:
                    _show(ax, compensation_image(p.compensation[f]))
                if j == 1:
                    ax.set_ylabel(f"frame {frame}", fontsize=7)
            else:
                ax.axis("off")
            if i == 0:
                ax.set_title(name, fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def last_frame_figure(segment: Mapping[str, np.ndarray], panels: Sequence[PanelSet], path: Path,
                      title: str = "") -> Path:
    """Figure 7: the last observed frame next to every predictor's last predicted frame."""
    ogm, visible = segment["ogm"].astype(bool), segment["visible"].astype(bool)
    t0 = int(segment["t0_index"])
    T = ogm.shape[0]
    fig = Figure(figsize=(3.2 * (len(panels) + 1), 3.6))
    axes = fig.subplots(1, len(panels) + 1, squeeze=False)[0]
    _show(axes[0], observed_image(ogm[t0], visible[t0]))
    axes[0].set_title(f"Init-phase (frame {t0 + 1})", fontsize=9)
    for ax, p in zip(axes[1:], panels):
        _show(ax, outcome_image(p.probs[-1], ogm[T - 1], visible[T - 1]))
        ax.set_title(f"{p.name} (frame {T})", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def reliability_figure(bins_by_name: Mapping[str, Sequence[Mapping[str, Any]]], path: Path,
                       title: str = "") -> Path:
    """Reliability diagram (observed frequency against mean predicted probability per bin) over a
    histogram of cell counts per bin, one line per predictor."""
    fig = Figure(figsize=(5.5, 6.0))
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    top.plot([0, 1], [0, 1], color="0.6", linestyle="--", linewidth=1, label="perfect")
    width = 1.0 / max(len(b) for b in bins_by_name.values())
    for n, (name, bins) in enumerate(bins_by_name.items()):
        used = [b for b in bins if b["count"]]
        top.plot([b["mean_prob"] for b in used], [b["frequency"] for b in used], marker="o",
                 markersize=3, linewidth=1.2, label=name)
        offset = width * (n + 0.5) / (len(bins_by_name) + 1)
        bottom.bar([b["low"] + offset for b in used], [b["count"] for b in used],
                   width=width / (len(bins_by_name) + 1), log=True)
    top.set_ylabel("observed frequency")
    top.set_xlim(0, 1)
    top.set_ylim(0, 1)
    top.legend(fontsize=7)
    bottom.set_xlabel("predicted probability")
    bottom.set_ylabel("cells")
    if title:
        top.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def per_frame_figure(per_frame_by_name: Mapping[str, Mapping[str, Sequence[float | None]]],
                     frames: Sequence[int], t0_frame: int, path: Path, title: str = "") -> Path:
    """%TP, %TN and S100 against the target frame, one line per predictor; the dotted line marks
    the last observed frame."""
    fig = Figure(figsize=(11, 3.4))
    axes = fig.subplots(1, 3)
    for ax, (key, label) in zip(axes, (("tp", "%TP"), ("tn", "%TN"), ("s100", "S100"))):
        for name, pf in per_frame_by_name.items():
            ys = [np.nan if v is None else v for v in pf[key]]
            ax.plot(frames, ys, marker=".", linewidth=1, label=name)
        ax.axvline(t0_frame + 0.5, color="0.5", linestyle=":")
        ax.set_xlabel("target frame")
        ax.set_title(label, fontsize=9)
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path
