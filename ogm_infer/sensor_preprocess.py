"""The preprocessing a sensor setup calls for: the knobs of :class:`PreprocessConfig` that were
fixed for KITTI's HDL-64E at 1.73 m, derived from any setup, and a model's preprocessing for
another setup than its own once the model's limits accept it.

Every rule below is tuned so that the reference setup (:data:`REFERENCE`, KITTI's: the default
:class:`PreprocessConfig`) gives exactly the default's values, which keeps every grid of that
setup bit-identical; other setups scale from it by the geometry that makes the knob what it is:

* ``blind_radius``: the distance at which the lowest beam meets a flat road, seen from the side
  where it is least depressed (a tilt lifts it there), ``height / tan(depression)``, rounded
  down to half a metre (the ring moves with the road's slope and the car's pitch, so it is not
  kept finer). HDL-64E at 1.73 m: 3.83 m, so 3.5 m; a VLP-16 at 1.9 m: 7.0 m.
* ``azimuth_bins``: at most the reference's 1440 (0.25 degrees), and no finer than the sensor's
  azimuth step, so that each bin of an observed direction holds a return of every ring that
  reaches it (an OS1 at 1024 columns: 1024 bins).
* ``ray_dilation_bins``: the dilation spans at least the reference's 0.25 degrees and at least
  one azimuth step of the sensor.
* ``min_points_per_cell``: the reference's 1, times how many times denser the sensor samples
  (beams per degree of vertical view times firings per degree), rounded down: a sensor far
  denser than the HDL-64E needs two returns before a cell counts, a sparser one never more.
* ``ground_fill_radius``: how the ground estimate fills between sparse rings. The rings' gap on
  the road scales at any range with ``beam spacing / height`` (the median spacing of the beams
  below the horizon); where it is wider than the reference's, a block between rings that holds
  only an obstacle's returns would pass its height on to its empty neighbours, and the
  obstacle turns into ground. Empty blocks then take the lowest measured block within
  ``min(4, ceil(2 (gap ratio - 1)))`` blocks: 0 (today's nearest-block fill) for the
  reference and anything as dense, 3 for an HDL-32E, 4 for a VLP-16 at 1.9 m. On simulated
  scenes seen by the HDL-64E and by each sparse preset, this raised the occupied IoU over
  commonly visible cells by 0.01 to 0.07 at radii 2 to 4 and lowered it again from 8 (the road's
  slope is lost); the step limit's passes, scaled with the gap instead, changed nothing.
* ``max_range``: no farther than the sensor reaches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .config_dict import DictConfig
from .errors import ConfigError
from .scan_to_grid import PreprocessConfig
from .sensor import (EvaluationOverride, LimitViolation, SensorLimits, SensorSetup,
                     check_setup)

REFERENCE = PreprocessConfig()
REFERENCE_SETUP = REFERENCE.sensor_setup()
_BLIND_STEP_M = 0.5
_FILL_MAX_BLOCKS = 4


@dataclass(frozen=True)
class DerivedPreprocessing(DictConfig):
    """The knobs of :class:`PreprocessConfig` a sensor setup decides (module docstring)."""

    blind_radius: float
    azimuth_bins: int
    ray_dilation_bins: int
    min_points_per_cell: int
    ground_fill_radius: int
    max_range: float


DERIVED_FIELDS = tuple(DerivedPreprocessing.__dataclass_fields__)


def _density(setup: SensorSetup) -> float:
    lidar = setup.lidar
    vertical = lidar.beams.count / max(lidar.beams.vertical_fov_deg, lidar.azimuth_resolution_deg)
    return vertical / lidar.azimuth_resolution_deg


def _ring_gap(setup: SensorSetup) -> float:
    return setup.lidar.beams.ground_spacing_deg() / setup.sensor_height


def derive(setup: SensorSetup, reference: PreprocessConfig = REFERENCE) -> DerivedPreprocessing:
    """The derived knobs for ``setup`` (the module docstring's rules, scaled from
    ``reference``, whose own setup they leave at its own values when it is KITTI's)."""
    ref_setup = reference.sensor_setup()
    lidar = setup.lidar
    depression = -lidar.beams.lowest_deg - setup.tilt_deg
    if not depression > 0.5:
        raise ConfigError(f"the lowest beam ({lidar.beams.lowest_deg:g} deg, tilted up to "
                          f"{setup.tilt_deg:.1f} deg) does not reach the road all around")
    reach = setup.sensor_height / math.tan(math.radians(depression))
    blind = math.floor(reach / _BLIND_STEP_M + 1e-9) * _BLIND_STEP_M
    bins = min(reference.azimuth_bins, math.floor(360.0 / lidar.azimuth_resolution_deg + 1e-9))
    bin_deg = 360.0 / bins
    ref_dilation_deg = reference.ray_dilation_bins * 360.0 / reference.azimuth_bins
    dilation = max(math.ceil(ref_dilation_deg / bin_deg - 1e-9),
                   math.ceil(lidar.azimuth_resolution_deg / bin_deg - 1e-9))
    denser = _density(setup) / _density(ref_setup)
    min_points = max(reference.min_points_per_cell,
                     math.floor(reference.min_points_per_cell * denser + 1e-9))
    gap = _ring_gap(setup) / _ring_gap(ref_setup)
    fill = reference.ground_fill_radius if gap <= 1.0 else \
        max(reference.ground_fill_radius, min(_FILL_MAX_BLOCKS, math.ceil(2.0 * (gap - 1.0) - 1e-9)))
    max_range = min(reference.max_range, lidar.max_range)
    if not max_range > blind:
        raise ConfigError(f"the setup's blind radius ({blind:g} m) reaches past its range "
                          f"({max_range:g} m)")
    return DerivedPreprocessing(blind_radius=blind, azimuth_bins=bins, ray_dilation_bins=dilation,
                                min_points_per_cell=min_points, ground_fill_radius=fill,
                                max_range=max_range)


def preprocess_for_setup(model: PreprocessConfig, setup: SensorSetup) -> PreprocessConfig:
    """``model``'s preprocessing for ``setup``: its sensor fields replaced, and each derived knob
    the model's value follows the rules on (the value :func:`derive` gives for the model's own
    setup) derived for ``setup``; a knob its trainer set otherwise stays as the model has it."""
    own = model.sensor_setup()
    if setup == own:
        return model
    theirs, ours = derive(setup).to_dict(), derive(own).to_dict()
    follows = {k: theirs[k] for k in DERIVED_FIELDS if getattr(model, k) == ours[k]}
    return replace(model.with_sensor(setup), **follows)


@dataclass(frozen=True)
class AcceptedSetup:
    """What a model builds grids with for a caller's setup, and, under an evaluation override,
    what of the setup lies outside the model's limits (empty otherwise)."""

    preprocess: PreprocessConfig
    outside_limits: tuple[LimitViolation, ...] = ()
    override: EvaluationOverride | None = None


def accept_setup(model: PreprocessConfig, limits: SensorLimits | None, setup: SensorSetup | None,
                 override: EvaluationOverride | None = None) -> AcceptedSetup:
    """The model's preprocessing for ``setup`` (None: its own), or
    :class:`~ogm_infer.sensor.SetupOutsideLimits` naming each limit and value the model does not
    accept; with an ``override`` (evaluation only) such a setup is built anyway and what was
    outside is returned with it."""
    if setup is None:
        return AcceptedSetup(model)
    violations = check_setup(setup, model.sensor_setup(), limits, override)
    return AcceptedSetup(preprocess_for_setup(model, setup), violations,
                         override if violations else None)
