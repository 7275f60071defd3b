"""Does a model with the constant-velocity prior tolerate a cheaper flow? ``ogm-eval`` with the
prior's Farneback flow computed on each grid pair downscaled by ``--factor`` (area averaging), the
flow resized back (bilinear) and multiplied by the factor; the weights and every other input are
unchanged. Prints nothing of its own; writes ogm-eval's report. Not a test.

    python scripts/diagnose_coarse_flow.py --factor 2 -- --data val256 \
        --checkpoint ogm_infer/shipped_models/default/checkpoint.pt --threads 1 --out OUT
    python scripts/diagnose_coarse_flow.py --factor 1 -- ...    # the flow as shipped, same path

The flow at 256 x 256 is most of what a streaming scan costs outside the networks (README,
"Outside the networks"); on a pair downscaled by 2 it costs about a fifth. Score it on
validation data only: what it finds may choose a runtime setting.
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

import ogm_infer.advection as advection
from ogm_infer.features import FarnebackParams, farneback_flow


def coarse_flow(factor: int):
    """A stand-in for :func:`~ogm_infer.features.farneback_flow` that runs it ``factor`` times
    coarser."""
    def flow(prev: np.ndarray, curr: np.ndarray,
             params: FarnebackParams = FarnebackParams()) -> np.ndarray:
        H, W = curr.shape
        def small(g: np.ndarray) -> np.ndarray:
            return cv2.resize(g, (W // factor, H // factor), interpolation=cv2.INTER_AREA)
        f = farneback_flow(small(prev), small(curr), params)
        up = [cv2.resize(c, (W, H), interpolation=cv2.INTER_LINEAR) for c in f]
        return np.ascontiguousarray(np.stack(up) * factor, dtype=np.float32)
    return flow


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factor", type=int, required=True,
                    help="downscale of the flow's grids (1: the flow as shipped)")
    ap.add_argument("eval_args", nargs=argparse.REMAINDER, help="-- then ogm-eval's arguments")
    args = ap.parse_args()
    if args.factor < 1:
        ap.error("--factor must be >= 1")
    if args.factor > 1:
        # The prior and the advected features get their flow here (ogm_infer.advection), in the
        # training-side rollout ogm-eval runs as in the runtime.
        advection.farneback_flow = coarse_flow(args.factor)
    from ogm_models.evaluate import main as evaluate
    rest = args.eval_args[1:] if args.eval_args[:1] == ["--"] else args.eval_args
    return evaluate(rest)


if __name__ == "__main__":
    sys.exit(main())
