"""The metadata an export carries, assembled from a checkpoint (and its dataset's manifest).

The preprocessing must be the one the model was trained with: it comes from the checkpoint's
metadata (training copies the dataset manifest's ``grid_spec``, ``preprocess`` and ``farneback``
into it) or, for a checkpoint written without them, from the dataset manifest named on the
command line. An export without a recorded preprocessing is refused rather than guessed.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import ogm_infer
from ogm_infer.calibration import Calibration, CalibrationError
from ogm_infer.errors import InputError
from ogm_infer.features import FarnebackParams
from ogm_infer.formulation import Formulation
from ogm_infer.geometry import GridSpec
from ogm_infer.export_format import ExportFormatError, ModelMetadata
from ogm_infer.scan_to_grid import PreprocessConfig, SensorLimits, SensorSetup
from ogm_models.checkpoint import Checkpoint

from .wrappers import graph_specs

# KITTI's Velodyne turns at 10 Hz; used only when neither the checkpoint nor the dataset say.
DEFAULT_DT = 0.1
REQUIRED = ("grid_spec", "preprocess", "farneback")
# A dataset manifest's source kind for simulated drives (ogm_datasets.sim.record.synthetic_source;
# the export side reads manifests as JSON and does not import the data tooling).
SIMULATED_SOURCE = "synthetic"


class ExportError(InputError):
    """A checkpoint that cannot be exported as it is (the message names the file and the gap)."""


def _dataset_manifest(path: Path) -> dict[str, Any]:
    f = path / "manifest.json" if path.is_dir() else path
    try:
        return json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ExportError(f"{f}: cannot read the dataset manifest: {e}") from None


def manifest_setups(path: Path) -> tuple[list[SensorSetup], bool]:
    """The sensor setups a dataset's drives were built with (its manifest's ``sensor_setups``,
    else the one of its preprocessing) and whether its drives are simulated."""
    ds = _dataset_manifest(path)
    try:
        if ds.get("sensor_setups"):
            setups = [SensorSetup.from_dict(v) for _, v in sorted(ds["sensor_setups"].items())]
        else:
            setups = [PreprocessConfig.from_dict(ds["preprocess"]).sensor_setup()]
    except (KeyError, TypeError, ValueError) as e:
        raise ExportError(f"{path}: the dataset manifest's sensor setups cannot be read: "
                          f"{e}") from None
    source = ds.get("source")
    return setups, isinstance(source, dict) and source.get("kind") == SIMULATED_SOURCE


def limits_spanning(own: SensorSetup, datasets: Sequence[Path]) -> SensorLimits:
    """The limits spanning the model's own setup and every setup the ``datasets`` mix; what only
    simulated datasets widen is marked ``simulated_only``."""
    recorded, simulated = [own], []
    for path in datasets:
        setups, is_simulated = manifest_setups(path)
        (simulated if is_simulated else recorded).extend(setups)
    return SensorLimits.spanning(recorded, simulated)


def build_metadata(ckpt: Checkpoint, source: str, dataset: Path | None = None,
                   dt: float | None = None, sensor_limits: SensorLimits | None = None,
                   limits_from: Sequence[Path] = ()) -> tuple[ModelMetadata, dict[str, Any]]:
    """The model's :class:`ModelMetadata` and a provenance record for the manifest.
    ``sensor_limits`` are the other sensor setups the exporting person vouches for; they must
    contain the model's own setup. ``limits_from`` (dataset folders or manifests, instead of
    ``sensor_limits``): the limits spanning the setups those datasets mix
    (:func:`limits_spanning`)."""
    meta = dict(ckpt.metadata)
    origin = {k: "checkpoint" for k in REQUIRED if k in meta}
    if dataset is not None:
        ds = _dataset_manifest(dataset)
        for k in REQUIRED + ("dt",):
            if k in ds:
                if k in meta and meta[k] != ds[k]:
                    raise ExportError(f"{source}: checkpoint and dataset {dataset} disagree on {k}: "
                                      f"{meta[k]} vs {ds[k]}")
                meta[k] = ds[k]
                origin.setdefault(k, f"dataset {dataset}")
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise ExportError(f"{source}: the checkpoint records no {missing}; pass --dataset with the "
                          f"manifest of the data it was trained on")
    cfg = ckpt.config
    try:
        spec = GridSpec.from_dict(meta["grid_spec"])
        preprocess = PreprocessConfig.from_dict(meta["preprocess"])
        farneback = FarnebackParams.from_dict(meta["farneback"])
    except (KeyError, TypeError, ValueError) as e:
        raise ExportError(f"{source}: bad preprocessing metadata: {e}") from None
    if spec.shape != (cfg.grid_rows, cfg.grid_cols):
        raise ExportError(f"{source}: grid spec {spec.shape} differs from the model's "
                          f"{cfg.grid_rows}x{cfg.grid_cols}")
    try:  # ogm-calibrate's per-step Platt scaling, fitted on validation drives
        calibration = Calibration.from_dict(meta["calibration"]) if "calibration" in meta else None
    except CalibrationError as e:
        raise ExportError(f"{source}: bad calibration metadata: {e}") from None
    try:  # how training carried the state (ogm-train --formulation); older checkpoints: segment
        formulation = Formulation.from_dict(meta.get("formulation", {}))
    except ValueError as e:
        raise ExportError(f"{source}: bad formulation metadata: {e}") from None
    if dt is None:
        dt = float(meta.get("dt", DEFAULT_DT))
        origin["dt"] = "metadata" if "dt" in meta else f"default {DEFAULT_DT} s (KITTI 10 Hz)"
    else:
        origin["dt"] = "command line"
    if limits_from:
        if sensor_limits is not None:
            raise ExportError(f"{source}: give the sensor limits or the datasets they span, "
                              "not both")
        sensor_limits = limits_spanning(preprocess.sensor_setup(), limits_from)
        origin["sensor_limits"] = (
            "spanning the model's own setup and the sensor_setups of "
            + ", ".join(map(str, limits_from))
            + (f"; validated only in simulation: {', '.join(sensor_limits.simulated_only)}"
               if sensor_limits.simulated_only else ""))
    elif sensor_limits is not None:
        if sensor_limits.outside(preprocess.sensor_setup()):
            raise ExportError(f"{source}: sensor limits {sensor_limits.to_dict()} do not contain "
                              f"the model's own setup {preprocess.sensor_setup().to_dict()}")
        origin["sensor_limits"] = "command line"
    try:  # ModelMetadata checks its own consistency (e.g. one calibration step per forecast step)
        md = ModelMetadata(
            model_kind=cfg.kind, features=cfg.features,
            feedback=cfg.feedback,
            tau_i=cfg.tau_i, tau_p=cfg.tau_p, dt=float(dt), grid_spec=spec,
            preprocess=preprocess, farneback=farneback,
            model_config=cfg.to_dict(), graphs=graph_specs(ckpt.model),
            package_version=ogm_infer.__version__, calibration=calibration,
            formulation=formulation, sensor_limits=sensor_limits,
            fed_back_features=cfg.fed_back_features,
            compensation_prior=cfg.compensation_prior)
    except ExportFormatError as e:
        raise ExportError(f"{source}: {e}") from None
    return md, {"checkpoint": source, "step": ckpt.step, "origin": origin}
