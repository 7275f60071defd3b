"""Does the constant-velocity prior work with a cheaper flow? ``ogm-eval`` (or, with
``--train``, ``ogm-train``) with the flow that ``ogm_infer.advection`` computes for the prior, the
advected features and the constant-velocity baseline replaced; everything else is unchanged.
Writes what the wrapped command writes; not a test.

    python scripts/diagnose_prior_flow.py --flow coarse:2 -- --data val256 \
        --checkpoint ogm_infer/shipped_models/default/checkpoint.pt --threads 1 --out OUT
    python scripts/diagnose_prior_flow.py --flow dis:medium -- --data val256 --baselines --out OUT
    python scripts/diagnose_prior_flow.py --flow farneback -- ...   # the flow as shipped
    python scripts/diagnose_prior_flow.py --flow dis:medium --train -- --data train_streams256 \
        --val-data val_streams256 --init-from ogm_infer/shipped_models/default/checkpoint.pt ...

A checkpoint trained with ``--train`` records Farneback parameters like any other, but its
weights expect the flow it was trained with: score it with the same ``--flow``. It is a probe:
the export format has no setting for another flow, so such a model cannot be exported as it is.

Flows: ``farneback`` (as shipped, the model's ``ogm.farneback`` parameters); ``coarse:N``, the
same on each grid pair downscaled by N (area averaging), resized back (bilinear) and multiplied
by N; ``dis:PRESET``, OpenCV's DIS flow (``ultrafast``, ``fast``, ``medium``) on the same uint8
grids. The flow at 256 x 256 is most of what a streaming scan costs outside the networks (README,
"Outside the networks"). Score it on validation data only: what it finds may choose a runtime
setting or a training recipe.
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

import ogm_infer.advection as advection
from ogm_infer.features import FarnebackParams, farneback_flow, to_uint8

DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
               "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


def coarse_flow(factor: int):
    """:func:`~ogm_infer.features.farneback_flow` run ``factor`` times coarser."""
    def flow(prev: np.ndarray, curr: np.ndarray,
             params: FarnebackParams = FarnebackParams()) -> np.ndarray:
        H, W = curr.shape
        def small(g: np.ndarray) -> np.ndarray:
            return cv2.resize(g, (W // factor, H // factor), interpolation=cv2.INTER_AREA)
        f = farneback_flow(small(prev), small(curr), params)
        up = [cv2.resize(c, (W, H), interpolation=cv2.INTER_LINEAR) for c in f]
        return np.ascontiguousarray(np.stack(up) * factor, dtype=np.float32)
    return flow


def dis_flow(preset: str):
    """OpenCV's DIS flow in :func:`~ogm_infer.features.farneback_flow`'s layout."""
    dis = cv2.DISOpticalFlow_create(DIS_PRESETS[preset])

    def flow(prev: np.ndarray, curr: np.ndarray, params: FarnebackParams | None = None) -> np.ndarray:
        f = dis.calc(to_uint8(prev), to_uint8(curr), None)
        return np.ascontiguousarray(f.transpose(2, 0, 1), dtype=np.float32)
    return flow


def parse_flow(text: str):
    """The flow function ``--flow`` names, or None for the one as shipped."""
    kind, _, arg = text.partition(":")
    if kind == "farneback" and not arg:
        return None
    if kind == "coarse" and arg.isdigit() and int(arg) >= 1:
        return coarse_flow(int(arg))
    if kind == "dis" and arg in DIS_PRESETS:
        return dis_flow(arg)
    raise argparse.ArgumentTypeError(f"unknown flow {text!r}: farneback, coarse:N or "
                                     f"dis:{{{','.join(DIS_PRESETS)}}}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flow", type=parse_flow, required=True,
                    help="farneback (as shipped), coarse:N or dis:PRESET")
    ap.add_argument("--train", action="store_true", help="wrap ogm-train instead of ogm-eval")
    ap.add_argument("tool_args", nargs=argparse.REMAINDER,
                    help="-- then the wrapped command's arguments")
    args = ap.parse_args()
    if args.flow is not None:
        # The training-side rollout that ogm-eval runs and the baseline take their flow here.
        advection.farneback_flow = args.flow
    if args.train:
        from ogm_models.train import main as tool
    else:
        from ogm_models.evaluate import main as tool
    rest = args.tool_args[1:] if args.tool_args[:1] == ["--"] else args.tool_args
    return tool(rest)


if __name__ == "__main__":
    sys.exit(main())
