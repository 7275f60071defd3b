"""A shipped model's recipe as files: ``recipes/<model>/``.

* ``data.toml`` (:class:`DataPlan`): the simulated splits (seed, drives, scans, strides, the
  motion profile and the lidars and mounts the drives draw from), the grid scale and the
  streams' rolling formulation, printed as ``ogm-prepare`` commands;
* ``NN-<stage>.toml``, one per training stage in order: a run file (:mod:`ogm_models.run_file`)
  that ``ogm-train --config`` runs as it is, whose ``init_from`` is the checkpoint the stage
  before it hands on, and whose ``[stage]`` table (:class:`Stage`) says which checkpoint of its
  run folder it hands on and by which rule that one was chosen;
* ``ship.toml`` (:class:`Ship`): the calibration and export of the last stage's checkpoint.

``ogm-train --plan recipes/<model>`` prints it all in order (:func:`plan`). Paths are relative
to the working folder the commands run in.
"""

from __future__ import annotations

import os
import re
import shlex
import textwrap
from dataclasses import dataclass
from pathlib import Path

from ogm_datasets.sim.drive import MOTION_PROFILES
from ogm_datasets.sim.mount import SensorMix
from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import ConfigError

from .options import required
from .run_file import STAGE_TABLE, read_run_file
from .train_config import TrainConfig

DATA_FILE = "data.toml"
SHIP_FILE = "ship.toml"
_STAGE_FILE = re.compile(r"^(\d\d)-[a-z0-9_-]+\.toml$")


@dataclass(frozen=True)
class Stage(DictConfig):
    """A stage file's ``[stage]`` table. ``keep``: the checkpoint of the run folder the stage
    hands on (``best.pt``: the lowest validation loss); ``selected_step``: that checkpoint's step
    when the shipped model was trained; ``rule``: how the stage's result was chosen to go on;
    ``notes``: how the run went when it was trained (attempts, resumes)."""

    keep: str = "best.pt"
    selected_step: int | None = None
    rule: str = ""
    notes: str = ""


@dataclass(frozen=True)
class Split(DictConfig):
    """One simulated split: ``drives`` drives of ``frames`` scans from ``seed``, cut into
    20-frame segments every ``stride`` frames and, with ``stream_stride``, into streams of the
    plan's ``stream_length`` scans every ``stream_stride`` scans.

    ``motion``: the ego-motion profiles (``ogm-prepare synth --motion``, names of
    ``ogm_datasets.sim.drive.MOTION_PROFILES``); several make a mix, each drive drawing one
    (``SimConfig.motions``), so one dataset holds them all. ``sensors``: lidar presets each drive draws
    one of, with a mounting height in ``heights`` (low, high; m) and a roll and pitch within
    ``tilt_deg`` (``--sensors``, ``--heights``, ``--tilt-deg``; ``ogm_datasets.sim.mount``).
    The defaults are KITTI's HDL-64E at 1.73 m, level, on the default motion. Lidars and mounts
    mix within a split, drive by drive."""

    name: str
    seed: int
    drives: int
    frames: int
    stride: int
    stream_stride: int | None = None
    motion: tuple[str, ...] | str = ("default",)   # a str "a,b" is read as ("a", "b")
    sensors: tuple[str, ...] = ()
    heights: tuple[float, float] | None = None
    tilt_deg: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.motion, str):   # "a,b" as ogm-prepare synth --motion takes it
            object.__setattr__(self, "motion", tuple(m.strip() for m in self.motion.split(",")
                                                     if m.strip()))
        unknown = [m for m in self.motion if m not in MOTION_PROFILES]
        if not self.motion or unknown:
            raise ConfigError(f"split {self.name}: motion profile(s) {unknown or '(none)'} "
                              f"unknown; known: {', '.join(sorted(MOTION_PROFILES))}")
        if not self.sensors and (self.heights is not None or self.tilt_deg):
            raise ConfigError(f"split {self.name}: heights and tilt_deg draw mounts for "
                              f"sensors; give sensors too")
        if self.sensors:
            heights = {} if self.heights is None else {"height_min": self.heights[0],
                                                        "height_max": self.heights[1]}
            try:
                SensorMix(self.sensors, tilt_max_deg=self.tilt_deg, **heights)
            except (ConfigError, ValueError) as e:
                raise ConfigError(f"split {self.name}: {e}") from None

    def synth_options(self) -> list[str]:
        """The ``ogm-prepare synth`` options of the split's motion and sensors (none at the
        defaults)."""
        out = [] if self.motion == ("default",) else ["--motion", ",".join(self.motion)]
        if self.sensors:
            out += ["--sensors", ",".join(self.sensors)]
        if self.heights is not None:
            low, high = self.heights
            out += ["--heights", f"{low:g}" if low == high else f"{low:g}:{high:g}"]
        if self.tilt_deg:
            out += ["--tilt-deg", f"{self.tilt_deg:g}"]
        return out


@dataclass(frozen=True)
class DataPlan(DictConfig):
    """``data.toml``: the splits at one grid scale, under ``root``. ``rolling``: the streams'
    RollingConfig JSON file, relative to the recipe folder. ``simulator_version`` is the one
    every split was simulated with (``ogm-prepare synth`` records it in each manifest)."""

    simulator_version: int
    rows: int
    cols: int
    resolution: float
    splits: tuple[Split, ...]
    root: str = "ogm_data"
    stream_length: int = 60
    rolling: str | None = None

    def segments(self, split: Split) -> str:
        return f"{self.root}/{split.name}{self.rows}"

    def streams(self, split: Split) -> str:
        return f"{self.root}/{split.name}_streams{self.rows}"

    def datasets(self) -> set[str]:
        """Every dataset folder the plan writes."""
        out = {self.segments(s) for s in self.splits}
        return out | {self.streams(s) for s in self.splits if s.stream_stride is not None}

    def commands(self, folder: Path) -> list[list[str]]:
        """The ``ogm-prepare`` commands, split by split: simulate and segment, then streams."""
        grid = ["--rows", str(self.rows), "--cols", str(self.cols),
                "--resolution", str(self.resolution)]
        out = []
        for s in self.splits:
            raw = f"{self.root}/sim_raw/{s.name}"
            out.append(["ogm-prepare", "synth", "--out", raw, "--drives", str(s.drives),
                        "--frames", str(s.frames), "--seed", str(s.seed), *s.synth_options(),
                        "--segments", self.segments(s), "--stride", str(s.stride), *grid,
                        "--keep-drives"])
            if s.stream_stride is not None:
                rolling = ([] if self.rolling is None
                           else ["--rolling", os.path.normpath(folder / self.rolling)])
                out.append(["ogm-prepare", "streams", "--root", raw, "--out", self.streams(s),
                            "--length", str(self.stream_length), "--stride", str(s.stream_stride),
                            *grid, *rolling])
        return out


@dataclass(frozen=True)
class Ship(DictConfig):
    """``ship.toml``: the last stage's checkpoint calibrated on ``calibrate_on`` into
    ``calibrated`` and exported to ``export_to``, re-anchored at ``reanchor_deg``, after
    ``max_age`` scans and answering ``reanchor_lag`` scans after the trigger when given
    (``ogm-export --reanchor-deg / --max-age / --reanchor-lag``, each lower than the trained),
    with sensor limits spanning the setups of the datasets ``sensor_limits_from``
    (``ogm-export --sensor-limits-from``). With ``streaming_offset_on`` (validation drives), a
    rolling model's streaming offset is then fitted on that export into ``streaming_offset``
    (``ogm-calibrate streaming``) and the export written again with it
    (``ogm-export --streaming-offset``)."""

    checkpoint: str
    calibrate_on: str
    calibrated: str
    export_to: str
    reanchor_deg: float | None = None
    max_age: int | None = None
    reanchor_lag: int | None = None
    sensor_limits_from: tuple[str, ...] = ()   # datasets whose sensor setups the limits span
    streaming_offset_on: tuple[str, ...] = ()  # validation drives (ogm-prepare --keep-drives)
    streaming_offset: str | None = None        # the fit's JSON

    def __post_init__(self) -> None:
        if bool(self.streaming_offset_on) != (self.streaming_offset is not None):
            raise ConfigError("ship: streaming_offset_on (the drives) and streaming_offset (the "
                              "JSON it writes) go together")

    def commands(self) -> list[list[str]]:
        export = ["ogm-export", self.calibrated, "--out", self.export_to]
        for dataset in self.sensor_limits_from:
            export += ["--sensor-limits-from", dataset]
        if self.reanchor_deg is not None:
            export += ["--reanchor-deg", f"{self.reanchor_deg:g}"]
        if self.max_age is not None:
            export += ["--max-age", str(self.max_age)]
        if self.reanchor_lag is not None:
            export += ["--reanchor-lag", str(self.reanchor_lag)]
        steps = [["ogm-calibrate", self.checkpoint, "--data", self.calibrate_on,
                  "--out", self.calibrated], export]
        if self.streaming_offset is not None:
            fit = ["ogm-calibrate", "streaming", self.export_to, "--out", self.streaming_offset]
            for root in self.streaming_offset_on:
                fit += ["--sim-root", root]
            steps += [fit, [*export, "--streaming-offset", self.streaming_offset]]
        return steps


@dataclass(frozen=True)
class StageFile:
    path: Path
    config: TrainConfig
    stage: Stage

    @property
    def name(self) -> str:
        return self.path.stem

    @property
    def kept(self) -> str:
        """The checkpoint this stage hands on."""
        return f"{self.config.out}/{self.stage.keep}"


@dataclass(frozen=True)
class Recipe:
    folder: Path
    data: DataPlan
    stages: tuple[StageFile, ...]
    ship: Ship


def read_stage(path: Path) -> StageFile:
    d, stage = read_run_file(path)
    if stage is None:
        raise ConfigError(f"{path}: a recipe stage needs a [{STAGE_TABLE}] table")
    for key in required(TrainConfig):
        if not d.get(key):
            raise ConfigError(f"{path}: a recipe stage names its {key!r}")
    return StageFile(path, TrainConfig.from_dict(d), Stage.from_dict(stage))


def _read_table(path: Path, cls: type) -> object:
    d, stage = read_run_file(path)
    if stage is not None:
        raise ConfigError(f"{path}: [{STAGE_TABLE}] belongs in a stage file")
    try:
        return cls.from_dict(d)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def read_recipe(folder: str | Path) -> Recipe:
    """The recipe in ``folder``, its stages in file order; ConfigError unless each stage starts
    from the checkpoint the one before it hands on and the ship step takes the last one's."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"recipe folder {folder} does not exist")
    for name in (DATA_FILE, SHIP_FILE):
        if not (folder / name).is_file():
            raise ConfigError(f"recipe {folder} lacks {name}")
    names = sorted(p.name for p in folder.glob("*.toml") if p.name not in (DATA_FILE, SHIP_FILE))
    strays = [n for n in names if not _STAGE_FILE.match(n)]
    if strays:
        raise ConfigError(f"recipe {folder}: {strays} are not stage files (NN-name.toml)")
    if not names:
        raise ConfigError(f"recipe {folder} has no stage files (NN-name.toml)")
    stages = tuple(read_stage(folder / n) for n in names)
    for before, stage in zip(stages, stages[1:]):
        if stage.config.init_from != before.kept:
            raise ConfigError(f"{stage.path}: init_from {stage.config.init_from!r} is not the "
                              f"checkpoint {before.name} hands on ({before.kept})")
    ship = _read_table(folder / SHIP_FILE, Ship)
    if ship.checkpoint != stages[-1].kept:
        raise ConfigError(f"{folder / SHIP_FILE}: checkpoint {ship.checkpoint!r} is not the one "
                          f"the last stage hands on ({stages[-1].kept})")
    return Recipe(folder, _read_table(folder / DATA_FILE, DataPlan), stages, ship)


def _command(argv: list[str]) -> str:
    return " ".join(shlex.quote(a) for a in argv)


def _paragraph(label: str, text: str) -> list[str]:
    return textwrap.wrap(" ".join(text.split()), width=96, initial_indent=f"   {label}: ",
                         subsequent_indent="     ", break_on_hyphens=False)


def plan(folder: str | Path) -> str:
    """The recipe in order: the data, each stage with what it starts from and hands on and its
    selection rule, then the calibration and export."""
    recipe = read_recipe(folder)
    d = recipe.data
    lines = [f"recipe {recipe.folder}", "",
             f"1. data: {len(d.splits)} simulated splits at {d.rows} x {d.cols} cells of "
             f"{d.resolution} m, simulator version {d.simulator_version}"]
    lines += [f"   {_command(c)}" for c in d.commands(recipe.folder)]
    for k, s in enumerate(recipe.stages, start=2):
        cfg = s.config
        lines += ["", f"{k}. stage {s.name}: {_command(['ogm-train', '--config', str(s.path)])}",
                  f"   data: {cfg.data}, validation: {cfg.val_data or f'{cfg.val_fraction} of it'}"
                  f"; {cfg.steps} steps",
                  f"   starts from: {cfg.init_from or 'fresh weights'}"
                  + (f"; resumes from {cfg.resume_from}" if cfg.resume_from else ""),
                  f"   hands on: {s.kept}"
                  + (f" (step {s.stage.selected_step} when trained)"
                     if s.stage.selected_step is not None else "")]
        if s.stage.rule:
            lines += _paragraph("selection", s.stage.rule)
        if s.stage.notes:
            lines += _paragraph("notes", s.stage.notes)
    lines += ["", f"{len(recipe.stages) + 2}. ship"]
    lines += [f"   {_command(c)}" for c in recipe.ship.commands()]
    return "\n".join(lines) + "\n"
