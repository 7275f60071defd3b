"""``ogm-table results``: assemble docs/results.md from a recipe folder's training runs and what
its ``evaluate.sh`` wrote: the shipped models.

    recipes/edition2/evaluate.sh score && recipes/edition2/evaluate.sh summary
    ogm-table results --recipes recipes/edition2 --runs ogm_runs2/test

The page has each model's training stages (steps, wall time, best validation loss, read from
the logs in the run folders the recipe's stages name), the measures against their targets
(``RUNS/summary.md``, which ``evaluate.sh summary`` writes), then per setup the Table 2 layout
``ogm-eval`` wrote with each row's whole-grid sum over the prediction frames and its dynamic-cell
balanced accuracy, their bootstrap intervals beside them. The mixed-preset drives and the real
sample at 64 rings get the full detail (intervals of every value, dynamic cells, compensation,
calibration, figures). Discussion text is kept in ``docs/results_discussion.md`` and appended as
it is.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
from pathlib import Path

from ogm_models.recipe import read_recipe
from ogm_models.train_log import read_train_log

PRESETS = ("hdl64e", "hdl32e", "vlp16", "vlp32c", "os1-64", "os1-128")
RINGS = (64, 32, 16)
# Each model of the recipe folder, in the page's order, with what it is.
MODELS = (("default", "`default` (Diff.2 Ext2, 256 x 256 cells of 0.2 m)"),
          ("realtime", "`realtime` (Diff.2 Ext2, 128 x 128 cells of 0.4 m)"),
          ("ed-base", "ED Base at paper size, the segment budget only (not shipped)"))
# The setups given every detail; the others give their Table 2 and its leads.
DETAILED = ("mixed", "kitti64")
# A model's stages are joined into one line with this, which kept_summary reads back.
STAGE_SEPARATOR = "; then "
LOG_NOT_KEPT = "its log was not kept (the model card has its command and figures)"


def setups(presets: tuple[str, ...] | list[str]) -> list[tuple[str, str]]:
    """(run folder, title) of every setup ``evaluate.sh score`` scores, in its order."""
    return ([(p, f"Simulated test drives, {p}") for p in presets]
            + [("mixed", "Simulated test drives, the presets mixed")]
            + [(f"kitti{r}", f"Real KITTI sample, {r} rings") for r in RINGS])


def section(md: str, title: str) -> str | None:
    """The body of the first ``## title...`` section (a heading that starts with ``title``) of a
    Markdown file written by ogm-eval, or None."""
    start = md.find(f"## {title}")
    if start < 0:
        return None
    end = md.find("\n## ", start + 1)
    return md[start:end if end >= 0 else None].split("\n", 1)[1].strip()


def stage_summary(run: Path, label: str) -> str:
    log = read_train_log(run / "train_log.csv")
    cfg = json.loads((run / "train_config.json").read_text())
    vals = [(int(r["step"]), float(r["val_loss"])) for r in log.rows if r["val_loss"]]
    best = min(vals, key=lambda v: v[1]) if vals else None
    # The log can run past the last checkpoint (an attempt stopped between validations), so
    # the step of the checkpoint the model was taken from is said beside it.
    text = (f"`{label}`: {log.rows[-1]['step']} steps logged on `{Path(cfg['data']).name}`, "
            f"{log.wall_s / 60:.0f} min")
    if log.attempts > 1:
        text += f" over {log.attempts} attempts"
    if best:
        text += f", best validation loss {best[1]:.4f} at step {best[0]} (the checkpoint used)"
    return text


def kept_summary(previous: str, name: str) -> str:
    """The summary of a stage whose run folder is gone (runs live outside git): the one the
    results file being replaced gave it, since it was written from that run's log; else a line
    that names the stage, so that it is not dropped."""
    m = re.search(rf"`{re.escape(name)}`: (.+?)(?={re.escape(STAGE_SEPARATOR)}|\.$)", previous, re.M)
    if m and LOG_NOT_KEPT not in m.group(1):
        return f"`{name}`: {m.group(1)}"
    return f"`{name}`: {LOG_NOT_KEPT}"


def training_lines(recipes: Path, previous: str) -> list[str]:
    out = []
    for model, label in MODELS:
        if not (recipes / model).is_dir():
            continue
        stages = []
        for stage in read_recipe(recipes / model).stages:
            run, name = Path(stage.config.out), f"{model}/{stage.name}"
            stages.append(stage_summary(run, name) if (run / "train_log.csv").is_file()
                          else kept_summary(previous, name))
        out.append(f"- {label}: " + STAGE_SEPARATOR.join(stages) + ".")
    return out


def _ci(e: dict) -> str:
    return f"{e['value']:.1f} [{e['low']:.1f}, {e['high']:.1f}]"


def derived_table(report: dict) -> list[str]:
    """Per row: the prediction frames' whole-grid sum TP + TN + S100 and the dynamic cells'
    balanced accuracy, each with its bootstrap interval (``ogm-eval``'s ``derived``)."""
    lines = ["| predictor | TP + TN + S100, whole grid | dynamic cells (TP + TN) / 2 |",
             "|---|---:|---:|"]
    for p in report["predictors"]:
        d = p["summary"]["derived"]["prediction"]
        lines.append(f"| {p['name']} | {_ci(d['sum_all'])} | {_ci(d['dynamic_balanced'])} |")
    return lines


def eval_block(d: Path, title: str, prefix: str, img: Path, detailed: bool) -> list[str]:
    md = (d / "table.md").read_text()
    report = json.loads((d / "report.json").read_text())
    out = [f"### {title} ({report['dataset']['segments']} segments)", "", md.split("\n")[2], "",
           section(md, "Accuracy (Table 2 layout)") or "", "",
           "Prediction frames 11..20, with 95 % bootstrap intervals over segments:", "",
           *derived_table(report), ""]
    if not detailed:
        return out
    out += ["95 % bootstrap intervals of the Table 2 values:", "",
            section(md, "95% bootstrap intervals") or "", ""]
    for name in ("Dynamic cells", "Compensation measure", "Calibration over visible cells"):
        body = section(md, name)   # titles go on after these words, e.g. "Dynamic cells (...)"
        if body:
            out += [f"{name}:", "", body, ""]
    for fig in sorted((d / "figures").glob("*.png")):
        dst = f"{prefix}_{fig.name}"
        shutil.copy(fig, img / dst)
        out.append(f"![{fig.stem}](img/results/{dst})")
    return out + [""]


def page(recipes: Path, runs: Path, presets: list[str], img: Path, previous: str,
         discussion: Path | None) -> str:
    out = ["# Results: the shipped models", "",
           f"Generated by `ogm-table results` from the training runs of `{recipes}/` and the "
           f"outputs of `{recipes}/evaluate.sh` (`score`, then `summary`); every figure below is "
           "measured, on the 2-core CPU development machine. The real KITTI sample is one drive on "
           "one street, so its intervals are wide. Measures, pooling and "
           "intervals: `evaluation/metrics.py` and `docs/EVALUATION.md`.", "",
           "## Training", "", "Each model's stages, in order (the recipe's stage files have their "
           "data, budget and selection rule; the model cards in `docs/models/` their commands):",
           "", *training_lines(recipes, previous), ""]
    summary = runs / "summary.md"
    if summary.is_file():
        out += ["## The measures against their targets", "", summary.read_text().strip(), ""]
    for heading, suffix, prefix in (
            ("The models on the paper's grid (256 x 256 cells of 0.2 m)", "", "paper"),
            ("The real-time profile on its own grid (128 x 128 cells of 0.4 m)", "_128", "own")):
        blocks = []
        for name, title in setups(presets):
            d = runs / f"{name}{suffix}"
            if (d / "table.md").is_file():
                blocks += eval_block(d, title, f"{prefix}_{name}", img, name in DETAILED)
        if blocks:
            out += [f"## {heading}", "", *blocks]
    if discussion is not None and discussion.is_file():
        out += [discussion.read_text().strip(), ""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-table results", description=__doc__.split("\n\n")[0])
    ap.add_argument("--recipes", type=Path, default=Path("recipes/edition2"),
                    help="the recipe folder of the shipped models (one folder per model)")
    ap.add_argument("--runs", type=Path, default=Path("ogm_runs2/test"),
                    help="what its evaluate.sh wrote (RUNS)")
    ap.add_argument("--presets", nargs="+", default=list(PRESETS))
    ap.add_argument("--out", type=Path, default=Path("docs/results.md"))
    ap.add_argument("--img", type=Path, default=Path("docs/img/results"))
    ap.add_argument("--discussion", type=Path, default=Path("docs/results_discussion.md"))
    args = ap.parse_args(argv)
    args.img.mkdir(parents=True, exist_ok=True)
    previous = args.out.read_text() if args.out.is_file() else ""
    args.out.write_text(page(args.recipes, args.runs, args.presets, args.img, previous,
                             args.discussion))
    print(f"wrote {args.out}")
    return 0
