"""The record a simulated drive carries beside its KITTI-layout files (``synth.json``): which
simulator version, seed and configuration made it.

:func:`~ogm_datasets.sim.drive.simulate_drive` writes it; ``ogm-prepare``'s dataset source
records, the ``synth`` command's resume check and ``ogm-predict``'s demo-drive cache read it
through this module, so that what "the same drive" means is written down once.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ogm_infer.errors import InputError

SYNTH_RECORD = "synth.json"
# The simulator's name in every synth.json and so in every dataset source record: an identifier
# that drives and datasets already written carry, kept as it is; it is not an import path.
GENERATOR = "ogm_infer.data.sim"
# What a dataset's source record copies from its drives' records; drives that differ in any of
# these are not one dataset.
SOURCE_KEYS = ("generator", "simulator_version", "seed", "config")


class SynthRecordError(InputError):
    """A drive's ``synth.json`` that is not a valid record."""


def write_synth_record(drive_dir: Path, version: int, seed: int, drive: int,
                       config: dict[str, Any], sensor: dict[str, Any] | None = None,
                       motion: str | None = None) -> None:
    """``sensor``: the mount the drive drew (:mod:`.mount`), for a drive of a sensor mix;
    ``motion``: the profile it drew, for a drive of a motion mix (``SimConfig.motions``)."""
    record = {"generator": GENERATOR, "simulator_version": version, "seed": int(seed),
              "drive": int(drive), "config": config}
    if sensor is not None:
        record["sensor"] = sensor
    if motion is not None:
        record["motion"] = motion
    (Path(drive_dir) / SYNTH_RECORD).write_text(json.dumps(record, indent=1))


def read_synth_record(drive_dir: Path) -> dict[str, Any] | None:
    """The drive's record, or None for a drive without one (recorded, not simulated)."""
    path = Path(drive_dir) / SYNTH_RECORD
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except json.JSONDecodeError as e:
        raise SynthRecordError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(record, dict):
        raise SynthRecordError(f"{path}: not a record (a JSON object)")
    return record


def made_with(drive_dir: Path, version: int, seed: int, config: dict[str, Any]) -> bool:
    """The drive's files are there, made by simulator ``version`` with ``seed`` and ``config``
    (a missing or unreadable record is not: the drive is simulated again)."""
    try:
        r = read_synth_record(drive_dir)
    except SynthRecordError:
        return False
    return (r is not None and r.get("simulator_version") == version and r.get("seed") == seed
            and r.get("config") == config)


def synthetic_source(root: Path | str, record: dict[str, Any]) -> dict[str, Any]:
    """A dataset's ``source`` record for drives under ``root`` that share ``record``."""
    return {"kind": "synthetic", "root": str(root), **{k: record.get(k) for k in SOURCE_KEYS}}
