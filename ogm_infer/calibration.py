"""Probability calibration of a model's occupancy output: per-horizon Platt scaling.

The models are trained with the class-balanced cross-entropy of the paper, which weights the
rare occupied cells up; their output is a good *decision* at 0.5 (the paper's %TP/%TN) but not
a probability a planner can reason with: on our data it over-states occupancy (ECE 0.13-0.19).
A :class:`Calibration` maps the model's output ``p`` at forecast step ``k`` (1-based, ``dt``
apart) to

    p' = sigmoid(slope[k] * logit(p) + intercept[k])

fitted by maximum likelihood on held-out *validation* drives, over visible cells of the
prediction phase only (where the truth is measured). It is monotone per step, so it changes no
ranking of cells, only what the numbers mean. It never touches the model's recurrent feedback:
the network keeps seeing its own raw output, exactly as in training.

The fit needs no sample store: :class:`CalibrationFit` accumulates, per step, a histogram of
``logit(p)`` with occupied and free counts per bin (bins 0.01 logit wide), and the logistic fit
runs on the bin centres weighted by their counts (Newton's method on two parameters).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .config_dict import from_dict
from .errors import ConfigError

LOGIT_RANGE = 16.0      # |logit| beyond this is clipped (p within 1e-7 of 0 or 1)
BINS = 3200             # 0.01 logit per bin
EPS = 1e-7


class CalibrationError(ConfigError):
    """A calibration that cannot be fitted or applied as asked (the message says why)."""


def logit(p: np.ndarray) -> np.ndarray:
    q = np.clip(np.asarray(p, dtype=np.float64), EPS, 1.0 - EPS)
    # log(1 - q), not log1p(-q): numpy's log is vectorised and its log1p is not (a third of the
    # time of a calibrated forecast). For q from float32 probabilities 1 - q is exact in float64,
    # so both are correctly rounded logs of the same number; over 6M float32 probabilities the
    # calibrated float32 output did not change in one of them.
    return np.log(q) - np.log(1.0 - q)


def sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * z))  # no overflow for large |z|


def shift_logits(p: np.ndarray, offset: tuple[float, ...]) -> np.ndarray:
    """``p`` ``(steps, H, W)`` with ``offset[k]`` added to step k's logit, as float32.

    sigmoid(logit(p) + b) is p / (p + (1 - p) e^-b): no log or exp a cell, exactly 0 and 1 at
    p = 0 and p = 1, and never above 1 in rounding (the divisor is at least p)."""
    p = np.asarray(p, dtype=np.float32)
    if len(offset) != p.shape[0]:
        raise CalibrationError(f"{len(offset)} offsets for {p.shape[0]} steps")
    c = np.exp(-np.asarray(offset, dtype=np.float64)).astype(np.float32)[:, None, None]
    return p / (p + (1.0 - p) * c)


@dataclass(frozen=True)
class Calibration:
    """Per-step Platt scaling (see the module docstring). ``source`` says what it was fitted on."""

    slope: tuple[float, ...]
    intercept: tuple[float, ...]
    source: str = ""
    cells: int = 0                    # visible cells it was fitted on, all steps together

    def __post_init__(self) -> None:
        object.__setattr__(self, "slope", tuple(float(v) for v in self.slope))
        object.__setattr__(self, "intercept", tuple(float(v) for v in self.intercept))
        if not self.slope or len(self.slope) != len(self.intercept):
            raise CalibrationError(f"need one slope and one intercept per step, got "
                                   f"{len(self.slope)} and {len(self.intercept)}")
        if not all(np.isfinite(self.slope + self.intercept)) or min(self.slope) <= 0:
            raise CalibrationError(f"slopes must be positive and finite, intercepts finite: "
                                   f"{self.slope}, {self.intercept}")

    @property
    def steps(self) -> int:
        return len(self.slope)

    def apply(self, probs: np.ndarray, steps: np.ndarray | None = None) -> np.ndarray:
        """Calibrated ``(F, H, W)`` float32 probabilities; ``probs[i]`` is forecast step
        ``steps[i]`` (default ``1..F``). Steps past the fitted horizon get the last step's map."""
        probs = np.asarray(probs)
        if probs.ndim != 3:
            raise CalibrationError(f"probs must be (F, H, W), got {probs.shape}")
        steps = np.arange(1, len(probs) + 1) if steps is None else np.asarray(steps, dtype=np.int64)
        if steps.shape != (len(probs),) or (len(steps) and steps.min() < 1):
            raise CalibrationError(f"need one forecast step >= 1 per grid, got {steps}")
        k = np.minimum(steps, self.steps) - 1
        slope = np.asarray(self.slope, dtype=np.float32)[k]
        intercept = np.asarray(self.intercept, dtype=np.float32)[k]
        # 1 / (1 + exp(-(a * logit(p) + b))) in float32, one grid at a time: float64 logs and
        # tanh cost four times as much, and whole-forecast temporaries are, with glibc's default
        # thresholds, fresh mmaps that fault in on every call (one grid at a time is twice as
        # fast then; as fast as whole-forecast passes under ogm_infer.allocator).
        # -logit(p) = log((1 - p) / p), one log; 1 - p is exact in float32 for p >= 0.5, so
        # clipping it (not p) at EPS keeps saturated outputs at logit(1 - EPS); this form has no
        # cancellation at either end. Against float64 the result is within 2e-6 relative (times
        # the slope).
        eps, one = np.float32(EPS), np.float32(1.0)
        probs = probs.astype(np.float32, copy=False)
        out = np.empty(probs.shape, np.float32)
        clipped = np.empty(probs.shape[1:], np.float32)
        for i, (a, b) in enumerate(zip(slope, intercept)):
            z = out[i]
            np.subtract(one, probs[i], out=z)
            np.maximum(z, eps, out=z)
            z /= np.maximum(probs[i], eps, out=clipped)
            np.log(z, out=z)                              # -logit(p)
            z *= a
            z -= b
            with np.errstate(over="ignore"):               # exp -> inf: the output is 0
                np.exp(z, out=z)
            z += one
            np.reciprocal(z, out=z)
        return out

    def apply_rollout(self, probs: np.ndarray, t0_index: int) -> np.ndarray:
        """Calibrate a whole rollout (frames 2..T, as ``ogm-eval`` scores it): the init-phase
        outputs are one-step predictions from observed grids and get step 1's mapping."""
        n = len(probs)
        steps = np.concatenate([np.ones(min(t0_index, n), np.int64), np.arange(1, n - t0_index + 1)])
        return self.apply(probs, steps)

    def to_dict(self) -> dict[str, Any]:
        return {"method": "platt_per_step", "slope": list(self.slope),
                "intercept": list(self.intercept), "source": self.source, "cells": self.cells}

    @classmethod
    def from_dict(cls, d: Any) -> "Calibration":
        d = dict(d)
        method = d.pop("method", None)
        if method != "platt_per_step":
            raise CalibrationError(f"unknown calibration method {method!r}")
        try:
            return from_dict(cls, d)
        except CalibrationError:
            raise
        except ConfigError as e:
            raise CalibrationError(f"bad calibration record: {e}") from None


def fit_platt(z: np.ndarray, occupied: np.ndarray, free: np.ndarray,
              iterations: int = 50) -> tuple[float, float]:
    """Maximum-likelihood ``(slope, intercept)`` of ``P(occupied | z) = sigmoid(a z + b)`` from
    counts per logit value ``z`` (Newton's method; the log-likelihood is concave)."""
    z, pos, neg = (np.asarray(v, dtype=np.float64) for v in (z, occupied, free))
    n = pos + neg
    if pos.sum() == 0 or neg.sum() == 0:
        raise CalibrationError("the fit needs both occupied and free cells")
    X = np.stack([z, np.ones_like(z)], axis=1)

    def loglik(th: np.ndarray) -> float:
        x = X @ th
        return float(-(pos * np.logaddexp(0.0, -x) + neg * np.logaddexp(0.0, x)).sum())

    theta = np.array([1.0, 0.0])
    current = loglik(theta)
    for _ in range(iterations):
        q = sigmoid(X @ theta)
        grad = X.T @ (pos - n * q)
        hess = (X * (n * q * (1 - q))[:, None]).T @ X + 1e-9 * np.eye(2)
        step = np.linalg.solve(hess, grad)
        # Newton overshoots far from the optimum (saturated sigmoids): halve until it improves.
        for _ in range(40):
            trial = loglik(theta + step)
            if trial >= current:
                break
            step = step / 2
        else:
            break  # no step improves: at the optimum up to rounding
        theta, current = theta + step, trial
        if np.abs(step).max() < 1e-10:
            break
    if not np.all(np.isfinite(theta)) or theta[0] <= 0:
        raise CalibrationError(f"the fit did not give a positive finite slope: {theta}; is the "
                               f"model's output anti-correlated with occupancy?")
    return float(theta[0]), float(theta[1])


class CalibrationFit:
    """Accumulates ``(probability, truth)`` per forecast step, then fits a :class:`Calibration`."""

    def __init__(self, steps: int) -> None:
        if steps < 1:
            raise CalibrationError(f"need at least one forecast step, got {steps}")
        self.steps = steps
        self.counts = np.zeros((steps, 2, BINS))   # [step, free/occupied, bin]

    def add(self, probs: np.ndarray, truth: np.ndarray, visible: np.ndarray) -> None:
        """One forecast: ``probs``, ``truth`` (occupied) and ``visible`` all ``(steps, H, W)``."""
        probs, truth, visible = np.asarray(probs), np.asarray(truth, bool), np.asarray(visible, bool)
        if probs.shape != truth.shape or probs.shape != visible.shape or len(probs) != self.steps:
            raise CalibrationError(f"probs {probs.shape}, truth {truth.shape} and visible "
                                   f"{visible.shape} must all be ({self.steps}, H, W)")
        for k in range(self.steps):
            z = logit(probs[k][visible[k]])
            idx = np.clip(((z + LOGIT_RANGE) / (2 * LOGIT_RANGE) * BINS).astype(np.int64), 0, BINS - 1)
            t = truth[k][visible[k]]
            self.counts[k, 1] += np.bincount(idx[t], minlength=BINS)
            self.counts[k, 0] += np.bincount(idx[~t], minlength=BINS)

    @staticmethod
    def centres() -> np.ndarray:
        return -LOGIT_RANGE + (np.arange(BINS) + 0.5) * (2 * LOGIT_RANGE / BINS)

    def fit(self, source: str = "") -> Calibration:
        z = self.centres()
        params = [fit_platt(z, self.counts[k, 1], self.counts[k, 0]) for k in range(self.steps)]
        return Calibration(slope=tuple(a for a, _ in params), intercept=tuple(b for _, b in params),
                           source=source, cells=int(self.counts.sum()))

    def quality(self, calibration: Calibration | None = None, ece_bins: int = 10) -> dict[str, list[float]]:
        """Per step, the NLL (nats per cell) and ECE of the accumulated cells under the raw
        output, or under ``calibration``; ECE with ``ece_bins`` equal-width probability bins."""
        z = self.centres()
        nll, ece = [], []
        for k in range(self.steps):
            p = sigmoid(z) if calibration is None else sigmoid(
                calibration.slope[k] * z + calibration.intercept[k])
            p = np.clip(p, EPS, 1 - EPS)
            free, occ = self.counts[k]
            n = free + occ
            nll.append(float(-(occ * np.log(p) + free * np.log1p(-p)).sum() / n.sum()))
            idx = np.minimum((p * ece_bins).astype(np.int64), ece_bins - 1)
            gap = (np.bincount(idx, weights=n * p, minlength=ece_bins)
                   - np.bincount(idx, weights=occ, minlength=ece_bins))
            ece.append(float(np.abs(gap).sum() / n.sum()))
        return {"nll": nll, "ece": ece}
