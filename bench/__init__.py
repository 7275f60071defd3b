"""Benchmarks a user runs (``ogm-bench``): what the runtime, a stream, the work outside the
networks, a precision, the service and training cost on this machine. Each prints its figures
and the CPU's features; none is a test. Not part of the runtime image.

Importing the package loads none of its modules.

What callers use, by module:

* :mod:`.cli`: ``main``, the ``ogm-bench`` command, one subcommand per module below;
* :mod:`.runtime`: per-step and per-scan latency by backend and precision, with the roofline
  (``random_export``: a random-weight export of a given size);
* :mod:`.profile`: per-operator time of each graph from the backend's own profiler;
* :mod:`.rollout`: milliseconds per predicted frame of the exact rollout (Table 2's t/f);
* :mod:`.stream`: per-push latency of one stream fed at a sensor's rate;
* :mod:`.preprocess`: everything a scan costs outside the networks, on one core;
* :mod:`.stages`: a streaming push outside the networks stage by stage (``preprocess --stages``);
* :mod:`.precision`: what a precision costs in accuracy against fp32;
* :mod:`.serve`: a bounded load test or soak of ``ogm-serve``;
* :mod:`.memory`: where a stream's memory goes, under one allocator setting;
* :mod:`.train`: training throughput of ``ogm-train`` settings side by side;
* :mod:`.graph_cost`, :mod:`.roofline`: what a graph costs and what this CPU can do.
"""

__all__ = ["cli", "graph_cost", "memory", "precision", "preprocess", "profile", "rollout",
           "roofline", "runtime", "serve", "stages", "stream", "train"]
