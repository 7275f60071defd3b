"""Export (PyTorch and ONNX): checkpoints -> the export directories the runtime loads.

Importing the package loads none of its modules, so it does not import torch or onnx.

What callers use, by module:

* :mod:`.export`: ``export_checkpoint`` and ``main``, the ``ogm-export`` command (graphs from
  the step modules of :mod:`.wrappers`);
* :mod:`.metadata`: ``build_metadata``, ``ExportError``;
* :mod:`.parity`: ``parity`` (PyTorch eager against a runtime backend);
* :mod:`.quantize`: ``quantize_export`` (an int8 variant);
* :mod:`.torch_backend`: ``TorchBackend``, the runtime's ``torch`` backend (entry point
  ``ogm_infer.backends``).
"""

__all__ = ["export", "metadata", "parity", "quantize", "torch_backend", "wrappers"]
