"""Evaluation tooling: the paper's measures, the non-learned baselines, forecast pictures and
bags, and the ``ogm-predict`` replay of a drive through the runtime.

Built on the runtime core and the data tooling; the runtime core never imports this package.
Importing the package loads none of its modules.

What callers use, by module:

* :mod:`.metrics`: ``MetricsConfig``, ``evaluate_predictions``, ``summarize``,
  ``compensation_counts``, ``bootstrap`` (pooled measures with bootstrap intervals);
* :mod:`.baselines`: ``persistence``, ``constant_velocity``;
* :mod:`.forecast_images`: ``ForecastPicture``, ``write_forecast_images``;
* :mod:`.forecast_bag`: ``ForecastBagWriter`` (forecasts as an MCAP bag for Foxglove),
  ``top_view``;
* :mod:`.replay`: ``replay``, ``demo_drive`` and ``main``, the ``ogm-predict`` command;
* :mod:`.modes`: ``main``, ``ogm-eval modes`` (an export's stream modes paired on the same
  scans), and the paired scoring ``ogm-bench precision`` shares (``run_drive``, ``pooled_row``);
* :mod:`.render_bag`: ``main``, ``python -m ogm_evaluation.render_bag`` (a forecast bag's top
  view as a PNG).
* :mod:`.rolling_frame`: ``FrameOffsets``, ``summarize_rolling_frame`` (``ogm-predict``'s %TP by
  streaming mode's rolling-frame heading offset).
* :mod:`.sensor_replay`: ``replay_stream`` (a drive pushed at its recorded times, latest wins:
  per-scan latency and deadline misses), ``replay_at_sensor_rate`` over any ``Pusher`` and
  ``Clock``.
"""

__all__ = ["baselines", "forecast_bag", "forecast_images", "metrics", "modes", "render_bag", "replay",
           "rolling_frame", "sensor_replay"]
