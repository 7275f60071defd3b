"""Where a Diff model loses a mover in the prediction phase: the learner or the classifier.

    python scripts/diagnose_movers.py CHECKPOINT [CHECKPOINT ...] --labels ... --data VAL \
        --segments 12 --out movers.json --plot movers.png

On full grids of ``--segments`` segments of a dataset (validation drives only), over the
prediction frames and their dynamic cells (``ogm_evaluation.metrics``: visible in the
target and in the last observed grid, occupancy differs), split into the cells a mover
*enters* (occupied in the target, free in the last observed grid) and the cells it *leaves*
(the reverse), it prints what each stage of a step does there:

* the mean input the step was given (the last observed grid, then the fed-back probability),
* the mean signed compensation the learner adds,
* the mean probability the classifier returns, and %TP (entered) / %TN (left) at 0.5,

for the learned compensation and for fields put in its place on the prediction steps, each
through the trained classifier:

* ``oracle``: ``clip(target - input, -1, 1)``, the field that makes ``input + compensation``
  the next grid exactly; what the classifier does when the learner is perfect;
* ``oracle entering only``: the learned field, with the oracle's value where the oracle is
  positive (where occupancy should appear);
* ``oracle first step only``: the oracle on the first prediction step (whose input is the last
  observed grid), the learned field after it; whether the chain carries a mover on once it has
  been placed once;
* ``zero``: no compensation; what the classifier's own state carries;
* ``constant velocity's change``: constant velocity's signed change from the step's input frame
  to its target frame (:class:`ogm_infer.advection.ConstantVelocity`, from the last two observed
  grids only, so a predictor could use it); ``learned + constant velocity's change``: both added,
  clipped to [-1, 1]; ``constant velocity's grid``: ``clip(cv - input, -1, 1)``, the field that
  hands the classifier constant velocity's grid of the target frame.

If the oracle places the mover and the learned field does not, the learner is what fails; if the
oracle does not either, the classifier does not follow its input there.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ogm_infer.advection import batch_constant_velocity
from ogm_infer.features import FarnebackParams, batch_motion_features
from ogm_models.checkpoint import load_checkpoint
from ogm_models.diagnose import farneback_params, load_segments
from ogm_models.nets import DiffNet
from ogm_models.rollout import rollout

Edit = Callable[[int, Tensor, Tensor], Tensor]   # (step j, step input, learned field) -> field


class _FieldSwap:
    """Hooks on the learner that record each step's input, its learned field and the field
    handed to the classifier: ``edit(j, input, learned)``, or the learned one. With ``threshold_from`` set, the steps from
    that one on see their fed-back input thresholded at 0.5, the learner (grid and motion
    features) and the classifier alike, as if it were an observed grid."""

    def __init__(self, net: DiffNet, feature_kind: str, farneback: FarnebackParams,
                 threshold_from: int | None = None) -> None:
        self.edit: Edit | None = None
        self.inputs: list[Tensor] = []
        self.learned: list[Tensor] = []
        self.given: list[Tensor] = []
        self.feature_kind, self.farneback = feature_kind, farneback
        self.threshold_from = threshold_from
        self._shift: Tensor | None = None
        net.diff_learner.register_forward_pre_hook(self._learner_input)
        net.diff_learner.register_forward_hook(self._learner_output)
        net.classifier.register_forward_pre_hook(self._classifier_input)

    def _learner_input(self, module: Any, args: tuple[Tensor, ...]):
        j = len(self.learned)
        self._shift = None
        if self.threshold_from is None or j < self.threshold_from:
            return None
        x = args[0]
        hard = (x >= 0.5).to(x.dtype)
        self._shift = hard - x
        rest = args[1:]
        if self.feature_kind != "none":
            prev = self.inputs[-1][:, 0].cpu().numpy()
            feats = batch_motion_features(self.feature_kind, prev, hard[:, 0].cpu().numpy(),
                                          self.farneback)
            rest = (torch.from_numpy(feats).to(x.dtype), *rest[1:])
        return (hard, *rest)

    def _learner_output(self, module: Any, args: tuple[Tensor, ...], outputs: tuple[Tensor, ...]):
        j = len(self.learned)
        x, comp = args[0], outputs[0]
        self.inputs.append(x.detach())
        self.learned.append(comp.detach())
        if self.edit is not None:
            comp = self.edit(j, x, comp)
        self.given.append(comp.detach())
        return (comp, *outputs[1:])

    def _classifier_input(self, module: Any, args: tuple[Tensor, ...]):
        # The step adds the compensation to the grid it was given; swap in the thresholded one.
        return None if self._shift is None else (args[0] + self._shift, *args[1:])

    def reset(self) -> None:
        self.inputs.clear()
        self.learned.clear()
        self.given.clear()


def _region_means(mask: Tensor, **values: Tensor) -> dict[str, Any]:
    """Means over ``mask`` (``(N, S, H, W)``), over all steps and per prediction step."""
    n, per_step_n = mask.sum(), mask.sum(dim=(0, 2, 3))
    out: dict[str, Any] = {"cells": int(n)}
    for name, v in values.items():
        out[name] = float((v * mask).sum() / n.clamp(min=1))
        out[f"{name} per step"] = [float(x) for x in
                                   (v * mask).sum(dim=(0, 2, 3)) / per_step_n.clamp(min=1)]
    return out


def diagnose_movers(checkpoint: str, data: str, segments: int,
                    threshold_feedback: bool = False) -> dict[str, Any]:
    ck = load_checkpoint(checkpoint)
    net = ck.model.eval()
    if not isinstance(net, DiffNet):
        raise SystemExit(f"{checkpoint}: {ck.config.name} has no compensation")
    farneback = farneback_params(ck.metadata)
    grids, visible, tau_i = load_segments(data, segments)
    t0 = tau_i - 1                       # index of the last observed frame
    steps = slice(t0, grids.shape[1] - 1)  # steps predicting frames t0 + 1 .. T (0-based t0 + 1..)
    target = grids[:, t0 + 1:]
    tvis = visible[:, t0 + 1:]
    ref, rvis = grids[:, t0:t0 + 1], visible[:, t0:t0 + 1]
    both = tvis * rvis
    entered = both * (target > 0.5) * (ref < 0.5)
    left = both * (target < 0.5) * (ref > 0.5)
    static_occ = both * (target > 0.5) * (ref > 0.5)

    def oracle(j: int, x: Tensor, learned: Tensor) -> Tensor:
        return (grids[:, j + 1:j + 2] - x).clamp(-1.0, 1.0)

    cvs = batch_constant_velocity(grids[:, t0].numpy(), grids[:, t0 - 1].numpy() if t0 else None,
                                  farneback)
    cv_grid = [torch.from_numpy(np.stack([cv.grid(n) for cv in cvs]))[:, None]
               for n in range(grids.shape[1] - t0)]

    def cv_change(j: int) -> Tensor:
        return cv_grid[j - t0 + 1] - cv_grid[j - t0]

    predicting = lambda j: j >= t0  # noqa: E731 - steps whose target is a prediction frame
    variants: dict[str, Edit | None] = {
        "learned": None,
        "oracle": lambda j, x, c: oracle(j, x, c) if predicting(j) else c,
        "oracle entering only": lambda j, x, c: (torch.where(oracle(j, x, c) > 0, oracle(j, x, c), c)
                                                 if predicting(j) else c),
        "oracle first step only": lambda j, x, c: oracle(j, x, c) if j == t0 else c,
        "zero": lambda j, x, c: torch.zeros_like(c) if predicting(j) else c,
        "constant velocity's change": lambda j, x, c: cv_change(j) if predicting(j) else c,
        "learned + constant velocity's change": lambda j, x, c: ((c + cv_change(j)).clamp(-1.0, 1.0)
                                                                 if predicting(j) else c),
        "constant velocity's grid": lambda j, x, c: ((cv_grid[j - t0 + 1] - x).clamp(-1.0, 1.0)
                                                     if predicting(j) else c),
    }
    swap = _FieldSwap(net, ck.config.features, farneback, t0 + 1 if threshold_feedback else None)
    report: dict[str, Any] = {"checkpoint": str(checkpoint), "model": ck.config.name,
                              "data": str(data), "segments": int(len(grids)),
                              "threshold_feedback": threshold_feedback, "variants": {}}
    with torch.no_grad():
        for name, edit in variants.items():
            swap.reset()
            swap.edit = edit
            out = rollout(net, grids, tau_i, farneback=farneback)
            x = torch.stack(swap.inputs[steps], dim=1)[:, :, 0]
            field = torch.stack(swap.given[steps], dim=1)[:, :, 0]
            p = out.probs[:, steps]
            hit = (p >= 0.5).float()
            r = {"entered": _region_means(entered, input=x, compensation=field, prob=p, occupied=hit),
                 "left": _region_means(left, input=x, compensation=field, prob=p, occupied=hit),
                 "static occupied": _region_means(static_occ, input=x, compensation=field, prob=p,
                                                  occupied=hit)}
            r["dynamic %TP"] = 100 * r["entered"]["occupied"]
            r["dynamic %TN"] = 100 * (1 - r["left"]["occupied"])
            r["dynamic balanced"] = (r["dynamic %TP"] + r["dynamic %TN"]) / 2
            report["variants"][name] = r
    return report


def _print(rep: dict[str, Any]) -> None:
    print(f"{rep['label']}: {rep['model']} on {rep['segments']} segments of {rep['data']}, "
          f"prediction frames" + (", fed-back inputs thresholded" if rep["threshold_feedback"] else ""))
    print(f"{'field':36s} {'region':16s} {'cells':>7s} {'input':>7s} {'comp':>7s} {'prob':>7s} "
          f"{'occ@0.5':>8s}")
    for name, r in rep["variants"].items():
        for region in ("entered", "left", "static occupied"):
            m = r[region]
            print(f"{name:36s} {region:16s} {m['cells']:7d} {m['input']:7.3f} {m['compensation']:+7.3f} "
                  f"{m['prob']:7.3f} {100 * m['occupied']:7.1f}%")
        for region in ("entered", "left"):
            print(f"{'':36s} {region + ' comp per step':24s}"
                  + " ".join(f"{c:+.2f}" for c in r[region]["compensation per step"]))
        print(f"{name:36s} dynamic %TP {r['dynamic %TP']:.1f} %TN {r['dynamic %TN']:.1f} "
              f"balanced {r['dynamic balanced']:.1f}")


def _plot(reports: list[dict[str, Any]], out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {"entered": "cells a mover enters", "left": "cells a mover leaves",
              "static occupied": "cells occupied in both"}
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), sharey=True)
    for ax, region in zip(axes, titles):
        for i, rep in enumerate(reports):
            learned = rep["variants"]["learned"]
            per_step = learned[region]["compensation per step"]
            frames = range(11, 11 + len(per_step))
            ax.plot(frames, per_step, "o-", color=f"C{i}",
                    label=f"{rep['label']} (dynamic balanced {learned['dynamic balanced']:.1f})")
        oracle = reports[0]["variants"]["oracle"]
        ax.plot(frames, oracle[region]["compensation per step"], "--", color="grey",
                label=f"oracle field, {reports[0]['label']}'s classifier "
                      f"(dynamic balanced {oracle['dynamic balanced']:.1f})")
        ax.axhline(0, color="black", lw=0.6)
        ax.set_title(titles[region])
        ax.set_xlabel("predicted frame")
    axes[0].set_ylabel("mean compensation")
    fig.suptitle(f"{Path(reports[0]['data']).name}: frame 11's input is the last observed grid, later "
                 f"inputs are fed back", fontsize=9)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=1, frameon=False, fontsize=8)
    fig.tight_layout(rect=(0, 0.08 + 0.05 * len(labels), 1, 1))
    fig.savefig(out, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--labels", nargs="+", help="one per checkpoint (default: the paths)")
    ap.add_argument("--data", required=True, help="validation dataset (never the test drives)")
    ap.add_argument("--segments", type=int, default=12)
    ap.add_argument("--threshold-feedback", action="store_true",
                    help="a probe, not the runtime: fed-back inputs thresholded at 0.5")
    ap.add_argument("--threads", type=int)
    ap.add_argument("--out", type=Path, help="JSON report")
    ap.add_argument("--plot", type=Path, help="PNG: each checkpoint's field per predicted frame")
    args = ap.parse_args(argv)
    labels = args.labels or args.checkpoints
    if len(labels) != len(args.checkpoints):
        ap.error(f"{len(args.checkpoints)} checkpoints but {len(labels)} labels")
    if args.threads:
        torch.set_num_threads(args.threads)
    reports = []
    for checkpoint, label in zip(args.checkpoints, labels):
        rep = diagnose_movers(checkpoint, args.data, args.segments, args.threshold_feedback)
        rep["label"] = label
        _print(rep)
        reports.append(rep)
    if args.out:
        args.out.write_text(json.dumps(reports, indent=1))
    if args.plot:
        _plot(reports, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
