"""A model carries its sensor setup (mounting height, camera field of view: its PreprocessConfig)
and, from export format 1.2, the other setups it accepts (ogm.sensor_limits). The runtime builds
grids for another setup only inside those limits, and says which field is outside."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from tiny_export import tiny_export, with_metadata

from ogm_infer.errors import ConfigError, ConfigMismatch
from ogm_infer.export_format import MUST_UNDERSTAND, PREFIX, ModelMetadata
from ogm_infer.exported_model import ExportedModel
from ogm_infer.geometry import Pose2D
from ogm_infer import StreamingPredictor
from ogm_infer.scan_to_grid import PreprocessConfig, SensorLimits, SensorSetup
from ogm_infer.sensor import EvaluationOverride, SetupOutsideLimits
from ogm_infer.sensor_preprocess import preprocess_for_setup

LIMITS = SensorLimits(sensor_height=(1.5, 2.2), fov_center_deg=(-5.0, 5.0),
                      fov_width_deg=(60.0, 90.0))


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff")


@pytest.fixture(scope="module")
def limited_dir(export_dir, tmp_path_factory):
    md = dataclasses.replace(ExportedModel.load(export_dir, backend="onnxruntime").metadata, sensor_limits=LIMITS)
    return with_metadata(export_dir, tmp_path_factory.mktemp("limits") / "export", md)


def test_sensor_limits_travel_in_the_metadata_and_older_exports_have_none(limited_dir, export_dir):
    md = ExportedModel.load(limited_dir, backend="onnxruntime").metadata
    assert md.sensor_limits == LIMITS
    props = {g.name: md.to_props(g.name) for g in md.graphs}
    assert ModelMetadata.from_props(props, "x") == md
    # An export written before the key existed (format 1.1) reads "no limits".
    for p in props.values():
        del p[PREFIX + "sensor_limits"]
    assert ModelMetadata.from_props(props, "x").sensor_limits is None
    assert ExportedModel.load(export_dir, backend="onnxruntime").metadata.sensor_limits is None
    # It only widens what a runtime accepts, so an old runtime may ignore it: not required.
    assert "sensor_limits" not in MUST_UNDERSTAND


def test_the_setup_is_the_preprocessings_sensor_fields():
    cfg = PreprocessConfig()
    setup = cfg.sensor_setup()
    assert setup == SensorSetup(cfg.sensor_height, cfg.fov_center_deg, cfg.fov_width_deg)
    other = cfg.with_sensor(SensorSetup(2.0, 3.0, 70.0))
    assert (other.sensor_height, other.fov_center_deg, other.fov_width_deg) == (2.0, 3.0, 70.0)
    assert dataclasses.replace(other, sensor_height=cfg.sensor_height, fov_center_deg=cfg.fov_center_deg,
                               fov_width_deg=cfg.fov_width_deg) == cfg
    with pytest.raises(ConfigError, match="finite"):
        SensorLimits(sensor_height=(2.0, 1.0), fov_center_deg=(0, 0), fov_width_deg=(1, 2))


def _scans(n: int = 10):
    rng = np.random.default_rng(3)
    out = []
    for _ in range(n):
        xy = rng.uniform(-30, 30, (4000, 2))
        z = np.where(rng.random(4000) < 0.5, -1.73, rng.uniform(-1.4, 0.5, 4000))
        out.append(np.column_stack([xy, z, rng.random(4000)]).astype(np.float32))
    return out


def _forecast(p: StreamingPredictor):
    for i, pts in enumerate(_scans()):
        r = p.push(pts, Pose2D(0.5 * i, 0.0, 0.0), 0.1 * i)
    return r.forecast


def test_another_setup_inside_the_limits_builds_its_grids(limited_dir):
    own = StreamingPredictor.from_export_dir(limited_dir, backend="onnxruntime")
    narrow = StreamingPredictor.from_export_dir(limited_dir, sensor=SensorSetup(1.9, -0.49, 60.0),
                                                backend="onnxruntime")
    assert narrow.preprocess.fov_width_deg == 60.0 and own.preprocess == own.model.preprocess
    assert narrow.new_stream().preprocess == narrow.preprocess
    # A narrower camera view leaves more of the grid without evidence.
    assert _forecast(narrow).no_evidence.sum() > _forecast(own).no_evidence.sum()


def test_a_setup_the_model_does_not_accept_is_refused_by_field(limited_dir, export_dir):
    with pytest.raises(ConfigMismatch, match=r"sensor_height 2\.5 outside the model's \[1\.5, 2\.2\]"):
        StreamingPredictor.from_export_dir(limited_dir, sensor=SensorSetup(2.5, 0.0, 81.43),
                                           backend="onnxruntime")
    with pytest.raises(ConfigMismatch, match=r"\{'sensor_height': \(1\.9, 1\.73\)\}; this model "
                                             r"accepts only its own setup"):
        StreamingPredictor.from_export_dir(export_dir, sensor=SensorSetup(1.9, -0.49, 81.43),
                                           backend="onnxruntime")
    own = ExportedModel.load(export_dir, backend="onnxruntime").preprocess.sensor_setup()
    assert StreamingPredictor.from_export_dir(export_dir, sensor=own,
                                              backend="onnxruntime").sensor == own


def test_an_evaluation_override_runs_a_refused_setup_and_the_stream_reports_it(limited_dir):
    outside = SensorSetup(2.5, -0.49, 60.0)
    model = ExportedModel.load(limited_dir, backend="onnxruntime")
    with pytest.raises(SetupOutsideLimits):
        StreamingPredictor(model, sensor=outside)
    override = EvaluationOverride("a 2.5 m mount scored for the per-setup table")
    stream = StreamingPredictor(model, sensor=outside, override=override)
    assert stream.preprocess == preprocess_for_setup(model.preprocess, outside)
    assert stream.setup_report() == {
        "setup": outside.to_dict(), "override": override.reason,
        "outside_limits": ["sensor_height 2.5 outside the model's [1.5, 2.2]"]}
    # It scores: the grids are that setup's (its narrow camera view leaves more cells unseen).
    own = StreamingPredictor(model)
    assert _forecast(stream).no_evidence.sum() > _forecast(own).no_evidence.sum()
    # Streams made from it keep setup and override; another setup is judged on its own.
    assert stream.new_stream().setup_report() == stream.setup_report()
    with pytest.raises(SetupOutsideLimits):
        stream.new_stream(sensor=SensorSetup(2.6, -0.49, 60.0))
    # Inside the limits (or without a setup) the override changes nothing and is not reported.
    inside = StreamingPredictor(model, sensor=SensorSetup(1.9, -0.49, 60.0), override=override)
    assert inside.setup_report()["override"] is None and inside.setup_report()["outside_limits"] == []
    assert StreamingPredictor.from_export_dir(limited_dir, backend="onnxruntime",
                                              override=override).setup_report()["override"] is None
