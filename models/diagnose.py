"""Why a Diff model's compensation is (or is not) a motion field: what the loss asks of it.

    python -m ogm_models.diagnose runs/diff2_diff/best.pt --data VAL --segments 6 --out diag.json

On full grids of ``--segments`` segments of a dataset (validation drives only), with the
checkpoint's own loss configuration (or ``--l2-weight`` / ``--msssim-weight``), it measures:

* **gradient reaching the learner**: for each loss term (cross-entropy through the classifier,
  the weighted L2 term, the weighted MS-SSIM term) the gradient with respect to every step's
  compensation, as mean |gradient| per cell on the init-phase steps' *changed* cells (occupancy
  differs between input and target, both visible) and *unchanged* cells, and on the prediction
  steps; and the norm of each term's gradient on the learner's and the classifier's parameters;
* **tanh saturation**: the decoder's pre-activation ``z`` (``compensation = tanh(z)``): its mean,
  spread, the share of cells with ``|z| > 2`` (where ``tanh' < 0.07``), and how uniform each
  step's field is (spatial standard deviation over |spatial mean|);
* **what the classifier alone can absorb**: the loss terms with the learned compensation, with
  it replaced by each step's spatial mean (a uniform field), by zero, and by the field the
  paper describes (``target - input`` on the init-phase steps, the learned one after them),
  each through the trained classifier; and the compensation measure of the learned field.

Everything is a measurement on the given data; the report is JSON (and a short text summary).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ogm_datasets.segments import read_segment
from ogm_evaluation.metrics import compensation_counts, compensation_measures

from .checkpoint import load_checkpoint
from .dataset import open_dataset
from .losses import LossConfig, balanced_bce
from .nets import DiffNet
from .rollout import rollout
from .batch_loss import segment_loss

SATURATED = 2.0  # |z| beyond which tanh'(z) < 0.071


def load_segments(data: str, count: int) -> tuple[Tensor, Tensor, int]:
    """``count`` segments spread evenly over a dataset: grids and visibility ``(N, T, H, W)``
    float32, and ``tau_i`` (the observed steps)."""
    info = open_dataset(data)
    recs = info.records
    picks = np.unique(np.linspace(0, len(recs) - 1, min(count, len(recs))).round().astype(int))
    segs = [read_segment(info.root / recs[i].file) for i in picks]
    grids = torch.from_numpy(np.stack([s["ogm"] for s in segs]).astype(np.float32))
    visible = torch.from_numpy(np.stack([s["visible"] for s in segs]).astype(np.float32))
    return grids, visible, int(segs[0]["t0_index"]) + 1


class _Capture:
    """Forward hooks on the learner: keep every step's compensation and pre-tanh output, and
    optionally replace the compensation the classifier sees (``edit(step, comp) -> comp``)."""

    def __init__(self, net: DiffNet) -> None:
        self.comps: list[Tensor] = []
        self.pre: list[Tensor] = []
        self.edit: Callable[[int, Tensor], Tensor] | None = None
        net.diff_learner.decoder.register_forward_hook(lambda m, i, o: self.pre.append(o.detach()))
        net.diff_learner.register_forward_hook(self._learner)

    def _learner(self, module: Any, inputs: Any, outputs: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        comp = outputs[0]
        if self.edit is not None:
            comp = self.edit(len(self.comps), comp)
        self.comps.append(comp)
        return (comp, *outputs[1:])

    def reset(self) -> None:
        self.comps.clear()
        self.pre.clear()


def weighted_terms(out: Any, grids: Tensor, visible: Tensor, loss: LossConfig,
                   tau_i: int) -> dict[str, Tensor]:
    """Each term of the training cost (:func:`ogm_loss`, so every option of ``loss`` applies) as
    it enters the total: weighted, and MS-SSIM as ``1 - MS-SSIM``."""
    t = segment_loss(out, grids, visible, loss, tau_i)
    terms = {"ce": t.ce, "l2": loss.l2_weight * t.l2, "msssim": loss.msssim_weight * (1.0 - t.msssim)}
    if t.difference is not None:
        terms["difference"] = loss.difference_weight * t.difference
    if t.dynamic is not None:
        terms["dynamic"] = loss.dynamic_weight * t.dynamic
    return terms


def diagnose(checkpoint: str, data: str, segments: int = 6, loss: LossConfig | None = None,
             threads: int | None = None) -> dict[str, Any]:
    if threads is not None:
        torch.set_num_threads(threads)
    ck = load_checkpoint(checkpoint)
    net = ck.model.eval()
    if not isinstance(net, DiffNet):
        raise SystemExit(f"{checkpoint}: {ck.config.name} has no compensation matrix")
    train_cfg = ck.metadata.get("train_config", {})
    if loss is None:
        loss = LossConfig.from_dict(train_cfg.get("loss", {}))
    grids, visible, tau_i = load_segments(data, segments)
    cap = _Capture(net)
    ogm_np, vis_np = grids.numpy().astype(bool), visible.numpy().astype(bool)
    steps = grids.shape[1] - 1

    # Cell classes per step j (step k = j + 1: input frame k, target frame k + 1).
    both = visible[:, :-1] * visible[:, 1:]
    changed = both * (grids[:, :-1] != grids[:, 1:]).float()
    unchanged = both - changed
    init = torch.zeros(steps, dtype=torch.bool)
    init[:tau_i] = True

    # 1. Gradient of each term with respect to each step's compensation and the parameters.
    cap.reset()
    out = rollout(net, grids, tau_i, farneback=farneback_params(ck.metadata))
    comps = list(cap.comps)
    terms = weighted_terms(out, grids, visible, loss, tau_i)
    groups = {"learner": list(net.diff_learner.parameters()),
              "classifier": list(net.classifier.parameters())}
    grad_report: dict[str, Any] = {}
    for name, term in terms.items():
        g = torch.autograd.grad(term, comps + groups["learner"] + groups["classifier"],
                                retain_graph=True, allow_unused=True)
        gc = torch.stack([x[:, 0] if x is not None else torch.zeros_like(c[:, 0])
                          for x, c in zip(g[:steps], comps)], dim=1).abs()
        pl = g[steps:steps + len(groups["learner"])]
        pc = g[steps + len(groups["learner"]):]

        def mean_on(mask: Tensor) -> float:
            return float((gc * mask).sum() / mask.sum().clamp(min=1))

        ones = torch.ones_like(gc)
        grad_report[name] = {
            "value": float(term.detach()),
            "init_changed": mean_on(changed * init[None, :, None, None]),
            "init_unchanged": mean_on(unchanged * init[None, :, None, None]),
            "prediction_steps": mean_on(ones * (~init)[None, :, None, None]),
            "learner_param_norm": _norm(pl), "classifier_param_norm": _norm(pc)}
    for name, r in grad_report.items():
        r["changed_over_unchanged"] = (r["init_changed"] / r["init_unchanged"]
                                       if r["init_unchanged"] > 0 else None)

    # 2. tanh saturation and uniformity of the learned field.
    z = torch.stack([p[:, 0] for p in cap.pre], dim=1)
    comp = out.compensation.detach()
    spatial_mean = comp.mean(dim=(-2, -1))
    spatial_std = comp.std(dim=(-2, -1))
    sat = {"z_mean": float(z.mean()), "z_std": float(z.std()),
           "share_abs_z_over_2": float((z.abs() > SATURATED).float().mean()),
           "comp_mean": float(comp.mean()), "comp_abs_mean": float(comp.abs().mean()),
           "per_step_spatial_mean": [float(x) for x in spatial_mean.mean(0)],
           "per_step_spatial_std": [float(x) for x in spatial_std.mean(0)],
           "std_over_abs_mean": float((spatial_std / spatial_mean.abs().clamp(min=1e-9)).median())}

    # 3. What the classifier does with other fields.
    learned = [c.detach() for c in comps]
    variants: dict[str, Callable[[int, Tensor], Tensor]] = {
        "learned": lambda j, c: learned[j],
        "uniform (per-step spatial mean)": lambda j, c: learned[j].mean(dim=(-2, -1), keepdim=True
                                                                      ).expand_as(c).clone(),
        "zero": lambda j, c: torch.zeros_like(c),
        "paper's field (target - input on init steps)":
            lambda j, c: (grids[:, j + 1:j + 2] - grids[:, j:j + 1]) if j < tau_i else learned[j],
    }
    absorb: dict[str, Any] = {}
    with torch.no_grad():
        for name, fn in variants.items():
            cap.reset()
            cap.edit = fn
            o = rollout(net, grids, tau_i, farneback=farneback_params(ck.metadata))
            t = weighted_terms(o, grids, visible, loss, tau_i)
            absorb[name] = {k: float(v) for k, v in t.items()}
            absorb[name]["total"] = float(sum(t.values()))
            absorb[name]["ce_init"] = float(balanced_bce(o.logits[:, :tau_i], grids[:, 1:tau_i + 1],
                                                         visible[:, 1:tau_i + 1]))
            absorb[name]["ce_prediction"] = float(balanced_bce(o.logits[:, tau_i:],
                                                               grids[:, tau_i + 1:],
                                                               visible[:, tau_i + 1:]))
        cap.edit = None
    counts = sum(compensation_counts(comp[i, :tau_i].numpy(), ogm_np[i], vis_np[i],
                                     range(1, tau_i + 1)) for i in range(len(grids)))
    ratio, ch, un = compensation_measures(counts)[0]
    return {"checkpoint": str(checkpoint), "model": ck.config.name, "step": ck.step,
            "data": str(data), "segments": int(len(grids)), "loss": loss.to_dict(),
            "changed_cells_share_init": float(changed[:, :tau_i].sum() / both[:, :tau_i].sum()),
            "gradient_wrt_compensation": grad_report, "saturation": sat,
            "classifier_with_other_fields": absorb,
            "compensation_measure": {"ratio": float(ratio), "changed_mean": float(ch),
                                     "unchanged_mean": float(un)}}


def farneback_params(metadata: dict[str, Any]):
    """The Farneback parameters a checkpoint was trained with (the defaults if it records none)."""
    from ogm_infer.features import FarnebackParams
    return FarnebackParams.from_dict(metadata["farneback"]) if "farneback" in metadata else FarnebackParams()


def _norm(grads: tuple[Tensor | None, ...]) -> float:
    return float(torch.sqrt(sum((g.square().sum() for g in grads if g is not None),
                                torch.tensor(0.0))))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ogm_models.diagnose",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--data", required=True, help="validation dataset (never the test drives)")
    ap.add_argument("--segments", type=int, default=6)
    ap.add_argument("--l2-weight", type=float)
    ap.add_argument("--msssim-weight", type=float)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    loss = None
    if args.l2_weight is not None or args.msssim_weight is not None:
        ck = load_checkpoint(args.checkpoint)
        loss = LossConfig.from_dict(ck.metadata.get("train_config", {}).get("loss", {}))
        loss = replace(loss, **{k: v for k, v in (("l2_weight", args.l2_weight),
                                                  ("msssim_weight", args.msssim_weight))
                                if v is not None})
    report = diagnose(args.checkpoint, args.data, args.segments, loss, args.threads)
    text = json.dumps(report, indent=1)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
