"""The training side (PyTorch): the paper's networks, their training, evaluation and
calibration.

Importing the package loads none of its modules, so it does not import torch.

What callers use, by module:

* :mod:`.config`: ``ModelConfig`` (which network, how wide);
* :mod:`.nets`: ``build_model``, ``OGMNet``, ``DiffNet`` (built from :mod:`.layers`);
* :mod:`.checkpoint`: ``save_checkpoint``, ``load_checkpoint``, ``Checkpoint``, ``CheckpointError``;
* :mod:`.dataset`: ``open_dataset``, ``open_stream_dataset`` (prepared data as torch datasets);
* :mod:`.rollout`, :mod:`.streaming`: ``rollout``, ``streaming_rollout`` (a model over a
  segment, or over a stream as the runtime's streaming mode runs it);
* :mod:`.losses`: ``LossConfig``, ``ogm_loss``;
* :mod:`.train`, :mod:`.table`, :mod:`.evaluate`, :mod:`.calibrate`: the ``ogm-train``,
  ``ogm-table``, ``ogm-eval`` and ``ogm-calibrate`` commands (``main``), with ``EvalConfig``;
  :mod:`.streaming_offset`: ``ogm-calibrate streaming``, a rolling export's streaming offset;
  :mod:`.results_page`, :mod:`.head_to_head`, :mod:`.training_curves`, :mod:`.setups_table`:
  ``ogm-table results``, ``ogm-table head-to-head``, ``ogm-table curves`` and ``ogm-table
  setups`` (``main``);
* :mod:`.train_config`, :mod:`.options`: ``TrainConfig`` and its options, each declared once;
  :mod:`.run_file`, :mod:`.recipe`: run files (TOML / JSON) and the recipes under ``recipes/``;
  :mod:`.train_data`, :mod:`.train_restore`, :mod:`.train_loop`: a run's data, its restore and
  its loop; :mod:`.train_order`, :mod:`.train_state`: the epoch order and the position and
  generator states an exact resume goes on from; :mod:`.train_log`, :mod:`.batch_loss`,
  :mod:`.distributed`, :mod:`.retired`, :mod:`.cli_errors`: what they share;
* :mod:`.figures`: evaluation figures.
"""

__all__ = ["batch_loss", "calibrate", "checkpoint", "cli_errors", "config", "dataset",
           "distributed", "evaluate", "figures", "head_to_head", "layers", "losses", "nets",
           "options", "recipe", "results_page", "retired", "rollout", "run_file", "setups_table",
           "streaming", "streaming_offset", "table", "train", "train_config", "train_data",
           "train_log", "train_loop", "train_order", "train_restore", "train_state",
           "training_curves"]
