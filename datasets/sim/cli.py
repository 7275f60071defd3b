"""``ogm-prepare synth``: simulated drives in KITTI raw's layout.

    ogm-prepare synth --drives N --frames F --seed S --out ROOT [--workers W] [--config SIM.json]
        [--motion real-like|gentle-curves]
    ogm-prepare synth --demo --out ROOT              # 2 drives x 60 frames, about a minute
    ogm-prepare synth --preset train --out ROOT --segments DATASET   # 2400 segments
    ogm-prepare synth --drives N --frames F --sensors vlp16,os1-64 --heights 1.4:2.2 \
                      [--tilt-deg 2] --out ROOT       # a mix of lidars and mounts, one per drive

With ``--sensors`` each drive draws one of the presets (:mod:`ogm_infer.lidar_presets`), a
mounting height in ``--heights`` and a roll and pitch within ``--tilt-deg`` from its own random
stream (:mod:`.mount`): the same seed and drive is the same scene whatever it is seen with.
Each drive's ``synth.json`` records its mount; ``ogm-prepare kitti`` builds each drive with its
own setup's preprocessing and lists the setups in the dataset's manifest.

Drive ``d`` of seed ``S`` is the same whatever else is generated beside it, so a run can be
split or resumed: drives whose ``synth.json`` already records the same seed and configuration
are skipped. Afterwards ``ogm-prepare kitti --root ROOT --date <date> --out DATASET`` builds the
segments, with ``objects`` masks from the tracklets. With ``--segments DATASET`` that happens
drive by drive as they finish, and each drive's KITTI files are deleted once its segments are
written (unless ``--keep-drives``): a training set's raw scans (about 2 MB a frame) would not
fit on a disk that easily holds its segments (about 50 kB each).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import shutil
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path

from tqdm import tqdm

from ogm_infer.errors import InputError
from ..prepare_args import add_grid_arguments, grid_from_args
from ..segments import MANIFEST_NAME, SEGMENT_LENGTH, build_dataset, read_dataset_manifest
from .drive import MOTION_PROFILES, SIMULATOR_VERSION, SimConfig, simulate_drive
from .mount import SensorMix, parse_heights
from .record import made_with, read_synth_record, synthetic_source


class SynthArgumentError(InputError):
    """Arguments of ``ogm-prepare synth`` that cannot describe a run."""


@dataclass(frozen=True)
class Preset:
    drives: int
    frames: int
    note: str


PRESETS = {
    "demo": Preset(2, 60, "a quick look: a minute or two on one core"),
    # 400 frames = 20 non-overlapping 20-frame segments per drive; about 0.6 s of CPU per
    # frame (simulator version 2; docs/EXPERIMENTS.md, "How fast is the simulator?"), so
    # roughly 8 core-hours.
    "train": Preset(120, 400, "2400 segments at the default stride"),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("synth", help="simulated drives in KITTI raw layout",
                              description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog="\n".join(f"preset {k}: {v.drives} drives x {v.frames} frames "
                                               f"({v.note})" for k, v in PRESETS.items()))
    p.add_argument("--out", type=Path, required=True, help="root folder (drives go to ROOT/<date>/)")
    p.add_argument("--drives", type=int, help="number of drives")
    p.add_argument("--frames", type=int, help="frames per drive (10 Hz)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument("--first-drive", type=int, default=1,
                   help="number of the first drive (default %(default)s); drives are numbered on")
    p.add_argument("--workers", type=int, default=1, help="processes, one drive each")
    p.add_argument("--config", type=Path, metavar="JSON",
                   help="SimConfig as JSON (as recorded in a drive's synth.json 'config')")
    p.add_argument("--motion", default="default", metavar="PROFILE[,PROFILE...]",
                   help=f"ego-motion profile ({', '.join(sorted(MOTION_PROFILES))}) applied to "
                        "the configuration, or several, each drive drawing one: real-like drives "
                        "10-15 m/s with gentle curves and stops; gentle-curves the same on "
                        "roads of mostly long curves of 1-3 degrees a second "
                        "(default %(default)s)")
    mix = p.add_argument_group("lidars and mounts (default: KITTI's HDL-64E at 1.73 m)")
    mix.add_argument("--sensors", metavar="P1,P2,...",
                     help="lidar presets to draw from per drive (hdl64e, hdl32e, vlp16, vlp32c, "
                          "os1-64, os1-128)")
    mix.add_argument("--heights", default="1.73", metavar="LOW:HIGH",
                     help="mounting heights to draw from, m (default %(default)s; 1.0 to 2.2)")
    mix.add_argument("--tilt-deg", type=float, default=0.0,
                     help="largest roll and pitch drawn, degrees (default %(default)s; up to 5)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--demo", action="store_true", help="shorthand for --preset demo")
    group.add_argument("--preset", choices=sorted(PRESETS), help="drive and frame counts")
    seg = p.add_argument_group("segments as drives finish (see above)")
    seg.add_argument("--segments", type=Path, metavar="DATASET",
                     help="build each finished drive's segments into this dataset folder")
    seg.add_argument("--stride", type=int, default=SEGMENT_LENGTH,
                     help="frames between segment starts (default %(default)s)")
    seg.add_argument("--keep-drives", action="store_true",
                     help="keep the KITTI files of drives whose segments are written")
    add_grid_arguments(p)
    p.set_defaults(func=run)


def resolve(args: argparse.Namespace) -> tuple[SimConfig, list[int]]:
    """The configuration and the drive numbers a parsed command asks for."""
    preset = PRESETS["demo"] if args.demo else PRESETS.get(args.preset) if args.preset else None
    drives = args.drives if args.drives is not None else preset.drives if preset else None
    frames = args.frames if args.frames is not None else preset.frames if preset else None
    if drives is None or frames is None:
        raise SynthArgumentError("give --drives and --frames, or --demo, or --preset")
    if drives < 1:
        raise SynthArgumentError(f"--drives must be at least 1, got {drives}")
    if frames < 1:
        raise SynthArgumentError(f"--frames must be at least 1, got {frames}")
    if args.seed < 0:
        raise SynthArgumentError(f"--seed must be non-negative, got {args.seed}")
    if args.workers < 1:
        raise SynthArgumentError(f"--workers must be at least 1, got {args.workers}")
    if not 1 <= args.first_drive or args.first_drive + drives - 1 > 9999:
        raise SynthArgumentError("drive numbers must stay within 1..9999 (KITTI's 4 digits)")
    if args.segments is not None and not 1 <= args.stride:
        raise SynthArgumentError(f"--stride must be at least 1, got {args.stride}")
    base = SimConfig()
    if args.config is not None:
        try:
            base = SimConfig.from_dict({**json.loads(args.config.read_text()), "frames": frames})
        except FileNotFoundError:
            raise SynthArgumentError(f"{args.config}: configuration file missing") from None
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise SynthArgumentError(f"{args.config}: not a SimConfig ({e!r})") from None
    motions = [m.strip() for m in args.motion.split(",") if m.strip()]
    unknown = [m for m in motions if m not in MOTION_PROFILES]
    if not motions or unknown:
        raise SynthArgumentError(f"--motion: unknown profile(s) {unknown or [args.motion]}; the "
                                 f"profiles are {', '.join(sorted(MOTION_PROFILES))}")
    cfg = SimConfig.from_dict({**base.to_dict(), "frames": frames})
    if len(motions) == 1:
        cfg = MOTION_PROFILES[motions[0]](cfg)
    else:
        cfg = replace(cfg, motions=tuple(motions))
    if args.sensors:
        try:
            low, high = parse_heights(args.heights)
            mix = SensorMix(sensors=tuple(s.strip() for s in args.sensors.split(",") if s.strip()),
                            height_min=low, height_max=high, tilt_max_deg=args.tilt_deg)
        except (ValueError, InputError) as e:
            raise SynthArgumentError(f"--sensors/--heights/--tilt-deg: {e}") from None
        cfg = replace(cfg, sensors=mix)
    elif args.heights != "1.73" or args.tilt_deg:
        raise SynthArgumentError("--heights and --tilt-deg draw mounts for --sensors: give it too")
    return cfg, list(range(args.first_drive, args.first_drive + drives))


def _drive_dir(out: Path, cfg: SimConfig, drive: int) -> Path:
    return out / cfg.date / f"{cfg.date}_drive_{drive:04d}_sync"


def _simulated(out: Path, cfg: SimConfig, seed: int, drive: int) -> bool:
    """The drive's files are there, made by this simulator version with this seed and
    configuration."""
    return made_with(_drive_dir(out, cfg, drive), SIMULATOR_VERSION, seed, cfg.to_dict())


def _segmented(dataset: Path | None, cfg: SimConfig, seed: int) -> set[str]:
    """Names of the drives of this simulator version, seed and configuration the dataset
    already holds."""
    if dataset is None or not (dataset / MANIFEST_NAME).exists():
        return set()
    manifest = read_dataset_manifest(dataset)
    source = manifest.get("source", {})
    mine = {"simulator_version": SIMULATOR_VERSION, "seed": seed, "config": cfg.to_dict()}
    other = [k for k, v in mine.items() if source.get(k) != v]
    if other and manifest.get("segments"):
        # Segments of two simulator versions, seeds or configurations under one source record
        # would pass for one dataset.
        raise SynthArgumentError(f"{dataset}: holds segments of another {', '.join(other)} "
                                 f"({', '.join(f'{k}={source.get(k)!r}' for k in other if k != 'config')}); "
                                 "write into a new folder")
    return {s["drive"] for s in manifest.get("segments", [])}


def _one(cfg: SimConfig, seed: int, drive: int, out: Path) -> int:
    simulate_drive(cfg, seed, drive, out)
    return drive


class _Segmenter:
    """Builds a finished drive's segments (in the parent process) and drops its files."""

    def __init__(self, args: argparse.Namespace, cfg: SimConfig) -> None:
        self.args, self.cfg = args, cfg
        self.spec, self.config = grid_from_args(args)

    def __call__(self, drive: int) -> None:
        path = _drive_dir(self.args.out, self.cfg, drive)
        source = synthetic_source(self.args.out, read_synth_record(path))
        build_dataset([path], self.args.segments, self.spec, self.config, source,
                      stride=self.args.stride, progress=False)
        if not self.args.keep_drives:
            shutil.rmtree(path)


def run(args: argparse.Namespace) -> int:
    cfg, requested = resolve(args)
    segmenter = _Segmenter(args, cfg) if args.segments is not None else None
    have = _segmented(args.segments, cfg, args.seed)
    drives = [d for d in requested if f"{cfg.date}_drive_{d:04d}" not in have]
    todo = [d for d in drives if not _simulated(args.out, cfg, args.seed, d)]
    if segmenter is not None:
        for d in (d for d in drives if d not in todo):   # simulated before, not yet segmented
            segmenter(d)
    with tqdm(total=len(todo) * cfg.frames, desc="synth", unit="frame") as bar:
        if args.workers == 1 or len(todo) <= 1:
            for d in todo:
                simulate_drive(cfg, args.seed, d, args.out, on_frame=lambda _f: bar.update(1))
                if segmenter is not None:
                    segmenter(d)
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(min(args.workers, len(todo)), mp_context=ctx) as pool:
                futures = [pool.submit(_one, cfg, args.seed, d, args.out) for d in todo]
                try:
                    for f in as_completed(futures):
                        d = f.result()
                        if segmenter is not None:
                            segmenter(d)
                        bar.update(cfg.frames)
                except BaseException:
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
    done = f"{len(todo)} drive(s) of {cfg.frames} frames simulated"
    if len(todo) < len(requested):
        done += f" ({len(requested) - len(todo)} done before)"
    if segmenter is not None:
        total = len(read_dataset_manifest(args.segments)["segments"]) if requested else 0
        print(f"{done}; dataset {args.segments}: {total} segments")
    else:
        print(f"{done} in {args.out / cfg.date}; next: ogm-prepare kitti --root {args.out} "
              f"--date {cfg.date} --out DATASET")
    return 0
