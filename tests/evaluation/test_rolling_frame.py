"""ogm-predict's rolling-frame report: each forecast's heading offset from streaming mode's
rolling frame and the scans since the frame's anchor, and %TP pooled per band of heading offset;
the same offsets in either mode, so the two modes' bands pair."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import KITTI_DATE, KITTI_DRIVE
from tiny_export import TINY_ROLLING, tiny_export
from turning_drive import TurningDrive

from ogm_evaluation.metrics import MetricsConfig, summarize
from ogm_evaluation.replay import main, replay
from ogm_evaluation.rolling_frame import (OFFSET_BANDS_DEG, FrameOffset, FrameOffsets, band_of,
                                          summarize_rolling_frame)
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor


@pytest.fixture(scope="module")
def rolling_export(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling")


def test_offsets_are_the_streams_own_frame_and_the_heading_turned_since_its_anchor(rolling_export):
    """On a drive that turns 20 degrees a second the offsets stepped from the poses alone are the
    streaming stream's own answering frame, the offset is the yaw turned since the scan whose pose
    anchors it, and it falls back when a re-anchor takes over."""
    drive = TurningDrive(44)
    poses = drive.poses()
    stream = StreamingPredictor.from_export_dir(rolling_export, mode="streaming")
    frames = FrameOffsets(stream.spec, stream.model.metadata.formulation.rolling)
    offsets = []
    for j in range(drive.num_frames):
        stream.push(drive.scan(j), poses[j], float(drive.timestamps[j]))
        o = frames.push(poses[j])
        carry = stream.stream_state.carry
        assert o.heading_deg == carry.track.anchor.drift(poses[j])
        assert carry.track.anchor == carry.schedule.active.anchor
        anchor = poses[j - o.anchor_age]
        turned = math.degrees(abs(math.remainder(poses[j].yaw - anchor.yaw, 2 * math.pi)))
        assert o.heading_deg == pytest.approx(turned, abs=1e-9)
        offsets.append(o)
    heading = np.array([o.heading_deg for o in offsets])
    assert heading[:20].max() == 0.0                      # the straight before the turn
    # In the turn the offset passes the model's threshold by the re-anchor lag at most, then drops.
    lag_deg = math.degrees(0.35 * 0.1) * (TINY_ROLLING.rolling.reanchor_lag + 1)
    assert heading.max() <= TINY_ROLLING.rolling.reanchor_deg + lag_deg
    assert (np.diff(heading[24:]) < -1.0).any()
    assert max(o.anchor_age for o in offsets) >= 20   # one anchor through the straight
    frames.restart()
    assert frames.push(poses[30]) == FrameOffset(0.0, 0)


def test_bands_partition_the_forecasts_and_their_pooled_tp(rolling_export, kitti_root):
    drive = KittiDrive(kitti_root / KITTI_DATE / f"{KITTI_DATE}_drive_{KITTI_DRIVE}_sync")
    metrics = MetricsConfig()
    run = replay(drive, StreamingPredictor.from_export_dir(rolling_export, mode="streaming"), 30,
                 metrics=metrics, progress=False)
    assert len(run.frame_offsets) == len(run.scored) == 11
    doc = summarize_rolling_frame(run.scored, run.frame_offsets)
    bands = doc["tp_by_heading_offset"]
    assert [b["heading_deg_min"] for b in bands] == list(OFFSET_BANDS_DEG)
    assert sum(b["forecasts"] for b in bands) == doc["forecasts"] == 11
    # The bands' counts pooled together give summarize's %TP over the prediction frames.
    occupied = [sum(int(c.counts[c.horizon_frames("prediction"), 0, :2].sum())
                    for c, o in zip(run.scored, run.frame_offsets) if band_of(o.heading_deg) == b)
                for b in range(len(bands))]
    pooled = sum(b["tp"] * n for b, n in zip(bands, occupied) if n) / sum(occupied)
    whole = summarize(run.scored, metrics)["regions"]["all"]["prediction"]["tp"]["value"]
    assert pooled == pytest.approx(whole, rel=1e-9)
    assert doc["anchor_age_scans"]["max"] <= drive.num_frames
    # Exact mode's forecasts get the offsets streaming mode's frame has at the same t0s.
    exact = replay(drive, StreamingPredictor.from_export_dir(rolling_export, mode="exact"), 30,
                   metrics=metrics, progress=False)
    assert exact.frame_offsets == run.frame_offsets


def test_bands_of_heading_offsets():
    assert [band_of(x) for x in (0.0, 0.99, 1.0, 2.4, 2.5, 7.0, 10.0, 14.9)] == [0, 0, 1, 1, 2, 3, 4, 4]
    with pytest.raises(ValueError, match="frame offsets"):
        summarize_rolling_frame([], [FrameOffset(0.0, 0)])


def test_ogm_predict_reports_the_rolling_frame_in_both_modes_for_rolling_models_only(
        rolling_export, tmp_path_factory, kitti_root, tmp_path):
    segment_export = tiny_export(tmp_path_factory, "diff2", "diff")
    reports = {}
    for name, model, mode in (("streaming", rolling_export, "streaming"),
                              ("exact", rolling_export, "exact"),
                              ("segment", segment_export, "exact")):
        out = tmp_path / name
        assert main(["--kitti-root", str(kitti_root), "--drive", KITTI_DRIVE, "--model-dir",
                     str(model), "--mode", mode, "--out", str(out), "--frames", "22",
                     "--images", "0", "--no-progress"]) == 0
        reports[name] = json.loads((out / "metrics.json").read_text()).get("rolling_frame")
    assert reports["segment"] is None
    streaming, exact = reports["streaming"], reports["exact"]
    assert streaming["forecasts"] == exact["forecasts"] == 3
    assert streaming["heading_offset_deg"] == exact["heading_offset_deg"]
    assert [b["forecasts"] for b in streaming["tp_by_heading_offset"]] == \
        [b["forecasts"] for b in exact["tp_by_heading_offset"]]
    assert 0.0 <= streaming["heading_offset_deg"]["median"] <= streaming["heading_offset_deg"]["max"]
