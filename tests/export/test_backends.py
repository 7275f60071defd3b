"""Every installed backend against the PyTorch rollout, at every precision it runs on this CPU;
the refusal of a precision it cannot run; the ``auto`` choice from CPU features."""

from __future__ import annotations

from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest
from tiny_export import SPEC, tiny_export

from ogm_export.parity import TOLERANCE, parity
from ogm_infer.backends import (BUILTIN, ENTRY_POINT_GROUP, SessionConfig, choose_backend,
                                resolve_backend)
from ogm_infer.cpu_features import CpuFeatures
from ogm_datasets.kitti import KittiDrive
from ogm_datasets.segments import DriveGrids, build_segment
from ogm_infer.errors import BackendUnavailable, ConfigError
from ogm_infer.exported_model import ExportedModel
from ogm_infer import StreamingPredictor
from ogm_infer.scan_to_grid import PreprocessConfig


def _installed() -> list[str]:
    """Runtime backends whose libraries import here (torch is the parity reference itself)."""
    names = [BUILTIN]
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == "torch":
            continue
        try:
            ep.load()
        except ImportError:
            continue
        names.append(ep.name)
    return names


BACKENDS = _installed()
CPU = CpuFeatures.detect()


def runs_natively(backend: str, precision: str) -> bool:
    """What each backend promises: fp32 everywhere, bf16 on OpenVINO where the CPU has it."""
    return precision == "fp32" or (backend == "openvino" and CPU.native_bf16)


@pytest.fixture(scope="module")
def sample_grids(kitti_root):
    drive = KittiDrive.open(kitti_root, "2011_09_26", "0013")
    grids = DriveGrids(drive, SPEC, PreprocessConfig())
    return np.stack([build_segment(grids, s)["ogm"] for s in (0, 40)]).astype(np.float32)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kind,features", [("diff2", "diff"), ("ed_di", "farneback")])
def test_every_backend_matches_pytorch_at_its_precision(tmp_path_factory, sample_grids, backend,
                                                        precision, kind, features):
    d = tiny_export(tmp_path_factory, kind, features)
    if not runs_natively(backend, precision):
        with pytest.raises(BackendUnavailable, match="bf16"):
            ExportedModel.load(d, backend=backend, session=SessionConfig(precision=precision))
        return
    report = parity(d, sample_grids, backend=backend, precision=precision)
    assert (report.backend, report.precision, report.steps) == (backend, precision, 19)
    assert report.worst <= TOLERANCE[precision], report.scaled()


def test_openvino_batches_streams_and_threads_like_onnxruntime(tmp_path_factory, kitti_root):
    if "openvino" not in BACKENDS:
        pytest.skip("openvino is not installed (extra .[openvino])")
    d = tiny_export(tmp_path_factory, "diff2", "diff")
    ov = ExportedModel.load(d, backend="openvino", session=SessionConfig(precision="fp32"))
    rng = np.random.default_rng(0)
    x = (rng.random((3, *SPEC.shape)) > 0.8).astype(np.float32)
    f = rng.standard_normal((3, 2, *SPEC.shape)).astype(np.float32)
    three = ov.step(x, f, ov.zero_state(3))   # compiled for batch 3 on first use
    one = ov.step(x[1:2], f[1:2], ov.zero_state(1))
    np.testing.assert_allclose(three.prob[1], one.prob[0], atol=1e-6)
    # A stream on OpenVINO forecasts what one on onnxruntime does, from real scans.
    drive = KittiDrive.open(kitti_root, "2011_09_26", "0013")
    poses = drive.poses()
    preds = {b: StreamingPredictor.from_export_dir(str(d), backend=b) for b in ("openvino", BUILTIN)}
    for i in range(10):
        res = {b: p.push(drive.scan(i), poses[i], drive.timestamps[i]) for b, p in preds.items()}
    assert preds["openvino"].model.backend.precision == "fp32"
    np.testing.assert_allclose(res["openvino"].forecast.probs, res[BUILTIN].forecast.probs,
                               atol=TOLERANCE["fp32"])


AMX = CpuFeatures("Sapphire Rapids", ("amx_bf16", "amx_int8", "amx_tile", "avx512_bf16",
                                      "avx512_vnni", "avx512f", "avx2"))
AVX512 = CpuFeatures("Skylake-SP", ("avx512f", "avx2"))
AVX2 = CpuFeatures("in-vehicle", ("avx2",))


def test_auto_picks_bf16_openvino_only_where_the_cpu_has_bf16():
    both = {BUILTIN, "openvino"}
    assert choose_backend(None, AMX, both) == ("openvino", "bf16")
    assert choose_backend("auto", AMX, both) == ("openvino", "bf16")
    assert choose_backend("fp32", AMX, both) == (BUILTIN, "fp32")
    assert choose_backend(None, AMX, {BUILTIN}) == (BUILTIN, "fp32")   # the fallback
    for cpu in (AVX512, AVX2, CpuFeatures()):
        assert choose_backend(None, cpu, both) == (BUILTIN, "fp32")
        with pytest.raises(BackendUnavailable, match="no bf16"):
            choose_backend("bf16", cpu, both)
    with pytest.raises(BackendUnavailable, match="not installed"):
        choose_backend("bf16", AMX, {BUILTIN})


# /proc/cpuinfo of a 2-core AMD EPYC (Zen 5) virtual machine, as read there.
ZEN5 = CpuFeatures.detect(Path(__file__).parents[1] / "fixtures" / "cpuinfo" / "amd_epyc_zen5.txt")


def test_a_zen5_epyc_runs_openvino_bf16_when_openvino_is_installed():
    assert ZEN5.model == "AMD EPYC"
    assert ZEN5.flags == ("avx512_bf16", "avx512_vnni", "avx_vnni", "avx512f", "avx2")
    assert ZEN5.native_bf16
    assert choose_backend(None, ZEN5, {BUILTIN, "openvino"}) == ("openvino", "bf16")
    assert choose_backend(None, ZEN5, {BUILTIN}) == (BUILTIN, "fp32")
    choice = resolve_backend("auto", None, ZEN5, {BUILTIN, "openvino"})
    assert (choice.backend, choice.precision, choice.cpu) == ("openvino", "bf16", ZEN5)
    assert "avx512_bf16" in choice.reason and "openvino installed" in choice.reason
    assert "not installed" in resolve_backend("auto", None, ZEN5, {BUILTIN}).reason


def test_the_choice_says_why_and_a_named_backend_is_taken_as_named():
    both = {BUILTIN, "openvino"}
    assert "no bf16 in hardware" in resolve_backend("auto", None, AVX2, both).reason
    assert resolve_backend("auto", "fp32", AMX, both).reason == "fp32 asked for"
    named = resolve_backend(BUILTIN, None, ZEN5, both)
    assert (named.requested, named.backend, named.precision) == (BUILTIN, BUILTIN, "fp32")
    assert named.reason == "named explicitly"
    assert "openvino bf16" in resolve_backend("auto", None, AMX, both).summary()


def test_auto_is_the_default_and_onnxruntime_by_name_is_fp32(tmp_path_factory):
    d = tiny_export(tmp_path_factory, "ed", "none")
    m = ExportedModel.load(d, session=SessionConfig(warmup=False))
    assert m.backend_choice.requested == "auto"
    assert (m.backend.name, m.backend.precision) == choose_backend(None, CPU, set(BACKENDS))
    assert m.backend_choice.cpu == CPU
    assert StreamingPredictor.from_export_dir(str(d)).model.backend_choice.requested == "auto"
    ort_m = ExportedModel.load(d, backend=BUILTIN, session=SessionConfig(warmup=False))
    assert (ort_m.backend.name, ort_m.backend.precision) == (BUILTIN, "fp32")
    assert ort_m.backend_choice.reason == "named explicitly"


def test_auto_loads_what_it_chose_for_this_cpu(tmp_path_factory):
    m = ExportedModel.load(tiny_export(tmp_path_factory, "ed", "none"), backend="auto",
                           session=SessionConfig(warmup=False))
    assert (m.backend.name, m.backend.precision) == choose_backend(None, CPU, set(BACKENDS))


def test_cpu_features_are_read_from_cpuinfo():
    text = ("processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\n"
            "flags\t\t: fpu sse avx2 avx512f avx512_vnni avx512_bf16 amx_bf16 amx_tile\n\n"
            "processor\t: 1\nmodel name\t: other\nflags\t\t: fpu\n")
    cpu = CpuFeatures.parse(text)
    assert cpu.model == "Intel(R) Xeon(R) Platinum 8480+"
    assert cpu.flags == ("amx_bf16", "amx_tile", "avx512_bf16", "avx512_vnni", "avx512f", "avx2")
    assert cpu.native_bf16 and not AVX512.native_bf16
    assert "amx_bf16" in cpu.describe()


def test_unknown_precision_or_backend_is_a_config_error(tmp_path_factory):
    with pytest.raises(ConfigError, match="precision"):
        SessionConfig(precision="fp16")
    with pytest.raises(ConfigError, match="unknown backend"):
        ExportedModel.load(tiny_export(tmp_path_factory, "ed", "none"), backend="tensorrt")
