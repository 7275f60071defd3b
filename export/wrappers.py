"""The modules that are exported: the training step modules with the graph's tensor interface.

* ``net`` (ED / ED-Di): ``(grid, [features], *state) -> (prob, *new_state)``, ``prob =
  sigmoid(logit)`` so the graph outputs what the rollout feeds back.
* ``diff_learner``: the step module as it is, ``(grid, [features], *state) -> (compensation,
  *new_state)``.
* ``classifier``: ``(grid, compensation, [h_0, c_0]) -> (prob, [new_h_0, new_c_0])``. The sum
  ``grid + compensation`` happens inside the graph, so a runtime cannot feed the classifier
  something else than the training-side ``DiffNet.step`` does.

The torch backend of the runtime runs these same modules, so a parity check compares the
exported graph against exactly what was traced.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from ogm_infer.export_format import GraphSpec, state_output
from ogm_models.checkpoint import load_checkpoint
from ogm_models.nets import OGMNet, StepModule


class ProbStep(nn.Module):
    """A step module whose first output is a logit, exported with ``prob = sigmoid(logit)``."""

    def __init__(self, step: StepModule) -> None:
        super().__init__()
        self.step = step

    def forward(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        logit, *state = self.step(*inputs)
        return (torch.sigmoid(logit), *state)


class DiffLearnerStep(nn.Module):
    def __init__(self, step: StepModule) -> None:
        super().__init__()
        self.step = step

    def forward(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        return tuple(self.step(*inputs))


class ClassifierStep(nn.Module):
    def __init__(self, step: StepModule) -> None:
        super().__init__()
        self.step = step

    def forward(self, grid: Tensor, compensation: Tensor, *state: Tensor) -> tuple[Tensor, ...]:
        logit, *new = self.step(grid + compensation, *state)
        return (torch.sigmoid(logit), *new)


def step_wrappers(model: OGMNet) -> dict[str, nn.Module]:
    """The graphs of ``model`` in execution order, each in eval mode."""
    mods = model.step_modules()
    if model.config.is_diff:
        out = {"diff_learner": DiffLearnerStep(mods["diff_learner"]),
               "classifier": ClassifierStep(mods["classifier"])}
    else:
        out = {"net": ProbStep(mods["net"])}
    return {k: v.eval() for k, v in out.items()}


def graph_specs(model: OGMNet) -> tuple[GraphSpec, ...]:
    """Tensor names and per-sample state shapes of every graph (the ``ogm.*`` graph metadata)."""
    cfg = model.config
    specs = []
    for name, step in model.step_modules().items():
        states = step.state_names()
        if name == "classifier":
            inputs = ("grid", "compensation") + states
            head = "prob"
        else:
            inputs = step.input_names()
            head = "compensation" if name == "diff_learner" else "prob"
        specs.append(GraphSpec(name=name, inputs=tuple(inputs),
                               outputs=(head,) + tuple(state_output(s) for s in states),
                               state_names=tuple(states),
                               state_shapes=tuple(step.state_shapes(cfg.grid_rows, cfg.grid_cols))))
    return tuple(specs)


def step_wrappers_from_checkpoint(path: str | Path) -> dict[str, nn.Module]:
    return step_wrappers(load_checkpoint(path).model)
