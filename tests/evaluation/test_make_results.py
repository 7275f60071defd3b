"""scripts/make_results.py's training section: a stage whose run folder is gone keeps the summary
the results file it replaces gave it, written when its log was there."""

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "make_results.py"


def _load():
    spec = importlib.util.spec_from_file_location("make_results", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


PREVIOUS = (
    "- `default` (...): `seg`: 2400 steps logged on `train256`, 62 min over 3 attempts, best "
    "validation loss 0.7070 at step 2200 (the checkpoint used); then `stream`: 80 steps logged on "
    "`train_streams256`, 31 min, best validation loss 1.0968 at step 40 (the checkpoint used).\n"
    "- ED Base: `old`: its log was not kept (the model card has its command and figures).\n")


def test_a_gone_stage_keeps_the_summary_the_replaced_file_gave_it():
    mr = _load()
    assert mr.kept_summary(PREVIOUS, "seg") == (
        "`seg`: 2400 steps logged on `train256`, 62 min over 3 attempts, best validation loss "
        "0.7070 at step 2200 (the checkpoint used)")
    # The last stage of a line ends at the line's full stop, not at the next stage's.
    assert mr.kept_summary(PREVIOUS, "stream").endswith("at step 40 (the checkpoint used)")


def test_a_stage_no_file_summarised_is_named_not_dropped_or_invented():
    mr = _load()
    fallback = "its log was not kept (the model card has its command and figures)"
    assert mr.kept_summary(PREVIOUS, "never_seen") == f"`never_seen`: {fallback}"
    assert mr.kept_summary(PREVIOUS, "old") == f"`old`: {fallback}"
    assert mr.kept_summary("", "seg") == f"`seg`: {fallback}"
