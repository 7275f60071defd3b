import json
from pathlib import Path

import numpy as np
import pytest

from kitti_copy import copy_drive
from ogm_datasets import prepare, render
from ogm_infer.geometry import GridSpec
from ogm_datasets.kitti import KittiDrive, KittiFormatError, SensorGeometry
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig
from ogm_datasets.segments import (DatasetError, build_dataset, build_drive_segments,
                                     read_dataset_manifest, read_segment, segment_starts)
from ogm_datasets.tracklets import boxes_to_mask
from ogm_infer.warp import frames_to_common_frame, warp_to_frame

XML = Path(__file__).parents[1] / "fixtures" / "tracklet_labels.xml"
SMALL = GridSpec.centered(64, 64, 0.8)


@pytest.fixture(scope="module")
def drive(kitti_root):
    return KittiDrive.open(kitti_root, "2011_09_26", "0013")


@pytest.fixture(scope="module")
def built(drive, tmp_path_factory):
    out = tmp_path_factory.mktemp("segments")
    records = build_drive_segments(drive, GridSpec(), PreprocessConfig(), out, stride=20, progress=False)
    return out, records


def _iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def test_segment_starts():
    assert segment_starts(64) == [0, 20, 40]
    assert segment_starts(64, stride=10) == [0, 10, 20, 30, 40]
    assert segment_starts(19) == []
    with pytest.raises(ValueError):
        segment_starts(64, stride=0)


def test_segment_fields(built, drive):
    out, records = built
    assert [r.start_frame for r in records] == [0, 20, 40]
    assert [r.file for r in records] == [f"2011_09_26_drive_0013_{s:06d}.npz" for s in (0, 20, 40)]
    seg = read_segment(out / records[1].file)
    assert set(seg) == {"ogm", "visible", "poses", "timestamps", "frames", "t0_index"}  # no labels
    assert seg["ogm"].shape == (20, 256, 256) and seg["ogm"].dtype == np.uint8
    assert set(np.unique(seg["ogm"])) <= {0, 1}
    assert seg["visible"].dtype == bool and seg["visible"].shape == (20, 256, 256)
    assert not np.any(seg["ogm"].astype(bool) & ~seg["visible"])       # occupied only where seen
    assert int(seg["t0_index"]) == 9
    assert np.array_equal(seg["frames"], np.arange(20, 40))
    assert np.array_equal(seg["timestamps"], drive.timestamps[20:40])
    assert np.allclose(seg["poses"], [drive.poses()[k].as_array() for k in range(20, 40)])
    # every frame holds evidence: the warp did not lose whole grids
    assert np.all(seg["visible"].reshape(20, -1).mean(axis=1) > 0.05)


def test_t0_frame_is_unwarped_and_the_others_are_warped_once(built, drive):
    out, records = built
    seg = read_segment(out / records[0].file)
    builder = GridBuilder(GridSpec(), PreprocessConfig())
    raw = [builder(drive.scan(k)) for k in range(20)]
    poses = drive.poses()[:20]
    assert np.array_equal(seg["ogm"][9].astype(bool), raw[9].occupied & raw[9].visible)
    assert np.array_equal(seg["visible"][9], raw[9].visible)
    for k in (0, 19):
        expected = warp_to_frame(raw[k].visible, GridSpec(), poses[k], poses[9])
        assert np.array_equal(seg["visible"][k], expected)
        assert not np.array_equal(seg["visible"][k], raw[k].visible)
    # static structure of frame 1 (9 m behind t0) overlays t0 far better after the warp
    occ = seg["ogm"].astype(bool)
    assert _iou(occ[0], occ[9]) > 1.5 * _iou(raw[0].occupied, raw[9].occupied)


def test_frames_to_common_frame_checks_lengths(drive):
    builder = GridBuilder(SMALL, PreprocessConfig())
    frame = builder(drive.scan(0))
    with pytest.raises(ValueError, match="2 grid frames but 1 poses"):
        frames_to_common_frame([frame, frame], drive.poses()[:1], drive.poses()[0], SMALL)
    occ, vis = frames_to_common_frame([frame], drive.poses()[:1], drive.poses()[0], SMALL)
    assert occ.shape == vis.shape == (1, 64, 64) and occ.dtype == vis.dtype == bool


def test_deterministic_and_rerun_skips(built, drive, tmp_path):
    out, records = built
    again = build_drive_segments(drive, GridSpec(), PreprocessConfig(), tmp_path, progress=False)
    assert again == records
    for r in records:
        assert (tmp_path / r.file).read_bytes() == (out / r.file).read_bytes()
    stamps = {r.file: (tmp_path / r.file).stat().st_mtime_ns for r in records}
    (tmp_path / records[1].file).unlink()
    build_drive_segments(drive, GridSpec(), PreprocessConfig(), tmp_path, progress=False)
    assert (tmp_path / records[0].file).stat().st_mtime_ns == stamps[records[0].file]
    assert (tmp_path / records[1].file).read_bytes() == (out / records[1].file).read_bytes()


def test_objects_from_tracklets(kitti_root, tmp_path):
    drive_dir = copy_drive(kitti_root, tmp_path / "kitti", frames=5)
    (drive_dir / "tracklet_labels.xml").write_text(XML.read_text())
    drive = KittiDrive(drive_dir)
    spec = GridSpec()
    (record,) = build_drive_segments(drive, spec, PreprocessConfig(), tmp_path / "out", length=4,
                                     t0_index=2, stride=4, progress=False)
    seg = read_segment(tmp_path / "out" / record.file)
    assert seg["objects"].shape == (4, 256, 256) and seg["objects"].dtype == bool
    assert np.array_equal(seg["objects"][2], boxes_to_mask(drive.object_boxes(2), spec))
    poses = drive.poses()
    assert np.array_equal(seg["objects"][0], warp_to_frame(boxes_to_mask(drive.object_boxes(0), spec),
                                                           spec, poses[0], poses[2]))
    # frame 0's car moved with the ego car's 2.4 m forward motion: it appears nearer in t0's grid
    rows0 = np.nonzero(seg["objects"][0])[0].mean()
    rows_raw = np.nonzero(boxes_to_mask(drive.object_boxes(0), spec))[0].mean()
    assert (rows0 - rows_raw) * spec.resolution == pytest.approx(np.hypot(*(poses[2].as_array()[:2] - poses[0].as_array()[:2])), abs=0.5)


def test_dataset_manifest_and_workers(kitti_root, drive, tmp_path):
    config = PreprocessConfig()
    source = {"kind": "kitti_raw", "root": str(kitti_root)}
    m1 = build_dataset([drive.path], tmp_path / "a", SMALL, config, source, stride=10,
                       workers=1, progress=False)
    m2 = build_dataset([drive.path], tmp_path / "b", SMALL, config, source, stride=10,
                       workers=2, progress=False)
    assert m1 == m2 == read_dataset_manifest(tmp_path / "a")
    assert m1["version"] == 1 and m1["source"] == source
    assert GridSpec.from_dict(m1["grid_spec"]) == SMALL
    assert PreprocessConfig.from_dict(m1["preprocess"]) == config
    assert set(m1["farneback"]) >= {"pyr_scale", "levels", "winsize"}
    assert (m1["segment_length"], m1["t0_index"]) == (20, 9)
    assert [s["start_frame"] for s in m1["segments"]] == [0, 10, 20, 30, 40]
    for s in m1["segments"]:
        assert (tmp_path / "a" / s["file"]).read_bytes() == (tmp_path / "b" / s["file"]).read_bytes()
    assert (tmp_path / "a" / "manifest.json").read_bytes() == (tmp_path / "b" / "manifest.json").read_bytes()
    other = PreprocessConfig.from_dict(dict(config.to_dict(), height_min=0.4))
    with pytest.raises(DatasetError, match="built with another preprocess"):
        build_dataset([drive.path], tmp_path / "a", SMALL, other, source, progress=False)


def test_bad_scan_stops_the_build_with_its_file_named(kitti_root, tmp_path):
    drive_dir = copy_drive(kitti_root, tmp_path / "kitti", frames=20)
    bad = drive_dir / "velodyne_points" / "data" / "0000000007.bin"
    data = bad.read_bytes()
    bad.unlink()
    bad.write_bytes(data[:-4])
    with pytest.raises(KittiFormatError, match="0000000007.bin: size"):
        build_dataset([drive_dir], tmp_path / "out", SMALL, PreprocessConfig(), {}, workers=2,
                      progress=False)
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_fov_mismatch_warns(drive, tmp_path):
    geometry = SensorGeometry.from_dict(dict(SensorGeometry.from_calib(drive.calib).to_dict(),
                                             fov_width_deg=120.0))
    with pytest.warns(UserWarning, match="camera field of view from the calibration"):
        build_dataset([drive.path], tmp_path, SMALL, PreprocessConfig(), {}, geometry=geometry,
                      progress=False)


def test_read_segment_rejects_bad_files(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, ogm=np.zeros((3, 4, 4), np.uint8), visible=np.zeros((2, 4, 4), bool),
             poses=np.zeros((3, 3)), timestamps=np.zeros(3), t0_index=np.int64(1))
    with pytest.raises(DatasetError, match=r"bad.npz: visible must be bool \(3, 4, 4\)"):
        read_segment(bad)
    bad.write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="not a readable"):
        read_segment(bad)


def test_prepare_and_render_commands(kitti_root, tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["kitti", "--root", str(kitti_root), "--drive", "0013", "--out", str(out),
            "--rows", "64", "--cols", "64", "--resolution", "0.8"]
    assert prepare.main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert len(manifest["segments"]) == 3 and manifest["grid_spec"]["rows"] == 64
    assert prepare.main(args[:4] + ["0099"] + args[5:]) == 2
    assert "drive '0099' not found" in capsys.readouterr().err
    assert prepare.main(["kitti", "--root", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "KITTI root folder missing" in capsys.readouterr().err

    seg = out / manifest["segments"][0]["file"]
    assert render.main([str(seg), "--out", str(tmp_path / "png"), "--gif", "--montage", "3", "--scale", "1"]) == 0
    pngs = sorted((tmp_path / "png").glob("*_[0-9][0-9].png"))
    assert len(pngs) == 20 and (tmp_path / "png" / f"{seg.stem}.gif").is_file()
    assert render.main([str(tmp_path / "missing.npz"), "--out", str(tmp_path / "png")]) == 2


def test_render_colours():
    ogm = np.zeros((2, 32, 32), np.uint8)
    ogm[:, 20, 20] = 1
    visible = np.zeros((2, 32, 32), bool)
    visible[:, :24] = True
    images = render.render_sequence({"ogm": ogm, "visible": visible}, scale=1)
    img = images[1]                                   # the frame label sits in the top rows
    assert tuple(img[20, 20]) == (255, 255, 255)      # occupied
    assert tuple(img[22, 25]) == (0, 0, 0)            # free
    assert tuple(img[28, 28]) == render.UNKNOWN_GREY  # unknown
    assert render.montage(images, 2).shape == (32, 68, 3)
    with pytest.raises(render.RenderError, match="no array 'probs'"):
        render.render_sequence({"ogm": ogm}, key="probs")
