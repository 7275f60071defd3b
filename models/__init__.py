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
  ``ogm-table``, ``ogm-eval`` and ``ogm-calibrate`` commands (``main``), with ``TrainConfig``,
  ``EvalConfig``;
* :mod:`.figures`, :mod:`.diagnose`: evaluation figures and the compensation diagnosis.
"""

__all__ = ["calibrate", "checkpoint", "config", "dataset", "diagnose", "evaluate", "figures",
           "layers", "losses", "nets", "rollout", "streaming", "table", "train"]
