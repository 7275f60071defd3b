"""ogm-table results: each model's stages from its recipe, summarised from their logs; a stage
whose run folder is gone keeps the summary the results file it replaces gave it."""

import json
from pathlib import Path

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


def test_every_stage_of_the_recipe_is_listed_under_its_model_even_without_its_run(tmp_path,
                                                                                  monkeypatch):
    """On a machine without the run folders (they live outside git) each model still lists
    every stage of its recipe, in order, named by model and stage."""
    recipes = Path(__file__).resolve().parents[2] / "recipes" / "edition2"
    monkeypatch.chdir(tmp_path)   # the stages' run folders are relative: absent here
    lines = results_page.training_lines(recipes, "")
    assert [line.split(":")[0] for line in lines] == [f"- {label}" for _, label in
                                                      results_page.MODELS]
    assert "`default/01-segment`" in lines[0] and "`default/02-stream`" in lines[0]
    assert lines[0].index("01-segment") < lines[0].index("02-stream")
    assert "`ed-base/01-segment`" in lines[2]


def test_a_stage_with_its_run_folder_is_summarised_from_its_log(tmp_path, monkeypatch):
    run = tmp_path / "ogm_runs2" / "realtime" / "01-segment"
    run.mkdir(parents=True)
    (run / "train_config.json").write_text(json.dumps({"data": "ogm_data2/train128"}))
    (run / "train_log.csv").write_text(
        "step,epoch,lr,loss,val_loss,elapsed_s\n"
        "100,0,0.001,1.0,0.90,60.0\n200,0,0.001,0.8,0.85,120.0\n300,1,0.001,0.7,0.87,180.0\n")
    recipes = Path(__file__).resolve().parents[2] / "recipes" / "edition2"
    monkeypatch.chdir(tmp_path)
    [line] = [x for x in results_page.training_lines(recipes, "") if x.startswith("- `realtime`")]
    assert ("`realtime/01-segment`: 300 steps logged on `train128`, 3 min, best validation "
            "loss 0.8500 at step 200 (the checkpoint used)") in line
    assert f"`realtime/02-stream`: {results_page.LOG_NOT_KEPT}" in line


def test_the_setups_are_the_ones_evaluate_sh_scores_in_its_order():
    script = (Path(__file__).resolve().parents[2] / "recipes" / "edition2" /
              "evaluate.sh").read_text()
    names = [name for name, _ in results_page.setups(list(results_page.PRESETS))]
    assert names[-4:] == ["mixed", "kitti64", "kitti32", "kitti16"]
    assert "hdl64e hdl32e vlp16 vlp32c os1-64 os1-128" in script
    assert names[:6] == "hdl64e hdl32e vlp16 vlp32c os1-64 os1-128".split()
