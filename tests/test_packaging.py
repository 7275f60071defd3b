"""The install maps generic folder names to prefixed import names and lists every package; the
tooling packages have a public face; the Docker image's own distribution is the root's runtime
and service and nothing else."""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys
import textwrap
import tomllib

from conftest import REPO

PREFIX = {"ogm_infer": "ogm_infer", "datasets": "ogm_datasets", "evaluation": "ogm_evaluation",
          "models": "ogm_models", "export": "ogm_export", "service": "ogm_service",
          "bench": "ogm_bench"}


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def test_every_package_folder_is_listed():
    listed = set(_pyproject()["tool"]["setuptools"]["packages"])
    found = set()
    for folder, name in PREFIX.items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder)
            found.add(".".join([name, *rel.parts]))
    assert found == listed, f"pyproject packages out of date: missing {found - listed}, stale {listed - found}"


def test_no_generic_top_level_names():
    setuptools = _pyproject()["tool"]["setuptools"]
    assert all(name.startswith("ogm_") for name in setuptools["package-dir"])
    assert all(pkg.split(".")[0].startswith("ogm_") for pkg in setuptools["packages"])


# --- public faces ----------------------------------------------------------------------------

FACES = {"ogm_datasets": "datasets", "ogm_datasets.sim": "datasets/sim",
         "ogm_evaluation": "evaluation", "ogm_models": "models", "ogm_export": "export",
         "ogm_bench": "bench"}


def test_each_tooling_package_names_its_modules_and_importing_it_loads_none():
    """``__all__`` lists the package's modules (the docstring says what callers use in each);
    importing the package loads none of them, so ``import ogm_models`` does not import torch."""
    script = textwrap.dedent('''
        import importlib, json, sys
        before = set(sys.modules)
        out = {}
        for name in sys.argv[1:]:
            out[name] = list(importlib.import_module(name).__all__)
        loaded = sorted(m for m in set(sys.modules) - before
                        if m.split(".")[0] in ("torch", "onnx", "onnxruntime", "cv2")
                        or (m.startswith("ogm_") and m not in out))
        print(json.dumps({"all": out, "loaded": loaded}))
    ''')
    proc = subprocess.run([sys.executable, "-c", script, *FACES], capture_output=True, text=True,
                          timeout=120, check=True)
    doc = json.loads(proc.stdout)
    assert doc["loaded"] == []
    for name, folder in FACES.items():
        modules = {m.name for m in pkgutil.iter_modules([str(REPO / folder)])}
        assert sorted(doc["all"][name]) == sorted(modules), name


# --- the image's distribution ----------------------------------------------------------------

IMAGE_PYPROJECT = REPO / "deploy" / "docker" / "pyproject.toml"
IMAGE_PACKAGES = {"ogm_infer": "ogm_infer", "ogm_service": "service"}


def _in_image(target: str) -> bool:
    return target.split(":")[0].split(".")[0] in IMAGE_PACKAGES


def test_the_image_distribution_is_the_roots_runtime_and_service():
    root, image = _pyproject(), tomllib.loads(IMAGE_PYPROJECT.read_text())
    assert image["build-system"] == root["build-system"]
    rp, ip = root["project"], image["project"]
    assert ip["version"] == rp["version"] and ip["requires-python"] == rp["requires-python"]
    # OpenVINO ships beside onnxruntime: the default backend "auto" takes its bf16 where the
    # CPU has it.
    extras = rp["optional-dependencies"]
    assert ip["dependencies"] == rp["dependencies"] + extras["serve"] + extras["openvino"]
    assert "optional-dependencies" not in ip
    # Every entry point of the root whose target the image holds, and no other.
    assert ip["scripts"] == {k: v for k, v in rp["scripts"].items() if _in_image(v)}
    assert ip["entry-points"] == {group: {k: v for k, v in eps.items() if _in_image(v)}
                                  for group, eps in rp["entry-points"].items()
                                  if any(_in_image(v) for v in eps.values())}
    st, root_st = image["tool"]["setuptools"], root["tool"]["setuptools"]
    assert st["package-dir"] == IMAGE_PACKAGES
    assert all(root_st["package-dir"][name] == folder for name, folder in IMAGE_PACKAGES.items())
    assert sorted(st["packages"]) == sorted(p for p in root_st["packages"]
                                            if p.split(".")[0] in IMAGE_PACKAGES)
    assert st["package-data"] == {k: v for k, v in root_st["package-data"].items()
                                  if k in IMAGE_PACKAGES}


def test_the_image_build_takes_only_the_runtime_the_service_and_their_pyproject():
    copied = set()
    for line in (REPO / "Dockerfile").read_text().splitlines():
        words = line.split()
        if words[:1] == ["COPY"] and not any(w.startswith("--from") for w in words):
            copied |= set(words[1:-1])
    assert copied == {"deploy/docker/pyproject.toml", *IMAGE_PACKAGES.values()}
    included = {line[1:].rstrip("/") for line in (REPO / ".dockerignore").read_text().splitlines()
                if line.startswith("!")}
    assert included == copied
