"""The export format's version and key rule: what an older or newer runtime does with an export."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest
from tiny_export import tiny_export

from ogm_infer.backends import registered_backends
from ogm_infer.errors import ConfigError, FormatError
from ogm_infer.export_format import (FORMAT_VERSION, MANIFEST, MUST_UNDERSTAND, PREFIX,
                                     ExportFormatError, ModelMetadata, sha256_file)
from ogm_infer.exported_model import ExportedModel
from ogm_infer.formulation import Formulation


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff")


def _props(md: ModelMetadata) -> dict[str, dict[str, str]]:
    return {g.name: md.to_props(g.name) for g in md.graphs}


def _rewrite(src, dst, md: ModelMetadata, extra_props: dict[str, str] | None = None,
             extra_manifest: dict | None = None):
    """A copy of an export whose graphs and manifest carry ``md`` (plus extra keys)."""
    from ogm_export.export import set_metadata   # the exporter's own writer

    shutil.copytree(src, dst)
    for g in md.graphs:
        set_metadata(dst / g.file, md, g.name)
        if extra_props:
            import onnx
            proto = onnx.load(str(dst / g.file))
            for k, v in extra_props.items():
                proto.metadata_props.add(key=k, value=v)
            onnx.save(proto, str(dst / g.file))
    manifest = json.loads((dst / MANIFEST).read_text())
    manifest["metadata"] = {**md.to_dict(), **(extra_manifest or {})}
    manifest["files"] = {f: sha256_file(dst / f) for f in manifest["files"]}
    (dst / MANIFEST).write_text(json.dumps(manifest))
    return dst


def test_a_new_export_says_its_version_and_what_it_requires(export_dir):
    md = ExportedModel.load(export_dir, backend="onnxruntime").metadata
    assert md.format_version == FORMAT_VERSION and md.requires == MUST_UNDERSTAND
    assert ModelMetadata.from_props(_props(md), "x") == md
    assert ModelMetadata.from_dict(json.loads(json.dumps(md.to_dict()))) == md


def test_a_newer_major_version_is_refused_naming_both_versions(export_dir, tmp_path):
    md = dataclasses.replace(ExportedModel.load(export_dir, backend="onnxruntime").metadata, format_version="2.0")
    d = _rewrite(export_dir, tmp_path / "v2", md)
    with pytest.raises(ExportFormatError, match=r"export format 2\.0 needs a newer ogm-infer; "
                                                r"this runtime reads format 1\.x"):
        ExportedModel.load(d, backend="onnxruntime")


def test_a_required_key_this_runtime_does_not_know_is_refused_by_name(export_dir, tmp_path):
    md = ExportedModel.load(export_dir, backend="onnxruntime").metadata
    md = dataclasses.replace(md, format_version="1.7", requires=md.requires + ("state_codec",))
    d = _rewrite(export_dir, tmp_path / "req", md, {PREFIX + "state_codec": "fp16"},
                 {"state_codec": "fp16"})
    with pytest.raises(ExportFormatError, match=r"requires \['ogm.state_codec'\].*upgrade"):
        ExportedModel.load(d, backend="onnxruntime")


def test_an_informational_key_of_a_newer_minor_version_is_ignored_and_reported(export_dir, tmp_path):
    md = dataclasses.replace(ExportedModel.load(export_dir, backend="onnxruntime").metadata, format_version="1.9")
    d = _rewrite(export_dir, tmp_path / "info", md, {PREFIX + "trained_on": "sim v3"},
                 {"trained_on": "sim v3"})
    loaded = ExportedModel.load(d, backend="onnxruntime").metadata
    assert loaded.ignored_keys == ("trained_on",) and loaded == md


def test_a_version_1_0_export_reads_with_the_defaults_of_later_keys(export_dir):
    md = ExportedModel.load(export_dir, backend="onnxruntime").metadata
    props = {g: {k: v for k, v in p.items()
                 if k not in (PREFIX + "requires", PREFIX + "precision", PREFIX + "calibration",
                              PREFIX + "formulation")}
             for g, p in _props(md).items()}
    for p in props.values():
        p[PREFIX + "format_version"] = "1"
    old = ModelMetadata.from_props(props, "old")
    assert old.requires == () and old.precision == "fp32" and old.calibration is None
    assert old.formulation == Formulation() and old.formulation.default_mode == "exact"
    with pytest.raises(ExportFormatError, match="not MAJOR"):
        ModelMetadata.from_props({g: {**p, PREFIX + "format_version": "one"}
                                  for g, p in props.items()}, "bad")
    assert issubclass(ExportFormatError, FormatError)


def test_backends_are_found_by_name(export_dir):
    names = registered_backends()
    assert {"onnxruntime", "torch"} <= set(names)
    assert names["torch"] == "ogm_export.torch_backend:TorchBackend"
    with pytest.raises(ConfigError, match=r"unknown backend 'tpu'; installed: \[.*'onnxruntime'"):
        ExportedModel.load(export_dir, backend="tpu")
