"""The install maps generic folder names to prefixed import names, and lists every package."""

from __future__ import annotations

import tomllib

from conftest import REPO

PREFIX = {"ogm_infer": "ogm_infer", "datasets": "ogm_datasets", "evaluation": "ogm_evaluation",
          "models": "ogm_models", "export": "ogm_export", "service": "ogm_service"}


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
