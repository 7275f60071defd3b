"""``ogm-table results``: assemble docs/results.md from the outputs of recipes/evaluate_results.sh:
the shipped models.

    ogm-table results --runs /work/ogm_runs --out docs/results.md --img docs/img/results

Copies the Table 2 layouts, intervals, calibration and compensation tables that ``ogm-eval``
wrote for the shipped models on the paper's grid (``eval_shipped_<set>``: default, ED Base
trained the same way, the real-time profile upsampled, the baselines) and for the real-time
profile on its own grid (``eval_realtime_<set>``). Adds each row's whole-grid sum over the
prediction frames and its dynamic-cell balanced accuracy (TP + TN) / 2, with their bootstrap
intervals from ``report.json``, each training stage's steps and wall time, and the figures.
Discussion text is kept in ``docs/results_discussion.md`` and appended as it is. The first
models' results (simulator version 1) are archived in ``docs/results_v1.md``.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
from pathlib import Path

from ogm_models.train_log import read_train_log

SETS = (("test256", "Simulated test drives"), ("kitti256", "Real KITTI sample"))
OWN_SETS = (("test128", "Simulated test drives"), ("kitti128", "Real KITTI sample"))
# A model's stages are joined into one line with this, which kept_summary reads back.
STAGE_SEPARATOR = "; then "
LOG_NOT_KEPT = "its log was not kept (the model card has its command and figures)"


def section(md: str, title: str) -> str | None:
    """The body of the first ``## title...`` section (a heading that starts with ``title``) of a
    Markdown file written by ogm-eval, or None."""
    start = md.find(f"## {title}")
    if start < 0:
        return None
    end = md.find("\n## ", start + 1)
    return md[start:end if end >= 0 else None].split("\n", 1)[1].strip()


def stage_summary(run: Path) -> str:
    log = read_train_log(run / "train_log.csv")
    cfg = json.loads((run / "train_config.json").read_text())
    vals = [(int(r["step"]), float(r["val_loss"])) for r in log.rows if r["val_loss"]]
    best = min(vals, key=lambda v: v[1]) if vals else None
    # The log can run past the last checkpoint (an attempt stopped between validations), so
    # the step of the checkpoint the model was taken from is said beside it.
    text = (f"`{run.name}`: {log.rows[-1]['step']} steps logged on `{Path(cfg['data']).name}`, "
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


def eval_block(d: Path, title: str, prefix: str, img: Path) -> list[str]:
    md = (d / "table.md").read_text()
    report = json.loads((d / "report.json").read_text())
    out = [f"### {title} ({report['dataset']['segments']} segments)", "", md.split("\n")[2], "",
           section(md, "Accuracy (Table 2 layout)") or "", "",
           "Prediction frames 11..20, with 95 % bootstrap intervals over segments:", "",
           *derived_table(report), "", "95 % bootstrap intervals of the Table 2 values:", "",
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-table results", description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=Path, default=Path("/work/ogm_runs"))
    ap.add_argument("--out", type=Path, default=Path("docs/results.md"))
    ap.add_argument("--img", type=Path, default=Path("docs/img/results"))
    ap.add_argument("--discussion", type=Path, default=Path("docs/results_discussion.md"))
    ap.add_argument("--default-runs", nargs="+",
                    default=["p256_skip2400", "p256_skip2400_dyn03", "U_stream_cvprior", "X1_adv"])
    ap.add_argument("--ed-runs", nargs="+", default=["p256_edbase2400", "p256_edbase2400_rl"])
    ap.add_argument("--realtime-runs", nargs="+", default=["sk_d2_diff1_s0", "rt_skip_dyn03",
                                                           "Urt_stream_cvprior128", "Wa_rt_advected"])
    args = ap.parse_args(argv)
    runs = args.runs
    args.img.mkdir(parents=True, exist_ok=True)
    previous = args.out.read_text() if args.out.is_file() else ""
    out = ["# Results: the shipped models", "",
           "Generated by `ogm-table results` from the outputs of "
           "`recipes/prepare_training_data.sh`, the training runs and "
           "`recipes/evaluate_results.sh`; every figure below is measured, on the 2-core CPU "
           "development machine. Measures, pooling and intervals: `evaluation/metrics.py` "
           "and the README. The first models' results (simulator version 1, the twelve at reduced "
           "scale) are archived in `docs/results_v1.md`.", "",
           "## Training", "", "Each model's stages, in order (the model cards in `docs/models/` "
           "have the commands):", ""]
    for label, names in (
            ("`default` (Diff.2 Ext2, skip learner, 256 x 256, the paper's widths)", args.default_runs),
            ("ED Base at the same size and budget (not shipped)", args.ed_runs),
            ("`realtime` (Diff.2 Ext2, skip learner, 128 x 128, narrower)", args.realtime_runs)):
        stages = [stage_summary(runs / n) if (runs / n / "train_log.csv").is_file() else
                  kept_summary(previous, Path(n).name) for n in names]
        out.append(f"- {label}: " + STAGE_SEPARATOR.join(stages) + ".")
    out += ["", "## The shipped models on the paper's grid (256 x 256 cells of 0.2 m)", "",
            "`realtime` runs on the same scans gridded at 128 x 128 of 0.4 m (`test128`, "
            "`kitti128`: the same segments) and each of its cells' probabilities is given to the "
            "four cells it covers (`ogm-eval --coarse`), so all rows are scored on one grid. Its "
            "compensation is on its own grid and is scored in the next section.", ""]
    for dataset, title in SETS:
        d = runs / f"eval_shipped_{dataset}"
        if (d / "table.md").is_file():
            out += eval_block(d, title, f"shipped_{dataset}", args.img)
    out += ["## The real-time profile on its own grid (128 x 128 cells of 0.4 m)", ""]
    for dataset, title in OWN_SETS:
        d = runs / f"eval_realtime_{dataset}"
        if (d / "table.md").is_file():
            out += eval_block(d, title, f"realtime_{dataset}", args.img)
    if args.discussion.is_file():
        out += [args.discussion.read_text().strip(), ""]
    args.out.write_text("\n".join(out))
    print(f"wrote {args.out}")
    return 0
