"""``ogm-table``: train the paper's twelve configurations with one equal, declared budget.

    ogm-table --data /work/data/table_train --val-data /work/data/table_val --out /work/runs/table

Every configuration of Table 1 gets the same :class:`TableBudget` (widths, steps, batch, crop,
learning rate, seed), so that their comparison is fair at a scale these CPUs can afford. Runs are
resumable: a configuration whose ``latest.pt`` has reached the budget is skipped, one that stopped
part-way continues from its checkpoint. ``ogm-eval`` then scores the ``best.pt`` of each run.

The tables and figures made from runs and reports are subcommands of their own:

    ogm-table results [--runs RUNS --out docs/results.md]   # the results page (ogm_models.results_page)
    ogm-table head-to-head EVAL/report.json                  # seeds side by side (ogm_models.head_to_head)
    ogm-table curves RUN [RUN ...] --out PNG                 # training curves (ogm_models.training_curves)
    ogm-table setups NAME=EVAL_DIR ... [--out MD]            # one row per sensor setup (ogm_models.setups_table)
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from .checkpoint import load_checkpoint
from .config import FEATURE_KINDS, MODEL_KINDS, ModelConfig
from .cli_errors import report_errors
from .train import train
from .train_config import TrainConfig


@dataclass(frozen=True)
class TableBudget:
    """What every one of the twelve runs gets, declared once."""

    encoder_channels: tuple[int, int] = (8, 16)
    core_channels: int = 16
    classifier_channels: int = 8
    steps: int = 300
    batch_size: int = 4
    crop: int = 64
    lr: float = 2e-3
    tau_i: int = 10
    seed: int = 0
    threads: int = 1

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["encoder_channels"] = list(self.encoder_channels)
        return d


def run_name(kind: str, features: str) -> str:
    return f"{kind}_{features}"


def train_config(budget: TableBudget, kind: str, features: str, data: str, val_data: str | None,
                 out: Path) -> TrainConfig:
    model = ModelConfig(kind=kind, features=features, encoder_channels=budget.encoder_channels,
                        core_channels=budget.core_channels,
                        classifier_channels=budget.classifier_channels, tau_i=budget.tau_i)
    return TrainConfig(data=data, val_data=val_data, out=str(out / run_name(kind, features)),
                       model=model, steps=budget.steps, batch_size=budget.batch_size,
                       crop=(budget.crop, budget.crop), lr=budget.lr, seed=budget.seed,
                       threads=budget.threads, val_every=max(1, budget.steps // 5))


def finished(run: Path, steps: int) -> bool:
    latest = run / "latest.pt"
    return latest.is_file() and load_checkpoint(latest).step >= steps


# subcommand -> module of this package, loaded only when it runs
TABLES = {"results": "results_page", "head-to-head": "head_to_head", "curves": "training_curves",
          "setups": "setups_table"}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] and argv[0] in TABLES:
        return importlib.import_module(f".{TABLES[argv[0]]}", __package__).main(argv[1:])
    p = argparse.ArgumentParser(prog="ogm-table", description=__doc__.split("\n\n")[0],
                                epilog="also: ogm-table {results,head-to-head,curves,setups} --help")
    p.add_argument("--data", required=True, help="training dataset (ogm-prepare)")
    p.add_argument("--val-data", help="validation dataset (other drives)")
    p.add_argument("--out", required=True, type=Path, help="folder of the twelve runs")
    p.add_argument("--steps", type=int, default=TableBudget.steps)
    p.add_argument("--crop", type=int, default=TableBudget.crop)
    p.add_argument("--tau-i", type=int, default=TableBudget.tau_i)
    p.add_argument("--only", nargs="*", metavar="KIND_FEATURES",
                   help="restrict to these runs, e.g. diff2_diff ed_none")
    args = p.parse_args(argv)
    return report_errors("ogm-table", lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    budget = TableBudget(steps=args.steps, crop=args.crop, tau_i=args.tau_i)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "budget.json").write_text(json.dumps(budget.to_dict(), indent=1) + "\n")
    for kind in MODEL_KINDS:
        for features in FEATURE_KINDS:
            name = run_name(kind, features)
            if args.only and name not in args.only:
                continue
            cfg = train_config(budget, kind, features, args.data, args.val_data, args.out)
            if finished(Path(cfg.out), budget.steps):
                print(f"{name}: done", file=sys.stderr)
                continue
            print(f"{name}: training", file=sys.stderr)
            summary = train(cfg, resume=True)
            print(json.dumps({"run": name, **summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
