"""ogm-export: valid graphs with a dynamic batch axis, complete metadata, manifest checksums, the
runtime's refusal of inconsistent exports and configurations, and PyTorch/onnxruntime parity
over full rollouts on grids from the real KITTI sample."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import onnx
import pytest
from tiny_export import SPEC, tiny_export, write_checkpoint

from ogm_export.export import main as export_main
from ogm_export.metadata import ExportError
from ogm_export.parity import ATOL, TOLERANCE, parity
from ogm_datasets.kitti import KittiDrive
from ogm_infer.errors import ConfigMismatch
from ogm_infer.features import FarnebackParams
from ogm_infer.export_format import MANIFEST, ExportFormatError, ModelMetadata
from ogm_infer.exported_model import ExportedModel, InvalidModelInput
from ogm_infer.formulation import Formulation
from ogm_infer.scan_to_grid import PreprocessConfig
from ogm_datasets.segments import DriveGrids, build_segment

# One configuration of every architecture and every feature kind.
CONFIGS = [("ed", "none"), ("ed_di", "farneback"), ("diff1", "diff"), ("diff2", "diff")]


@pytest.fixture(scope="module")
def sample_grids(kitti_root):
    """Two 20-frame segments of the real sample, as ogm-prepare builds them, at the test size."""
    drive = KittiDrive.open(kitti_root, "2011_09_26", "0013")
    grids = DriveGrids(drive, SPEC, PreprocessConfig())
    return np.stack([build_segment(grids, s)["ogm"] for s in (0, 40)]).astype(np.float32)


@pytest.mark.parametrize("kind,features", CONFIGS)
def test_graphs_are_valid_with_dynamic_batch_and_full_metadata(tmp_path_factory, kind, features):
    d = tiny_export(tmp_path_factory, kind, features)
    manifest = json.loads((d / MANIFEST).read_text())
    md = ModelMetadata.from_dict(manifest["metadata"])
    assert [g.file for g in md.graphs] == (["diff_learner.onnx", "classifier.onnx"]
                                           if kind.startswith("diff") else ["net.onnx"])
    for g in md.graphs:
        proto = onnx.load(str(d / g.file))
        onnx.checker.check_model(proto, full_check=True)
        assert max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")) >= 17
        for v in list(proto.graph.input) + list(proto.graph.output):
            assert v.type.tensor_type.shape.dim[0].dim_param, f"{g.file}:{v.name} has a fixed batch"
        props = {p.key: p.value for p in proto.metadata_props}
        assert props == md.to_props(g.name)
        for key in ("ogm.preprocess", "ogm.farneback", "ogm.grid_spec", "ogm.unknown_encoding",
                    "ogm.output_meaning", "ogm.dt", "ogm.tau_i", "ogm.tau_p", "ogm.model_kind"):
            assert props[key]
        assert bool(props["ogm.state_shapes"]) == bool(g.state_names)
        assert PreprocessConfig.from_dict(json.loads(props["ogm.preprocess"])) == PreprocessConfig()
    assert md.feedback == ("blank" if (kind, features) == ("ed", "none") else "prediction")
    assert set(manifest["files"]) == {g.file for g in md.graphs} | {"checkpoint.pt"}
    if kind == "diff2":  # the classifier's ConvLSTM state is at full resolution
        assert md.graph("classifier").state_shapes == ((4, 64, 64), (4, 64, 64))


@pytest.mark.parametrize("kind,features", CONFIGS)
def test_parity_full_rollout_on_real_grids(tmp_path_factory, sample_grids, kind, features):
    report = parity(tiny_export(tmp_path_factory, kind, features), sample_grids)
    assert report.steps == 19
    expected = {"probs"} | ({"compensation"} if kind.startswith("diff") else set())
    assert expected <= set(report.max_abs) and len(report.max_abs) > len(expected)
    # Farneback features are a discontinuous function of the fed-back grid (uint8 rounding): an
    # output 1e-6 apart can flip a rounding and move the flow. On an AMD EPYC (AVX2) that put
    # a state 3.1e-4 apart (scaled), where the Intel machines stayed below 1e-5; such a model
    # gets the fp32 tolerance that `python -m ogm_export.parity` applies. The continuous models
    # keep the tight bound (below 5e-6 there).
    atol = TOLERANCE["fp32"] if features == "farneback" else ATOL
    assert report.ok(atol), report.scaled()


def test_skip_learner_exports_with_the_same_contract_and_parity(tmp_path, sample_grids):
    from ogm_export.export import export_checkpoint

    ckpt = write_checkpoint(tmp_path / "skip.pt", "diff2", "diff", learner_skip=True)
    d = export_checkpoint(ckpt, tmp_path / "skip")
    plain = ModelMetadata.from_dict(json.loads((d / MANIFEST).read_text())["metadata"])
    assert [g.file for g in plain.graphs] == ["diff_learner.onnx", "classifier.onnx"]
    assert plain.graph("diff_learner").state_names == tuple(
        f"{p}_{k}" for k in range(4) for p in ("h", "c"))
    report = parity(d, sample_grids)
    assert report.steps == 19 and report.ok(ATOL), report.scaled()


def test_any_batch_size_runs_and_rows_are_independent(tmp_path_factory):
    model = ExportedModel.load(tiny_export(tmp_path_factory, "diff2", "diff"),
                               backend="onnxruntime")
    rng = np.random.default_rng(0)
    x = (rng.random((3, 64, 64)) > 0.8).astype(np.float32)
    f = rng.random((3, 2, 64, 64)).astype(np.float32)
    three = model.step(x, f, model.zero_state(3))
    one = model.step(x[1:2], f[1:2], model.zero_state(1))
    np.testing.assert_allclose(three.prob[1], one.prob[0], atol=1e-6)
    with pytest.raises(InvalidModelInput, match="features"):
        model.step(x, None, model.zero_state(3))
    with pytest.raises(InvalidModelInput, match="float32"):
        model.step(x.astype(np.float64), f, model.zero_state(3))


def test_runtime_refuses_tampered_or_inconsistent_exports(tmp_path_factory, tmp_path):
    src = tiny_export(tmp_path_factory, "ed", "none")
    d = tmp_path / "copy"
    shutil.copytree(src, d)
    manifest = json.loads((d / MANIFEST).read_text())
    manifest["metadata"]["tau_p"] = 5   # manifest now contradicts the graphs
    (d / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ExportFormatError, match="differs from the graphs"):
        ExportedModel.load(d, backend="onnxruntime")
    with open(d / "net.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(ExportFormatError, match="sha256"):
        ExportedModel.load(d, backend="onnxruntime")
    (d / MANIFEST).unlink()
    with pytest.raises(ExportFormatError, match="manifest"):
        ExportedModel.load(d, backend="onnxruntime")


def test_runtime_refuses_a_contradicting_configuration(tmp_path_factory):
    model = ExportedModel.load(tiny_export(tmp_path_factory, "ed", "none"), backend="onnxruntime")
    model.check_config(SPEC, PreprocessConfig())
    with pytest.raises(ConfigMismatch, match="height_min"):
        model.check_config(preprocess=PreprocessConfig(height_min=0.4))
    with pytest.raises(ConfigMismatch, match="grid spec"):
        model.check_config(spec=SPEC.centered(64, 64, 0.5))


def test_export_refuses_a_checkpoint_without_preprocessing(tmp_path, capsys):
    ckpt = write_checkpoint(tmp_path / "bare.pt", "ed", "none", metadata={})
    with pytest.raises(ExportError, match="preprocess"):
        from ogm_export.export import export_checkpoint
        export_checkpoint(ckpt, tmp_path / "out")
    assert export_main([str(ckpt), "--out", str(tmp_path / "out")]) == 2
    assert "--dataset" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_int8_variant_keeps_the_contract_and_stays_close(tmp_path_factory, kitti_root, sample_grids):
    from ogm_export.quantize import quantize_export
    from ogm_datasets.segments import build_dataset
    from ogm_infer.step_loop import rollout_exact

    src = tiny_export(tmp_path_factory, "diff2", "diff")
    data = tmp_path_factory.mktemp("calib")
    build_dataset([kitti_root / "2011_09_26" / "2011_09_26_drive_0013_sync"], data, SPEC,
                  PreprocessConfig(), source={"kind": "kitti_raw"}, progress=False)
    out = quantize_export(src, tmp_path_factory.mktemp("q") / "int8", data)
    q, f = ExportedModel.load(out, backend="onnxruntime"), ExportedModel.load(src,
                                                                              backend="onnxruntime")
    assert q.metadata.precision == "int8" and f.metadata.precision == "fp32"
    assert dataclasses.replace(q.metadata, precision="fp32") == f.metadata
    ops = {n.op_type for n in onnx.load(str(out / "diff_learner.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    x = sample_grids[:, :10]
    pq, pf = rollout_exact(q, x)[0].probs, rollout_exact(f, x)[0].probs
    err = np.abs(pq - pf)
    # Random weights of a tiny model: "close" means the same function, not a quality claim
    # (ogm-bench precision measures that on the shipped models). onnxruntime 1.32's
    # calibration gives a max of 0.13 over the 10 fed-back steps here.
    assert err.max() < 0.2 and err.mean() < 0.02, (err.max(), err.mean())
    assert err.max() > 0   # it really is another graph


def test_torch_backend_runs_the_same_step_behind_the_same_interface(tmp_path_factory, sample_grids):
    d = tiny_export(tmp_path_factory, "diff1", "diff")
    ort_m, torch_m = ExportedModel.load(d, backend="onnxruntime"), ExportedModel.load(d, backend="torch")
    x = sample_grids[:, 3]
    f = np.random.default_rng(1).random((2, 2, 64, 64)).astype(np.float32)
    a, b = ort_m.step(x, f, ort_m.zero_state(2)), torch_m.step(x, f, torch_m.zero_state(2))
    np.testing.assert_allclose(a.prob, b.prob, atol=1e-4)
    np.testing.assert_allclose(a.compensation, b.compensation, atol=1e-4)
    for k in a.state:
        np.testing.assert_allclose(a.state[k], b.state[k], atol=1e-4)


def test_sessions_are_configured_for_embedding(tmp_path_factory):
    from ogm_infer.backends import SessionConfig

    m = ExportedModel.load(tiny_export(tmp_path_factory, "ed", "none"),
                           session=SessionConfig(intra_op_threads=2, inter_op_threads=1), backend="onnxruntime")
    so = m.backend.sessions["net"].get_session_options()
    assert so.intra_op_num_threads == 2 and so.inter_op_num_threads == 1
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert so.graph_optimization_level.name == "ORT_ENABLE_ALL"


def test_advected_fed_back_features_export_and_match_the_torch_rollout(tmp_path, sample_grids):
    """A model trained with constant velocity's change as its prediction-phase features exports
    that rule (a key an older runtime must refuse) and the runtime follows it step for step;
    the same graphs read with the paper's rule forecast something else, so the key matters."""
    from tiny_export import with_metadata

    from ogm_export.export import export_checkpoint
    from ogm_infer.step_loop import rollout_exact

    ckpt = write_checkpoint(tmp_path / "adv.pt", "diff2", "diff", fed_back_features="advected")
    d = export_checkpoint(ckpt, tmp_path / "adv")
    md = ModelMetadata.from_dict(json.loads((d / MANIFEST).read_text())["metadata"])
    assert md.fed_back_features == "advected" and "fed_back_features" in md.requires
    props = {p.key: p.value for p in onnx.load(d / "classifier.onnx").metadata_props}
    assert props["ogm.fed_back_features"] == "advected"
    report = parity(d, sample_grids)
    assert report.steps == 19 and report.ok(ATOL), report.scaled()
    paper = with_metadata(d, tmp_path / "paper", dataclasses.replace(md, fed_back_features="input"))
    x = sample_grids[:, :md.tau_i]
    moved = rollout_exact(ExportedModel.load(d, backend="onnxruntime"), x)[0].probs
    plain = rollout_exact(ExportedModel.load(paper, backend="onnxruntime"), x)[0].probs
    np.testing.assert_array_equal(moved[:, 0], plain[:, 0])   # the last observed step's output
    assert float(np.abs(moved[:, 1:] - plain[:, 1:]).max()) > 1e-3


def test_an_export_before_format_1_4_reads_the_papers_fed_back_features(tmp_path_factory):
    md = ExportedModel.load(tiny_export(tmp_path_factory, "diff2", "diff"),
                            backend="onnxruntime").metadata
    props = {k: v for k, v in md.to_props("classifier").items() if k != "ogm.fed_back_features"}
    props["ogm.format_version"] = "1.3"
    props["ogm.requires"] = "precision,calibration,formulation"
    learner = {**props, "ogm.graph": "diff_learner", **{
        k: v for k, v in md.to_props("diff_learner").items()
        if k in ("ogm.inputs", "ogm.outputs", "ogm.state_names", "ogm.state_shapes")}}
    old = ModelMetadata.from_props({"diff_learner": learner, "classifier": props}, "old")
    assert old.fed_back_features == "input"
    with pytest.raises(ExportFormatError, match="fed_back_features"):
        dataclasses.replace(md, fed_back_features="oracle")
    with pytest.raises(ExportFormatError, match="two-channel"):
        dataclasses.replace(md, features="farneback", fed_back_features="advected")


def test_a_compensation_prior_exports_and_matches_the_torch_rollout(tmp_path, tmp_path_factory,
                                                                    sample_grids):
    from tiny_export import with_metadata

    from ogm_export.export import export_checkpoint
    from ogm_infer.step_loop import rollout_exact

    ckpt = write_checkpoint(tmp_path / "cv.pt", "diff2", "diff", compensation_prior="constant_velocity")
    d = export_checkpoint(ckpt, tmp_path / "cv")
    md = ModelMetadata.from_dict(json.loads((d / MANIFEST).read_text())["metadata"])
    assert md.compensation_prior == "constant_velocity" and "compensation_prior" in md.requires
    report = parity(d, sample_grids)
    assert report.steps == 19 and report.ok(ATOL), report.scaled()
    paper = with_metadata(d, tmp_path / "paper", dataclasses.replace(md, compensation_prior="none"))
    x = sample_grids[:, :md.tau_i]
    with_prior = rollout_exact(ExportedModel.load(d, backend="onnxruntime"), x)[0]
    plain = rollout_exact(ExportedModel.load(paper, backend="onnxruntime"), x)[0]
    assert float(np.abs(with_prior.probs - plain.probs).max()) > 1e-3
    assert float(np.abs(with_prior.compensation - plain.compensation).max()) > 0.1
    with pytest.raises(ExportFormatError, match="Diff"):
        dataclasses.replace(ExportedModel.load(tiny_export(tmp_path_factory, "ed", "none"),
                                               backend="onnxruntime").metadata,
                            compensation_prior="constant_velocity")


def test_a_lower_reanchor_threshold_is_recorded_with_the_trained_one(tmp_path):
    """ogm-export --reanchor-deg: the runtime's rolling frame re-anchors at the new threshold,
    the provenance keeps the trained formulation, and a threshold above the trained one (or a
    model that was not trained rolling) is refused."""
    rolling = write_checkpoint(tmp_path / "rolling.pt", "diff2", "diff", formulation="rolling")
    assert export_main([str(rolling), "--out", str(tmp_path / "r1"), "--reanchor-deg", "1",
                        "--no-checkpoint"]) == 0
    manifest = json.loads((tmp_path / "r1" / MANIFEST).read_text())
    assert manifest["metadata"]["formulation"]["rolling"]["reanchor_deg"] == 1.0
    assert manifest["provenance"]["formulation_trained"]["rolling"]["reanchor_deg"] == 6.0
    model = ExportedModel.load(tmp_path / "r1", backend="onnxruntime")
    assert model.metadata.formulation.rolling.reanchor_deg == 1.0
    assert model.metadata.formulation.rolling.stride_cells == 4   # the rest stays the trained

    assert export_main([str(rolling), "--out", str(tmp_path / "r9"), "--reanchor-deg", "9",
                        "--no-checkpoint"]) == 2
    segment = write_checkpoint(tmp_path / "segment.pt", "diff2", "diff")
    assert export_main([str(segment), "--out", str(tmp_path / "s1"), "--reanchor-deg", "1",
                        "--no-checkpoint"]) == 2
    assert not (tmp_path / "r9").exists() and not (tmp_path / "s1").exists()


def test_a_shorter_lived_frame_is_recorded_with_the_trained_one(tmp_path, capsys):
    """ogm-export --max-age / --reanchor-lag: the frame re-anchors after fewer scans and answers
    sooner after its trigger; values above the trained ones, or an age bound the lag does not
    leave room in, are refused naming what is wrong."""
    rolling = write_checkpoint(tmp_path / "rolling.pt", "diff2", "diff", formulation="rolling")
    assert export_main([str(rolling), "--out", str(tmp_path / "a"), "--max-age", "5",
                        "--reanchor-lag", "1", "--no-checkpoint"]) == 0
    manifest = json.loads((tmp_path / "a" / MANIFEST).read_text())
    assert manifest["metadata"]["formulation"]["rolling"]["max_age"] == 5
    assert manifest["metadata"]["formulation"]["rolling"]["reanchor_lag"] == 1
    trained = manifest["provenance"]["formulation_trained"]["rolling"]
    assert trained["reanchor_lag"] == 2 and "max_age" not in trained
    rule = ExportedModel.load(tmp_path / "a", backend="onnxruntime").metadata.formulation.rolling
    assert (rule.max_age, rule.reanchor_lag, rule.reanchor_deg) == (5, 1, 6.0)
    capsys.readouterr()
    assert export_main([str(rolling), "--out", str(tmp_path / "b"), "--reanchor-lag", "3",
                        "--no-checkpoint"]) == 2
    assert "above the trained 2" in capsys.readouterr().err
    assert export_main([str(rolling), "--out", str(tmp_path / "c"), "--max-age", "2",
                        "--no-checkpoint"]) == 2
    assert "max_age must exceed reanchor_lag" in capsys.readouterr().err
    aged = write_checkpoint(tmp_path / "aged.pt", "diff2", "diff", metadata={
        "grid_spec": SPEC.to_dict(), "preprocess": PreprocessConfig().to_dict(),
        "farneback": FarnebackParams().to_dict(), "dt": 0.1,
        "formulation": Formulation.make_rolling(stride_cells=4, reanchor_deg=6.0, reanchor_lag=2,
                                                max_age=6).to_dict()})
    assert export_main([str(aged), "--out", str(tmp_path / "d"), "--max-age", "8",
                        "--no-checkpoint"]) == 2
    assert "max_age 8 is above the trained 6" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in "bcd")
