"""Export (PyTorch and ONNX): checkpoints -> the export directories the runtime loads.

Importing the package loads none of its modules, so it does not import torch or onnx.

What callers use, by module:

* :mod:`.export`: ``export_checkpoint`` and ``main``, the ``ogm-export`` command (graphs from
  the step modules of :mod:`.wrappers`);
* :mod:`.metadata`: ``build_metadata``, ``ExportError``;
* :mod:`.parity`: ``parity`` (PyTorch eager against a runtime backend);
* :mod:`.quantize`: ``quantize_export`` (an int8 variant);
* :mod:`.torch_backend`: ``TorchBackend``, the runtime's ``torch`` backend (entry point
  ``ogm_infer.backends``);
* :mod:`.graph_cost`, :mod:`.roofline`: what a graph costs and what this CPU can do.
"""

__all__ = ["export", "graph_cost", "metadata", "parity", "quantize", "roofline",
           "torch_backend", "wrappers"]
