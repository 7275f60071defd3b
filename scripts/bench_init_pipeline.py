"""Would pipelining the init-phase across the two cores pay? Times the observed steps of an
exact rollout (exact mode, and every re-anchor) two ways, alternated in one run. Prints figures;
not a test.

    python scripts/bench_init_pipeline.py --model default --data val256 [--repeats 7]

In the init-phase the Diff learner's chain over the observed grids does not depend on the
classifier (the classifier of step k needs the learner's compensation of step k, the learner of
step k + 1 only its own state), so the two chains can run on one core each:

* ``sequential``: each step's learner then classifier, 2 intra-op threads each (the runtime);
* ``pipelined``: the learner chain on one thread and the classifier chain on another, one
  intra-op thread each, the classifier one step behind.

Motion features and the constant-velocity prior are computed before the timed part (both forms
need the same ones). Inputs: the first segment of a prepared dataset at the model's grid, batch
1. Also prints each graph's step at 1 and 2 threads, from which the best a two-stage pipeline
can do is max(learner, classifier) at 1 thread per step against their sum at 2.
"""

from __future__ import annotations

import argparse
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np

from ogm_infer.advection import batch_constant_velocity, batch_delta
from ogm_infer.backends import SessionConfig
from ogm_infer.cpu_features import CpuFeatures
from ogm_datasets.segments import read_dataset_manifest, read_segment
from ogm_infer.exported_model import ExportedModel, with_prior
from ogm_infer.features import batch_motion_features


def _inputs(model: ExportedModel, data: Path) -> list[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]:
    """Per observed step: grid (1, H, W), features, prior (None at the first step)."""
    m = model.metadata
    manifest = read_dataset_manifest(data)
    seg = read_segment(data / manifest["segments"][0]["file"])
    grids = seg["ogm"][:m.tau_i].astype(np.float32)
    steps, prev = [], None
    for x in grids:
        x = x[None]
        feats = batch_motion_features(m.features, prev, x, m.farneback)
        prior = None
        if m.compensation_prior == "constant_velocity" and prev is not None:
            prior = batch_delta(batch_constant_velocity(x, prev, m.farneback), 0)
        steps.append((x, feats, prior))
        prev = x
    return steps


class _Chains:
    """The learner and classifier graphs of one loaded model, run as two chains."""

    def __init__(self, model: ExportedModel) -> None:
        self.model = model

    def learner_step(self, x, feats, prior, state):
        feeds = {"grid": x[:, None], **({"features": feats} if feats is not None else {})}
        out, new_state = self.model.run_graph(0, feeds, state)
        comp = out["compensation"]
        return (comp if prior is None else with_prior(comp, prior)), new_state

    def classifier_step(self, x, comp, state):
        out, new_state = self.model.run_graph(1, {"grid": x[:, None], "compensation": comp}, state)
        return out["prob"], new_state

    def sequential(self, steps) -> np.ndarray:
        state = self.model.zero_state(1)
        prob = None
        for x, feats, prior in steps:
            comp, s1 = self.learner_step(x, feats, prior, state)
            prob, s2 = self.classifier_step(x, comp, state)
            state = {**s1, **s2}
        return prob

    def pipelined(self, steps) -> np.ndarray:
        comps: queue.Queue = queue.Queue()
        failed: list[BaseException] = []

        def learner_chain() -> None:
            state = self.model.zero_state(1)
            try:
                for x, feats, prior in steps:
                    comp, s1 = self.learner_step(x, feats, prior, state)
                    state.update(s1)
                    comps.put(comp)
            except BaseException as e:   # re-raised on the caller's thread below
                failed.append(e)
                comps.put(None)

        worker = threading.Thread(target=learner_chain)
        worker.start()
        state = self.model.zero_state(1)
        prob = None
        for x, _, _ in steps:
            comp = comps.get()
            if comp is None:
                break
            prob, s2 = self.classifier_step(x, comp, state)
            state.update(s2)
        worker.join()
        if failed:
            raise failed[0]
        return prob


def _time(fn, *args) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn(*args)
    return 1e3 * (time.perf_counter() - t0), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default", help="shipped model name or export directory")
    ap.add_argument("--data", type=Path, required=True, help="prepared dataset at the model's grid")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    two = _Chains(ExportedModel.load(args.model, session=SessionConfig(intra_op_threads=2)))
    one = _Chains(ExportedModel.load(args.model, session=SessionConfig(intra_op_threads=1)))
    if not two.model.metadata.is_diff:
        raise SystemExit("an ED model has one graph: nothing to pipeline")
    steps = _inputs(two.model, args.data)
    print(f"# {CpuFeatures.detect().describe()}; load avg {os.getloadavg()[0]:.2f}; model "
          f"{args.model}; {len(steps)} observed steps, batch 1")
    seq, pipe, graphs = [], [], {k: [] for k in ("learner 1", "learner 2", "classifier 1", "classifier 2")}
    ref = one.sequential(steps)
    for _ in range(args.repeats):
        t, a = _time(two.sequential, steps)
        seq.append(t)
        t, b = _time(one.pipelined, steps)
        pipe.append(t)
        np.testing.assert_allclose(a, ref, atol=1e-5)
        np.testing.assert_allclose(b, ref, atol=1e-5)
        x, feats, prior = steps[-1]
        state = one.model.zero_state(1)
        for chains, n in ((one, "1"), (two, "2")):
            t, (comp, _) = _time(chains.learner_step, x, feats, prior, state)
            graphs[f"learner {n}"].append(t)
            t, _ = _time(chains.classifier_step, x, comp, state)
            graphs[f"classifier {n}"].append(t)
    med = {k: float(np.median(v)) for k, v in graphs.items()}
    print("| init-phase (10 observed steps), ms | p50 | min | max |")
    print("|---|---:|---:|---:|")
    for name, v in (("sequential, 2 threads per graph", seq), ("pipelined, 1 thread per chain", pipe)):
        print(f"| {name} | {np.median(v):.1f} | {np.min(v):.1f} | {np.max(v):.1f} |")
    print(f"pipelined / sequential: {np.median(pipe) / np.median(seq):.2f} (medians)")
    print(f"per step, ms (p50): learner {med['learner 1']:.1f} at 1 thread, {med['learner 2']:.1f} "
          f"at 2; classifier {med['classifier 1']:.1f} at 1, {med['classifier 2']:.1f} at 2; a "
          f"two-stage pipeline's bound {max(med['learner 1'], med['classifier 1']):.1f} against "
          f"{med['learner 2'] + med['classifier 2']:.1f} sequential")
    print(f"load avg at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
