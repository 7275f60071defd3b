"""Shared fixtures. The real KITTI sample is located here and nowhere else."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
KITTI_DATE = "2011_09_26"
KITTI_DRIVE = "0013"


def _kitti_root() -> Path:
    env = os.environ.get("OGM_KITTI_ROOT")
    return Path(env) if env else REPO.parent / "shared" / "data" / "kitti_raw"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Every test that uses the real sample (the ``kitti_root`` fixture, directly or through
    another fixture) carries the ``kitti`` marker, so ``pytest -m "not kitti"`` runs the rest."""
    for item in items:
        if "kitti_root" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.kitti)


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """Root of the real KITTI raw sample (``<root>/2011_09_26/2011_09_26_drive_0013_sync``).

    Without it the tests that need it skip, saying where it was looked for; ``.ci/run`` refuses
    to run without it, so CI runs them all."""
    root = _kitti_root()
    drive = root / KITTI_DATE / f"{KITTI_DATE}_drive_{KITTI_DRIVE}_sync"
    if not drive.is_dir():
        pytest.skip(f"the real KITTI sample is not at {drive} (set OGM_KITTI_ROOT to its "
                    f"kitti_raw folder)")
    return root


@pytest.fixture
def one_torch_thread():
    """One torch thread: on shared 2-core machines, OpenMP threads competing with other
    processes slow small ops down many times over. Imported here lazily, since the runtime's
    tests must run without torch."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
