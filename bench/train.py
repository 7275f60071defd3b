"""Training throughput of ogm-train settings, side by side, each from its own train_log.csv.

    ogm-bench train --data TRAIN --val-data VAL --out /tmp/bench --steps 12 --rounds 2 \\
        --setting one="--threads 2 --workers 1" \\
        --setting ddp2="torchrun:2 --batch-size 2 --threads 1 --workers 1"

Every setting trains the same model (default: the paper-size Diff.2 Ext2, batch 4, 64-cell crops)
for the same number of steps with ``ogm-train``; settings are run in turns, round after round
(A B A B ...), so that a change in the machine's load hits all of them alike. A setting whose
extra arguments start with ``torchrun:N`` runs under ``torch.distributed.run`` with N processes
(the batch is per process: give ``--batch-size`` so that N x it is the batch compared).

Throughput is read from each run's log: samples over the logged windows after the first one (the
first holds start-up, the first batches and torch.compile's compilation), over the time of those
windows (validation excluded, as ogm-train's samples_per_s). The report gives per run samples/s,
per setting the median over rounds and its ratio to the first setting's median, and the load
average (1 minute) before and after each run: other users of the machine change the numbers.
Samples per CPU-second (the run's whole user + system time, start-up and validation included)
is reported beside it: on a shared machine a setting with more processes or threads also takes a
larger share of the CPUs, which wall-clock samples/s counts as speed and CPU time does not.
Validation is one segment (the first of --val-data), since its time does not count.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ogm_infer.cpu_features import CpuFeatures


def steady_samples_per_s(log: Path, batch: int, world: int) -> float:
    """Samples per second over every logged window but the first, from ogm-train's own rows."""
    with open(log, newline="") as f:
        rows = list(csv.DictReader(f))
    samples = seconds = 0.0
    prev = int(rows[0]["step"])
    for r in rows[1:]:
        step, sps = int(r["step"]), float(r["samples_per_s"])
        n = (step - prev) * batch * world
        prev = step
        if n > 0 and sps > 0:
            samples += n
            seconds += n / sps
    if seconds == 0:
        raise SystemExit(f"{log}: fewer than two logged windows; raise --steps or lower --log-every")
    return samples / seconds


def one_segment_dataset(src: Path, dst: Path) -> Path:
    """A validation dataset of ``src``'s first segment (symlinked), so validation stays short."""
    manifest = json.loads((src / "manifest.json").read_text())
    manifest["segments"] = manifest["segments"][:1]
    dst.mkdir(parents=True, exist_ok=True)
    link = dst / manifest["segments"][0]["file"]
    if not link.exists():
        link.symlink_to((src / manifest["segments"][0]["file"]).resolve())
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-bench train", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--val-data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--log-every", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--model", default="--kind diff2 --features diff --crop 64",
                    help="ogm-train model/crop arguments shared by every setting")
    ap.add_argument("--setting", action="append", required=True, metavar="NAME=ARGS",
                    help="a named setting: extra ogm-train arguments (first = the reference)")
    args = ap.parse_args(argv)
    settings = []
    for s in args.setting:
        name, _, extra = s.partition("=")
        settings.append((name, extra))
    val = one_segment_dataset(args.val_data, args.out / "val1")
    results: dict[str, list[dict]] = {name: [] for name, _ in settings}
    for r in range(args.rounds):
        for name, extra in settings:
            words = shlex.split(extra)
            world, launcher = 1, [sys.executable, "-m", "ogm_models.train"]
            if words and words[0].startswith("torchrun:"):
                world = int(words.pop(0).split(":")[1])
                launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                            "--nproc_per_node", str(world), "-m", "ogm_models.train"]
            run_dir = args.out / f"{name}_r{r}"
            cmd = [*launcher, "--data", str(args.data), "--val-data", str(val), "--out", str(run_dir),
                   *shlex.split(args.model), "--steps", str(args.steps),
                   "--val-every", str(args.steps), "--log-every", str(args.log_every),
                   "--batch-size", "4", "--seed", "0", "--no-progress", *words]
            load0 = os.getloadavg()[0]
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.perf_counter() - t
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            if proc.returncode != 0:
                print(proc.stderr[-3000:], file=sys.stderr)
                return 1
            cfg = json.loads((run_dir / "train_config.json").read_text())
            sps = steady_samples_per_s(run_dir / "train_log.csv", cfg["batch_size"], world)
            samples = args.steps * cfg["batch_size"] * world
            row = {"round": r, "samples_per_s": sps, "wall_s": wall, "cpu_s": cpu,
                   "samples_per_cpu_s": samples / cpu, "load_before": load0,
                   "load_after": os.getloadavg()[0], "command": shlex.join(cmd)}
            results[name].append(row)
            print(f"round {r} {name:>12s}: {sps:6.3f} samples/s, {samples / cpu:6.3f} samples per "
                  f"CPU-s (wall {wall:5.0f} s, CPU {cpu:5.0f} s, load {load0:.1f} -> "
                  f"{row['load_after']:.1f})", flush=True)
    ref = float(np.median([x["samples_per_s"] for x in results[settings[0][0]]]))
    summary = {}
    ref_cpu = float(np.median([x["samples_per_cpu_s"] for x in results[settings[0][0]]]))
    print(f"\n| setting | ogm-train arguments | samples/s per round | median | x {settings[0][0]} "
          f"| samples per CPU-s (median) | x {settings[0][0]} |")
    print("|---|---|---|---:|---:|---:|---:|")
    for name, extra in settings:
        v = [x["samples_per_s"] for x in results[name]]
        med = float(np.median(v))
        cpu = float(np.median([x["samples_per_cpu_s"] for x in results[name]]))
        summary[name] = {"args": extra, "samples_per_s": v, "median": med, "ratio": med / ref,
                         "samples_per_cpu_s": cpu, "cpu_ratio": cpu / ref_cpu,
                         "runs": results[name]}
        print(f"| {name} | `{extra}` | {', '.join(f'{x:.3f}' for x in v)} | {med:.3f} | "
              f"{med / ref:.2f} | {cpu:.3f} | {cpu / ref_cpu:.2f} |")
    loads = [x["load_before"] for rs in results.values() for x in rs]
    cpu_features = CpuFeatures.detect().describe()
    print(f"\nload average (1 min) before the runs: median {np.median(loads):.1f}, "
          f"range {min(loads):.1f}-{max(loads):.1f}; {os.cpu_count()} CPUs, {cpu_features}")
    (args.out / "bench.json").write_text(json.dumps({"steps": args.steps, "rounds": args.rounds,
                                                      "model": args.model, "cpu": cpu_features,
                                                      "settings": summary},
                                                     indent=1) + "\n")
    return 0

