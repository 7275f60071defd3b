"""ogm-export records the sensor setups the exporting person vouches for, and refuses limits
that leave out the model's own setup; ``--sensor-limits-from DATASET`` spans the setups a
dataset's manifest mixes, marking what only simulated drives reached."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tiny_export import write_checkpoint

from ogm_export.export import main as export_main
from ogm_export.metadata import SIMULATED_SOURCE, ExportError, build_metadata
from ogm_infer import StreamingPredictor
from ogm_infer.exported_model import ExportedModel
from ogm_infer.lidar_presets import OS1_64, OS1_128, VLP_16, VLP_32C
from ogm_infer.scan_to_grid import PreprocessConfig, SensorLimits, SensorSetup
from ogm_infer.sensor import SetupOutsideLimits, check_setup
from ogm_models.checkpoint import load_checkpoint
from ogm_models.evaluate import EvaluationError, setups_outside_limits


def test_limits_go_into_the_metadata_and_must_contain_the_models_own_setup(tmp_path):
    ckpt = load_checkpoint(write_checkpoint(tmp_path / "m.pt", "diff2", "diff"))
    limits = SensorLimits(sensor_height=(1.6, 2.0), fov_center_deg=(-2, 2), fov_width_deg=(80, 90))
    md, provenance = build_metadata(ckpt, "m.pt", sensor_limits=limits)
    assert md.sensor_limits == limits and provenance["origin"]["sensor_limits"] == "command line"
    assert build_metadata(ckpt, "m.pt")[0].sensor_limits is None
    with pytest.raises(ExportError, match="do not contain the model's own setup"):
        build_metadata(ckpt, "m.pt", sensor_limits=SensorLimits(
            sensor_height=(1.8, 2.0), fov_center_deg=(-2, 2), fov_width_deg=(80, 90)))


# --- limits spanning what a dataset mixes --------------------------------------------------------
KITTI = PreprocessConfig().sensor_setup()
MIX = {"sim_0000": dataclasses.replace(KITTI, lidar=VLP_16, sensor_height=1.5),
       "sim_0001": dataclasses.replace(KITTI, lidar=OS1_64, sensor_height=2.0)}


def _manifest(folder: Path, kind: str, setups: dict[str, SensorSetup] | None) -> Path:
    """A dataset manifest as ogm-prepare writes it: source, preprocessing, and sensor_setups
    (drive -> SensorSetup.to_dict()) where its drives are not all the preprocessing's own."""
    folder.mkdir(parents=True)
    doc = {"version": 1, "source": {"kind": kind, "root": str(folder)},
           "preprocess": PreprocessConfig().to_dict(), "segments": []}
    if setups:
        doc["sensor_setups"] = {k: v.to_dict() for k, v in setups.items()}
    (folder / "manifest.json").write_text(json.dumps(doc))
    return folder


def test_limits_from_a_mixed_manifest_span_both_presets_and_mark_what_only_simulation_saw(tmp_path):
    ckpt = load_checkpoint(write_checkpoint(tmp_path / "m.pt", "diff2", "diff"))
    sim = _manifest(tmp_path / "sim", SIMULATED_SOURCE, MIX)
    md, provenance = build_metadata(ckpt, "m.pt", limits_from=[sim / "manifest.json"])
    limits = md.sensor_limits
    assert limits.sensor_height == (1.5, 2.0) and limits.beams == (16, 64)
    assert limits.vertical_fov_deg == (KITTI.lidar.beams.vertical_fov_deg, 45.0)
    assert limits.simulated_only == ("sensor_height", "beams", "vertical_fov_deg")
    assert "validated only in simulation: sensor_height, beams, vertical_fov_deg" in \
        provenance["origin"]["sensor_limits"]
    # A setup in between is accepted; one outside is refused naming the limit.
    own = md.preprocess.sensor_setup()
    assert check_setup(dataclasses.replace(KITTI, lidar=VLP_32C, sensor_height=1.8), own,
                       limits) == ()
    with pytest.raises(SetupOutsideLimits, match=r"beams 128 outside the model's \[16, 64\]"):
        check_setup(dataclasses.replace(KITTI, lidar=OS1_128), own, limits)
    with pytest.raises(SetupOutsideLimits, match=r"sensor_height 2.3 outside the model's \[1.5, 2\]"):
        check_setup(dataclasses.replace(KITTI, sensor_height=2.3), own, limits)
    # Recorded drives of a VLP-16 validate the beams on real data, not the heights.
    real = _manifest(tmp_path / "real", "kitti_raw", {"car": MIX["sim_0000"]})
    md, _ = build_metadata(ckpt, "m.pt", limits_from=[sim, real])
    assert md.sensor_limits.simulated_only == ("sensor_height", "vertical_fov_deg")
    # A recorded dataset of the model's own setup alone adds nothing to accept.
    md, _ = build_metadata(ckpt, "m.pt", limits_from=[_manifest(tmp_path / "own", "kitti_raw", None)])
    assert md.sensor_limits.outside(KITTI) == {} and md.sensor_limits.beams == (64, 64)
    assert md.sensor_limits.simulated_only == ()
    with pytest.raises(ExportError, match="not both"):
        build_metadata(ckpt, "m.pt", sensor_limits=limits, limits_from=[sim])


def test_the_simulated_source_kind_is_the_simulators():
    from ogm_datasets.sim.record import synthetic_source
    assert synthetic_source("/x", {})["kind"] == SIMULATED_SOURCE


def test_ogm_export_records_limits_from_a_manifest_and_the_runtime_applies_them(tmp_path, capsys):
    ckpt = write_checkpoint(tmp_path / "m.pt", "diff2", "diff")
    sim = _manifest(tmp_path / "sim", SIMULATED_SOURCE, MIX)
    out = tmp_path / "export"
    assert export_main([str(ckpt), "--out", str(out), "--sensor-limits-from", str(sim)]) == 0
    assert "validated only in simulation: sensor_height, beams, vertical_fov_deg" in \
        capsys.readouterr().out
    model = ExportedModel.load(out, backend="onnxruntime")
    assert model.metadata.sensor_limits.simulated_only == ("sensor_height", "beams",
                                                           "vertical_fov_deg")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["metadata"]["sensor_limits"]["simulated_only"] == [
        "sensor_height", "beams", "vertical_fov_deg"]
    # The checkpoint shipped beside the graphs accepts what they accept (ogm-eval reads it).
    shipped = load_checkpoint(out / "checkpoint.pt")
    assert SensorLimits.from_dict(shipped.metadata["sensor_limits"]) == \
        model.metadata.sensor_limits
    original = load_checkpoint(ckpt)
    assert all(torch.equal(a, b) for a, b in zip(shipped.model.state_dict().values(),
                                                 original.model.state_dict().values()))
    assert {k: v for k, v in shipped.metadata.items() if k != "sensor_limits"} == \
        original.metadata
    sim_info = SimpleNamespace(root=sim, manifest=json.loads((sim / "manifest.json").read_text()))
    assert setups_outside_limits(shipped, "checkpoint.pt", sim_info, None) == {}
    with pytest.raises(EvaluationError, match="--outside-limits"):
        setups_outside_limits(original, "m.pt", sim_info, None)
    between = dataclasses.replace(KITTI, lidar=VLP_32C, sensor_height=1.8)
    assert StreamingPredictor(model, sensor=between).preprocess.lidar == VLP_32C
    with pytest.raises(SetupOutsideLimits, match="beams 128 outside"):
        StreamingPredictor(model, sensor=dataclasses.replace(KITTI, lidar=OS1_128))
    assert export_main([str(ckpt), "--out", str(tmp_path / "e2"), "--sensor-limits-from",
                        str(tmp_path / "nothing")]) == 2
    assert "cannot read the dataset manifest" in capsys.readouterr().err
