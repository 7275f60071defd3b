"""One rolling frame's running recurrence (:class:`Track`), and the steps that move it on by a scan
(:class:`RollingStepper`): the fed-back steps of dropped scans, the whole-cell shift to the scan's
lattice cell, and the observed step on the scan rasterised there (:mod:`ogm_infer.rolling`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..exported_model import ExportedModel, StepOutput
from ..formulation import RollingConfig
from ..rolling import Anchor, Cell, cell_shift, shift_cells, shift_state
from ..scan_to_grid import GridBuilder, GridFrame
from ..step_loop import step
from ..warp import NEAREST, warp_to_frame
from .validation import AcceptedScan


@dataclass(frozen=True)
class Track:
    """One rolling frame's recurrence (the answering one, or a re-anchor's) after its last step;
    every array in the frame of lattice cell ``cell`` of ``anchor``. A value: each step makes a
    new one, and no array in it is written after it was made."""

    anchor: Anchor
    cell: Cell
    state: dict[str, np.ndarray]             # (1, C, h, w) each
    prev: np.ndarray | None                  # (1, H, W) the last step's input (motion features)
    prob: np.ndarray | None                  # (1, H, W) the last step's output (fed back)
    visible: tuple[np.ndarray, ...]          # the last tau_i observed visibility masks
    observed: int                            # observed steps since its zero state
    out: StepOutput | None = None            # the last observed step's output, for a forecast
    before: np.ndarray | None = None         # (1, H, W) the input of the step before the last


@dataclass(frozen=True)
class RollingStepper:
    """What moves a :class:`Track` on: the model, the stream's grid builder and the model's
    rolling frame."""

    model: ExportedModel
    builder: GridBuilder
    rolling: RollingConfig

    def rasterise(self, anchor: Anchor, cell: Cell, scan: AcceptedScan) -> GridFrame:
        """The scan's grid in lattice cell ``cell`` of ``anchor``: its points rasterised there,
        or a pushed grid resampled there (nearest: the one resample of this mode, for callers
        that push grids instead of scans)."""
        if scan.points is not None:
            return self.builder.build(scan.points,
                                      anchor.placement(scan.pose, cell, self.rolling.stride_cells))
        spec, dst, g = self.model.spec, anchor.frame_pose(cell), scan.grid
        vis = warp_to_frame(g.visible, spec, scan.pose, dst, NEAREST)
        return GridFrame(warp_to_frame(g.occupied & g.visible, spec, scan.pose, dst, NEAREST), vis)

    def fresh(self, anchor: Anchor, scan: AcceptedScan) -> Track:
        """Zero state in ``anchor``'s frame, at the lattice cell of ``scan``."""
        return Track(anchor, anchor.cell_of(scan.pose), self.model.zero_state(1), None, None, (), 0)

    def advance(self, track: Track, scan: AcceptedScan, fill: int) -> tuple[Track, int]:
        """``fill`` fed-back steps in the track's frame (scans that did not arrive), then move to
        the scan's lattice cell and observe it. Returns the new track and the steps run."""
        model = self.model
        state, prev, prob, steps = track.state, track.prev, track.prob, 0
        for _ in range(fill if prob is not None else 0):
            out = step(model, prob, prev, state, fill=True)
            state, prev, prob, steps = out.state, prob, out.prob, steps + 1
        cell = track.anchor.cell_of(scan.pose)
        rows, cols = cell_shift(track.cell, cell, self.rolling.stride_cells)
        visible = track.visible
        if (rows, cols) != (0, 0):
            state = shift_state(state, model.spec.shape, rows, cols)
            prev = None if prev is None else shift_cells(prev, rows, cols)
            visible = tuple(shift_cells(v, rows, cols) for v in visible)
        grid = self.rasterise(track.anchor, cell, scan)
        x = grid.input_grid()[None]
        out = step(model, x, prev, state)
        tau_i = model.metadata.tau_i
        return Track(track.anchor, cell, out.state, x, out.prob,
                     (visible + (grid.visible,))[-tau_i:], track.observed + 1, out, prev), steps + 1
