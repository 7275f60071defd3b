"""The training-side streaming rollout is the runtime's streaming mode: same forecasts (atol
1e-4) over a turning drive with re-anchors and dropped scans, the same whole-cell shift bit for
bit, and streams train into a model whose export runs in streaming mode by default."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tiny_export import SPEC, TINY_ROLLING, tiny_export
from turning_drive import TurningDrive

from ogm_datasets.segments import write_segment
from ogm_datasets.streams import build_stream, read_stream
from ogm_infer.export_format import CHECKPOINT
from ogm_infer import StreamConfig, StreamingPredictor
from ogm_infer.rolling import shift_cells
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig
from ogm_models.checkpoint import load_checkpoint
from ogm_models.streaming import StreamSample, droppable, shift, streaming_rollout

FRAMES = 44


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling")


@pytest.fixture(scope="module")
def advected_export_dir(tmp_path_factory):
    """A rolling model whose prediction-phase features are constant velocity's change."""
    return tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling",
                       fed_back_features="advected")


@pytest.fixture(scope="module")
def drive():
    return TurningDrive(FRAMES)


@pytest.fixture(scope="module")
def stream(drive, tmp_path_factory):
    """The drive as a stream file of ogm-prepare streams, written and read back."""
    path = tmp_path_factory.mktemp("streams") / "turn.npz"
    write_segment(path, build_stream(drive, GridBuilder(SPEC, PreprocessConfig()), TINY_ROLLING,
                                     0, FRAMES, 10, 10))
    return read_stream(path, SPEC, TINY_ROLLING, 10, 10)


def test_the_whole_cell_shift_is_the_same_copy_on_both_sides():
    a = np.random.default_rng(0).normal(size=(2, 3, 16, 12)).astype(np.float32)
    for rows, cols in [(4, 0), (-8, 4), (0, -12), (20, 1)]:
        np.testing.assert_array_equal(shift(torch.from_numpy(a), rows, cols).numpy(),
                                      shift_cells(a, rows, cols))


@pytest.fixture(scope="module")
def prior_export_dir(tmp_path_factory):
    """A rolling model with constant velocity's change added to its compensation."""
    return tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling",
                       compensation_prior="constant_velocity")


@pytest.mark.parametrize("which", ["export_dir", "advected_export_dir", "prior_export_dir"])
def test_torch_streaming_rollout_gives_the_runtime_forecasts(which, request, drive, stream,
                                                             one_torch_thread):
    """The paper's model, one with constant velocity's change as prediction-phase features and
    one with it as a compensation prior (whose flows come from the track's last two inputs,
    shifted with it, past dropped scans)."""
    export_dir = request.getfixturevalue(which)
    drops = {j for j in (11, 13, 14, 15) if droppable(stream.plan, j)}
    assert drops == {11, 13, 14, 15}, "the straight stretch leaves room for dropped scans"
    assert len(stream.plan.anchors) >= 4, "the turn should re-anchor several times"
    runtime = StreamingPredictor.from_export_dir(export_dir,
                                                 config=StreamConfig(output_frame="rolling"), backend="onnxruntime")
    assert runtime.mode_name == "streaming"
    got = {}
    for j in range(FRAMES):
        if j in drops:
            continue
        r = runtime.push(drive.scan(j), drive.poses()[j], drive.timestamps[j])
        if r.forecast is not None:
            got[j] = r.forecast
    model = load_checkpoint(export_dir / CHECKPOINT).model.eval()
    sample = StreamSample(stream.plan, stream.index, torch.from_numpy(stream.ogm.astype(np.float32)),
                          torch.from_numpy(stream.visible.astype(np.float32)), frozenset(drops))
    with torch.no_grad():
        out = streaming_rollout(model, [sample], TINY_ROLLING.rolling.stride_cells, lambda j: True)
    want = {br.scan: br for br in out.branches}
    assert set(want) == set(got) and len(got) == FRAMES - len(drops) - 9   # 9: warming up
    worst = 0.0
    for j, f in got.items():
        br = want[j]
        assert f.frame_pose == stream.plan.anchors[br.anchor].frame_pose(br.cell)
        worst = max(worst, float(np.abs(torch.sigmoid(br.logits).numpy() - f.raw_probs).max()))
    assert worst < 1e-4


def test_a_branch_reuses_the_observed_steps_flow(prior_export_dir, stream, monkeypatch,
                                                 one_torch_thread):
    """With the compensation prior, the observed step has already computed the Farneback flow
    of the track's last two inputs; the prediction phase after it takes that flow, so
    branching after every scan costs no flow beyond the observed steps' own."""
    import ogm_infer.advection as advection

    model = load_checkpoint(prior_export_dir / CHECKPOINT).model.eval()
    sample = StreamSample(stream.plan, stream.index, torch.from_numpy(stream.ogm.astype(np.float32)),
                          torch.from_numpy(stream.visible.astype(np.float32)))
    flows = []
    real = advection.farneback_flow_hw2
    monkeypatch.setattr(advection, "farneback_flow_hw2", lambda *a, **k: flows.append(1) or real(*a, **k))

    def count(branch_at):
        flows.clear()
        with torch.no_grad():
            out = streaming_rollout(model, [sample], TINY_ROLLING.rolling.stride_cells, branch_at)
        return len(flows), len(out.branches)

    plain, none = count(lambda j: False)
    branched, branches = count(lambda j: True)
    assert none == 0 and branches > 20 and plain > 0
    assert branched == plain


def test_an_age_bound_reanchors_on_both_sides_alike(export_dir, drive, tmp_path, one_torch_thread):
    """With ``max_age`` the schedule also re-anchors every ``max_age`` scans on the straight
    stretch (no heading drift), so no carried state outlives it; the runtime and the torch
    rollout still agree forecast for forecast (atol 1e-4)."""
    from ogm_export.export import relabel_formulation
    from ogm_infer.formulation import Formulation

    aged = Formulation.make_rolling(stride_cells=4, reanchor_deg=6.0, reanchor_lag=2, max_age=8)
    src = relabel_formulation(export_dir, tmp_path / "aged", aged)
    path = tmp_path / "aged.npz"
    write_segment(path, build_stream(drive, GridBuilder(SPEC, PreprocessConfig()), aged, 0, FRAMES,
                                     10, 10))
    stream = read_stream(path, SPEC, aged, 10, 10)
    started = stream.plan.started
    # The straight stretch (heading fixed until the turn) re-anchors by age alone.
    assert started[1] == 8 and drive.poses()[8].yaw == drive.poses()[0].yaw
    assert all(b - a <= 8 for a, b in zip(started, started[1:]))
    runtime = StreamingPredictor.from_export_dir(src, config=StreamConfig(output_frame="rolling"),
                                                 backend="onnxruntime")
    got, runtime_started = {}, {}
    for j in range(FRAMES):
        r = runtime.push(drive.scan(j), drive.poses()[j], drive.timestamps[j])
        if r.forecast is not None:
            got[j] = r.forecast.raw_probs
        schedule = runtime.stream_state.carry.schedule
        runtime_started.update({a.index: a.started for a in schedule.anchors})
    assert [runtime_started[k] for k in sorted(runtime_started)] == list(started)
    model = load_checkpoint(export_dir / CHECKPOINT).model.eval()
    sample = StreamSample(stream.plan, stream.index, torch.from_numpy(stream.ogm.astype(np.float32)),
                          torch.from_numpy(stream.visible.astype(np.float32)))
    with torch.no_grad():
        out = streaming_rollout(model, [sample], aged.rolling.stride_cells, lambda j: True)
    want = {br.scan: torch.sigmoid(br.logits).numpy() for br in out.branches}
    assert set(want) == set(got)
    assert max(float(np.abs(want[j] - got[j]).max()) for j in got) < 1e-4
