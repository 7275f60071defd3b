"""Constant velocity: a grid moved along the Farneback flow of its last observed pair.

Written once for the constant-velocity baseline (:mod:`ogm_evaluation.baselines`) and for
the Diff Ext2 models whose prediction-phase motion features are constant velocity's predicted
change (``fed_back_features = "advected"``): the runtime's step loop and both training-side
rollouts compute those features here, so that training and the runtime agree bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .features import FarnebackParams, farneback_flow_hw2, two_channel_difference

# What a prediction-phase (fed-back) step of a Diff Ext2 model takes as motion features:
# ``input``, the two-channel difference of its fed-back inputs (the paper); ``advected``,
# :meth:`ConstantVelocity.change` from its input frame to its target frame.
FED_BACK_FEATURES = ("input", "advected")
# What a Diff model adds to its learned compensation before the classifier: nothing (the
# paper), or ``constant_velocity``: :meth:`ConstantVelocity.delta` from the step's input frame
# to its target frame, on every step after the first but a dropped scan's fill step.
COMPENSATION_PRIORS = ("none", "constant_velocity")


def rule_conflict(is_diff: bool, features: str, fed_back_features: str,
                  compensation_prior: str) -> str | None:
    """Why a model of this kind and motion features cannot take these constant-velocity rules,
    or None: the one statement of it for the training config and the export format, which
    raise their own error types."""
    if fed_back_features not in FED_BACK_FEATURES:
        return f"fed_back_features {fed_back_features!r} is not one of {FED_BACK_FEATURES}"
    if compensation_prior not in COMPENSATION_PRIORS:
        return f"compensation_prior {compensation_prior!r} is not one of {COMPENSATION_PRIORS}"
    if fed_back_features == "advected" and not (is_diff and features == "diff"):
        return ("fed_back_features 'advected' needs a Diff model with the two-channel "
                "difference features")
    if compensation_prior != "none" and not is_diff:
        return "compensation_prior needs a Diff model: there is no compensation to add it to"
    return None


def advect(grid: np.ndarray, flow: np.ndarray, steps: float) -> np.ndarray:
    """Move every cell of ``grid`` forward by ``steps`` frames of its own per-frame velocity
    ``flow`` ((2, H, W), cells, channel 0 along columns), splatting its value bilinearly onto the
    four cells around its destination; overlapping contributions add up to at most 1, and cells
    nothing lands on are 0 (free or unknown, like the model input encoding).

    Forward splatting, not backward sampling (``cv2.remap``): backward sampling looks up the
    flow where a cell lands, and the Farneback flow of a sparse grid is zero a few cells ahead
    of a moving object, so a remapped object stops (and fades) once it has moved past the flow's
    support, typically after 4 to 6 frames."""
    return _Splat(grid, flow[0], flow[1]).advect((steps,))[0]


class _Splat:
    """The occupied cells of one grid and their velocities, gathered once: a constant-velocity
    rollout advects the same grid by the same flow for every step of the prediction phase."""

    def __init__(self, grid: np.ndarray, du: np.ndarray, dv: np.ndarray) -> None:
        """``du``, ``dv``: the flow's ``(H, W)`` components along columns and rows."""
        self.shape = grid.shape
        rows, cols = np.nonzero(grid > 0)
        self.rows, self.cols = rows, cols
        self.value = grid[rows, cols].astype(np.float64)
        self.du = du[rows, cols].astype(np.float64)
        self.dv = dv[rows, cols].astype(np.float64)

    def advect(self, steps: Sequence[float]) -> np.ndarray:
        """``(len(steps), H, W)`` float32: the grid moved by each number of ``steps``, all in
        one pass over the occupied cells."""
        if min(steps) < 0:
            raise ValueError(f"advect needs a non-negative number of steps, got {min(steps)}")
        H, W = self.shape
        S, K = len(steps), len(self.value)
        n = np.asarray(steps, dtype=np.float64)[:, None]
        tu = n * self.du
        tu += self.cols
        tv = n * self.dv
        tv += self.rows
        u0, v0 = np.floor(tu), np.floor(tv)
        a, b = tu - u0, tv - v0
        u0, v0 = u0.astype(np.int64), v0.astype(np.int64)
        # The four cells around each destination, corner by corner ((S, 4, K) arrays).
        uu, vv = u0[:, None] + _CORNER_DU, v0[:, None] + _CORNER_DV
        ia, ib = 1 - a, 1 - b
        weight = np.empty((S, 4, K))
        np.multiply(ia, ib, out=weight[:, 0])
        np.multiply(a, ib, out=weight[:, 1])
        np.multiply(ia, b, out=weight[:, 2])
        np.multiply(a, b, out=weight[:, 3])
        weight *= self.value
        # Negative indices read as unsigned are past the grid too.
        inside = uu.view(np.uint64) < W
        inside &= vv.view(np.uint64) < H
        cell = vv * W
        cell += uu
        cell += np.arange(0, S * H * W, H * W, dtype=np.int64)[:, None, None]
        corner = np.broadcast_to(_CORNERS, cell.shape)[inside]
        cell, weight = cell[inside], weight[inside]
        out = np.zeros(S * H * W, dtype=np.float32)
        if len(cell):
            # Per cell each corner's contributions summed in the points' order, then the
            # corners added in order: the arithmetic of one bincount per corner and step added
            # up, in one bincount over the cells landed on only. They are numbered without a
            # sort: each takes the position of whichever of its splats a scatter into a table
            # of all cells leaves there.
            slot = np.empty(S * H * W, dtype=np.intp)
            slot[cell] = np.arange(len(cell))
            number = slot[cell]
            sums = np.bincount(corner * len(cell) + number, weights=weight,
                               minlength=4 * len(cell)).reshape(4, len(cell))
            total = sums[0] + sums[1]
            total += sums[2]
            total += sums[3]
            out[cell] = total.clip(0.0, 1.0, out=total).astype(np.float32)[number]
        return out.reshape(S, H, W)


# Column and row offsets of the four cells a splat lands on, in the order they are summed.
_CORNER_DU = np.array([[0], [1], [0], [1]], dtype=np.int64)
_CORNER_DV = np.array([[0], [0], [1], [1]], dtype=np.int64)
_CORNERS = np.arange(4, dtype=np.intp)[:, None]


class ConstantVelocity:
    """One sample's constant-velocity extrapolation: ``last`` (the last observed step's input,
    ``(H, W)``) moved ``n`` frames by the flow from ``before`` (the input of the step before it;
    None: no motion, i.e. persistence). ``grid(n)`` is constant velocity's grid ``n`` frames
    after ``last``, the baseline's prediction-phase grid. The flow is computed once, each grid
    once and only when asked (:meth:`extend` asks for several at once)."""

    def __init__(self, last: np.ndarray, before: np.ndarray | None,
                 farneback: FarnebackParams = FarnebackParams()) -> None:
        self._last = np.asarray(last, dtype=np.float32)
        # (H, W, 2): read at the occupied cells only.
        self._flow = None if before is None else farneback_flow_hw2(
            np.asarray(before, dtype=np.float32), self._last, farneback)
        self._grids: dict[int, np.ndarray] = {0: self._last}
        self._splat: _Splat | None = None

    def grid(self, n: int) -> np.ndarray:
        if n not in self._grids:
            self._advect((n,))
        return self._grids[n]

    def extend(self, last: int) -> None:
        """Compute ``grid(1)`` to ``grid(last)`` now, those not computed yet in one splat: for
        a caller that reads them all (a prediction phase), one pass over the occupied cells
        instead of one per step, the same grids."""
        self._advect(tuple(n for n in range(1, last + 1) if n not in self._grids))

    def _advect(self, steps: tuple[int, ...]) -> None:
        if not steps:
            return
        if self._flow is None:
            self._grids.update(dict.fromkeys(steps, self._last))
            return
        self._splat = self._splat or _Splat(self._last, self._flow[..., 0], self._flow[..., 1])
        self._grids.update(zip(steps, self._splat.advect(steps)))

    def delta(self, n: int) -> np.ndarray:
        """The signed change ``grid(n + 1) - grid(n)`` (``(H, W)``)."""
        return self.grid(n + 1) - self.grid(n)

    def change(self, n: int) -> np.ndarray:
        """The two-channel difference from ``grid(n)`` to ``grid(n + 1)`` (``(2, H, W)``): the
        motion features of the ``n``-th prediction-phase step under ``advected``."""
        return two_channel_difference(self.grid(n), self.grid(n + 1))


def batch_constant_velocity(last: np.ndarray, before: np.ndarray | Sequence[np.ndarray | None] | None,
                            farneback: FarnebackParams = FarnebackParams()) -> list[ConstantVelocity]:
    """One :class:`ConstantVelocity` per sample of ``last`` ``(N, H, W)``; ``before`` as
    :func:`~ogm_infer.features.batch_motion_features`'s ``prev`` (None, ``(N, H, W)`` or one
    grid or None per sample)."""
    befores = [None] * len(last) if before is None else before
    if len(befores) != len(last):
        raise ValueError(f"{len(befores)} earlier grids for a batch of {len(last)}")
    return [ConstantVelocity(x, b, farneback) for x, b in zip(last, befores)]


def batch_change(cvs: Sequence[ConstantVelocity], n: int) -> np.ndarray:
    """``(N, 2, H, W)``: :meth:`ConstantVelocity.change` of every sample."""
    return _batch([cv.change(n) for cv in cvs])


def batch_delta(cvs: Sequence[ConstantVelocity], n: int) -> np.ndarray:
    """``(N, H, W)``: :meth:`ConstantVelocity.delta` of every sample."""
    return _batch([cv.delta(n) for cv in cvs])


def batch_delta_change(cvs: Sequence[ConstantVelocity], steps: range
                       ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`batch_delta` and :func:`batch_change` of every step of ``steps`` (consecutive)
    together, ``(len(steps), N, H, W)`` and ``(len(steps), N, 2, H, W)``: the change's two
    channels are the delta's positive part and the magnitude of its negative part, so one
    subtraction serves both (the same values as each alone), and one pass over all the steps
    serves each: a prediction phase computes them before its first network step, instead of a
    few passes per step over grids the network has pushed out of the caches."""
    if steps.step != 1:
        raise ValueError(f"batch_delta_change needs consecutive steps, got {steps}")
    grids = np.stack([cv.grid(n) for n in range(steps.start, steps.stop + 1) for cv in cvs])
    grids = grids.reshape(len(steps) + 1, len(cvs), *grids.shape[1:])
    delta = np.subtract(grids[1:], grids[:-1])
    change = np.empty((*delta.shape[:2], 2, *delta.shape[2:]), np.float32)
    np.maximum(delta, 0.0, out=change[:, :, 0])
    np.negative(delta, out=change[:, :, 1])
    np.maximum(change[:, :, 1], 0.0, out=change[:, :, 1])
    return delta, change


def _batch(arrays: list[np.ndarray]) -> np.ndarray:
    # Each is a new array: a stream's batch of one is that array, not a copy of it.
    return arrays[0][None] if len(arrays) == 1 else np.stack(arrays)
