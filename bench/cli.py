"""``ogm-bench SUBCOMMAND [options]``: the benchmarks, one module each.

A subcommand's module is imported only when it runs, so ``ogm-bench stream`` does not load torch
and ``ogm-bench --help`` loads nothing.
"""

from __future__ import annotations

import importlib
import sys
from typing import Sequence

# subcommand -> (module, what it measures)
SUBCOMMANDS = {
    "runtime": ("runtime", "per-step and per-scan latency by backend and precision, roofline"),
    "profile": ("profile", "per-operator time of each step graph"),
    "rollout": ("rollout", "ms per predicted frame of the exact rollout (Table 2's t/f)"),
    "stream": ("stream", "per-push latency of one stream at a sensor's rate"),
    "preprocess": ("preprocess", "everything a scan costs outside the networks, one core"),
    "precision": ("precision", "accuracy of a precision or backend against fp32"),
    "serve": ("serve", "load test or soak of ogm-serve"),
    "memory": ("memory", "a stream's RSS under one allocator setting"),
    "train": ("train", "training throughput of ogm-train settings"),
}


def usage() -> str:
    width = max(map(len, SUBCOMMANDS))
    lines = [f"  {name:{width}s}  {what}" for name, (_, what) in SUBCOMMANDS.items()]
    return ("usage: ogm-bench SUBCOMMAND [options]   (ogm-bench SUBCOMMAND --help for its options)"
            "\n\nsubcommands:\n" + "\n".join(lines))


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(usage())
        return 0 if args else 2
    if args[0] not in SUBCOMMANDS:
        print(f"{usage()}\n\nogm-bench: error: unknown subcommand {args[0]!r}", file=sys.stderr)
        return 2
    module = importlib.import_module(f".{SUBCOMMANDS[args[0]][0]}", __package__)
    return module.main(args[1:]) or 0
