"""Evaluation tooling: the paper's metrics with bootstrap intervals, the non-learned baselines,
forecast images, forecast bags for ROS 2 / Foxglove, and the ``ogm-predict`` replay of a drive
through the runtime.

Built on the runtime core and the data tooling; the runtime core never imports this package.
"""
