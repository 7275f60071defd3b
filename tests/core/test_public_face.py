"""The runtime's public face: ``ogm_infer.__all__`` names what callers use, each name resolves,
and nothing outside the package imports an underscore name of one of its modules."""

from __future__ import annotations

import ast
from pathlib import Path

import ogm_infer
import ogm_infer.stream
from ogm_infer.formulation import MODES
from ogm_infer.stream.predictor import MODE_CLASSES

REPO = Path(__file__).resolve().parents[2]


def test_every_public_name_resolves_once():
    for package in (ogm_infer, ogm_infer.stream):
        names = package.__all__
        assert len(names) == len(set(names)), package.__name__
        missing = [n for n in names if not hasattr(package, n)]
        assert not missing, (package.__name__, missing)
    # What a caller of a stream needs is on the top-level face.
    for name in ("StreamingPredictor", "StreamConfig", "Forecast", "PushResult", "MODES",
                 "OUTPUT_FRAMES", "StreamError", "PoseJump", "ExportedModel", "SessionConfig",
                 "GridSpec", "Pose2D", "SensorSetup", "PreprocessConfig", "shipped_models",
                 "resolve_export_dir"):
        assert name in ogm_infer.__all__, name
    assert set(ogm_infer.stream.__all__) - {"StreamState"} <= set(ogm_infer.__all__)


def test_every_mode_has_its_class():
    assert tuple(MODE_CLASSES) == MODES == ogm_infer.MODES
    assert all(cls.name == name for name, cls in MODE_CLASSES.items())


def _underscore_imports(path: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("ogm_infer"):
            found += [f"{node.module}.{a.name}" for a in node.names
                      if a.name.startswith("_") and not a.name.startswith("__")]
        elif isinstance(node, ast.Attribute) and node.attr.startswith("_") \
                and not node.attr.startswith("__"):
            chain, value = [node.attr], node.value
            while isinstance(value, ast.Attribute):
                chain.append(value.attr)
                value = value.value
            if isinstance(value, ast.Name) and value.id == "ogm_infer":
                found.append(".".join(["ogm_infer", *reversed(chain)]))
    return found


def test_nothing_outside_the_package_imports_its_underscore_names():
    bad = {}
    for path in REPO.rglob("*.py"):
        rel = path.relative_to(REPO)
        if rel.parts[0] in ("ogm_infer", "build") or any(p.startswith(".") or p.endswith("egg-info")
                                                         for p in rel.parts):
            continue
        hits = _underscore_imports(path)
        if hits:
            bad[str(rel)] = hits
    assert not bad, bad
