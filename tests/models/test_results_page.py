"""ogm-table results' training section: a stage whose run folder is gone keeps the summary
the results file it replaces gave it, written when its log was there."""

from ogm_models import results_page


PREVIOUS = (
    "- `default` (...): `seg`: 2400 steps logged on `train256`, 62 min over 3 attempts, best "
    "validation loss 0.7070 at step 2200 (the checkpoint used); then `stream`: 80 steps logged on "
    "`train_streams256`, 31 min, best validation loss 1.0968 at step 40 (the checkpoint used).\n"
    "- ED Base: `old`: its log was not kept (the model card has its command and figures).\n")


def test_a_gone_stage_keeps_the_summary_the_replaced_file_gave_it():
    assert results_page.kept_summary(PREVIOUS, "seg") == (
        "`seg`: 2400 steps logged on `train256`, 62 min over 3 attempts, best validation loss "
        "0.7070 at step 2200 (the checkpoint used)")
    # The last stage of a line ends at the line's full stop, not at the next stage's.
    assert results_page.kept_summary(PREVIOUS, "stream").endswith("at step 40 (the checkpoint used)")


def test_a_stage_no_file_summarised_is_named_not_dropped_or_invented():
    fallback = "its log was not kept (the model card has its command and figures)"
    assert results_page.kept_summary(PREVIOUS, "never_seen") == f"`never_seen`: {fallback}"
    assert results_page.kept_summary(PREVIOUS, "old") == f"`old`: {fallback}"
    assert results_page.kept_summary("", "seg") == f"`seg`: {fallback}"
