"""Parity of an export: PyTorch eager (the training-side rollout) against a runtime backend
(onnxruntime by default, any registered one at any precision it runs).

Both sides run the same full rollout over ``T`` grids (``tau_i`` observed, the rest fed back),
each carrying its own state from step to step, so an error that only shows after state has
passed through several exported steps is caught. Every step's output and the final states are
compared.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ogm_infer.backends import PRECISIONS, SessionConfig
from ogm_infer.export_format import CHECKPOINT
from ogm_infer.exported_model import ExportedModel
from ogm_infer.step_loop import rollout_exact
from ogm_models.checkpoint import load_checkpoint
from ogm_models.rollout import rollout

ATOL = 1e-4
# Largest scaled difference (see ParityReport) allowed over a full fed-back rollout, per run-time
# precision, for any backend. fp32: onnxruntime stays below 1e-5 on the test models on Intel CPUs
# but reached 3.1e-4 in a state of the Farneback model on an AMD EPYC (AVX2); OpenVINO f32
# (other kernels, Winograd convolutions) reached 3.4e-4 in a state of the Farneback model, whose
# features are a discontinuous function of the fed-back grid. bf16 keeps 8 bits of mantissa and 9
# fed-back steps amplify its rounding: OpenVINO bf16 (emulated on an AVX-512 CPU without BF16:
# bf16's rounding, not AMX's kernels) reached 0.025 in probabilities and 0.081 scaled in states
# of the test models. Each tolerance is about 3x (fp32) and 2x (bf16) the worst measured.
TOLERANCE = {"fp32": 1e-3, "bf16": 0.15}


@dataclass
class ParityReport:
    """Largest absolute difference per compared tensor (``probs``, ``compensation``, each final
    state ``"<graph>/<name>"``), the largest magnitude of each reference tensor, and the number
    of steps compared. ``worst`` scales each difference by ``max(1, magnitude)``: probabilities
    and compensation are compared as they are, cell states (which grow to about 10) relatively."""

    max_abs: dict[str, float]
    steps: int
    backend: str = "onnxruntime"
    precision: str = "fp32"
    scale: dict[str, float] = field(default_factory=dict)

    def scaled(self) -> dict[str, float]:
        return {k: v / max(1.0, self.scale.get(k, 1.0)) for k, v in self.max_abs.items()}

    @property
    def worst(self) -> float:
        return max(self.scaled().values())

    def ok(self, atol: float = ATOL) -> bool:
        return self.worst <= atol


def parity(export_dir: str | Path, grids: np.ndarray, threads: int = 1,
           backend: str = "onnxruntime", precision: str | None = None) -> ParityReport:
    """Roll ``grids`` ``(N, T, H, W)`` through the export's checkpoint in PyTorch and through its
    graphs on ``backend`` at ``precision``, with ``T - tau_i`` steps of output feedback."""
    export_dir = Path(export_dir)
    model = ExportedModel.load(export_dir, backend=backend,
                               session=SessionConfig(intra_op_threads=threads, precision=precision))
    tau_i, tau_p = model.metadata.tau_i, model.metadata.tau_p
    if grids.ndim != 4 or grids.shape[1] != tau_i + tau_p:
        raise ValueError(f"parity needs (N, tau_i + tau_p = {tau_i + tau_p}, H, W) grids, got {grids.shape}")
    grids = np.ascontiguousarray(grids, dtype=np.float32)
    torch.set_num_threads(threads)
    net = load_checkpoint(export_dir / CHECKPOINT).model.eval()
    with torch.inference_mode():
        ref = rollout(net, torch.from_numpy(grids), tau_i, model.metadata.farneback)

    trace: list = []
    pred, _, _ = rollout_exact(model, grids[:, :tau_i], trace=trace)
    # trace[-1] is the last init step, whose output is already the forecast's first frame.
    probs = np.concatenate([np.stack([o.prob for o in trace[:-1]], axis=1), pred.probs], axis=1) \
        if tau_i > 1 else pred.probs
    diffs = {"probs": float(np.abs(probs - ref.probs.numpy()).max())}
    scale = {"probs": 1.0, "compensation": 1.0}
    if pred.compensation is not None:
        comps = np.concatenate([np.stack([o.compensation for o in trace[:-1]], axis=1),
                                pred.compensation], axis=1) if tau_i > 1 else pred.compensation
        diffs["compensation"] = float(np.abs(comps - ref.compensation.numpy()).max())
    for g in model.metadata.graphs:
        for name, t in zip(g.state_names, ref.final_state[g.name]):
            key = f"{g.name}/{name}"
            diffs[key] = float(np.abs(pred.final_state[key] - t.numpy()).max())
            scale[key] = float(t.abs().max())
    return ParityReport(diffs, probs.shape[1], model.backend.name, model.backend.precision,
                        {k: v for k, v in scale.items() if k in diffs})


def main(argv: list[str] | None = None) -> int:
    """``python -m ogm_export.parity EXPORT_DIR SEGMENT.npz...``: parity on prepared segments."""
    ap = argparse.ArgumentParser(prog="python -m ogm_export.parity", description=main.__doc__)
    ap.add_argument("export_dir", type=Path)
    ap.add_argument("segments", type=Path, nargs="+", help="ogm-prepare segment files")
    ap.add_argument("--backend", default="onnxruntime")
    ap.add_argument("--precision", choices=PRECISIONS)
    ap.add_argument("--atol", type=float, help="default: the tolerance of the precision run")
    a = ap.parse_args(argv)
    grids = np.stack([np.load(p)["ogm"].astype(np.float32) for p in a.segments])
    report = parity(a.export_dir, grids, backend=a.backend, precision=a.precision)
    atol = a.atol if a.atol is not None else TOLERANCE[report.precision]
    for k, v in report.max_abs.items():
        print(f"{k:24s} max |torch - {report.backend} {report.precision}| = {v:.3g} "
              f"(scaled {report.scaled()[k]:.3g})")
    print(f"{report.steps} steps: {'OK' if report.ok(atol) else 'FAIL'} at atol {atol}")
    return 0 if report.ok(atol) else 1


if __name__ == "__main__":
    sys.exit(main())
