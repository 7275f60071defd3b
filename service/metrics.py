"""Prometheus metrics of one service instance, in its own registry (no process-global state, so
several apps in one process, as in tests, do not collide)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client import CONTENT_TYPE_LATEST

# Loopback pushes of a KITTI scan take ~10 ms to ~1 s depending on the model, so buckets span both.
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
# Steps per scan: 1 (observe only), tau_p (streaming), tau_i + tau_p - 1 (exact).
STEP_BUCKETS = (0, 1, 5, 10, 12, 15, 19, 25, 40)


class ServiceMetrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.request_latency = Histogram(
            "ogm_http_request_duration_seconds", "HTTP request latency, by route template",
            ("method", "route", "status"), buckets=LATENCY_BUCKETS, registry=r)
        self.inference_time = Histogram(
            "ogm_inference_duration_seconds",
            "Runtime time per executed scan batch (observe skipped scans + forecast the latest)",
            ("model", "mode"), buckets=LATENCY_BUCKETS, registry=r)
        self.queue_wait = Histogram(
            "ogm_queue_wait_seconds", "Time a scan waits between acceptance and inference start",
            buckets=LATENCY_BUCKETS, registry=r)
        self.active_streams = Gauge("ogm_active_streams", "Open streams", registry=r)
        self.queued_scans = Gauge("ogm_queued_scans", "Scans accepted and not yet observed",
                                  registry=r)
        self.rejected = Counter("ogm_rejected_requests_total",
                                "Requests answered with a 4xx/5xx, by reason", ("reason",),
                                registry=r)
        self.scans = Counter("ogm_scans_total",
                             "Scans observed, by outcome (forecast | warming_up | superseded | "
                             "stale)", ("outcome",), registry=r)
        self.aborted = Counter("ogm_client_aborts_total",
                               "Requests whose client went away before its body was complete "
                               "(status 499 in the latency histogram, not an error)", registry=r)
        self.expired = Counter("ogm_streams_expired_total", "Streams closed by the idle TTL",
                               registry=r)
        self.steps = Histogram(
            "ogm_steps_per_scan", "Network steps a scan ran on the inference thread (where the "
            "re-anchor worker ran its own: where=background), by mode", ("mode", "where"),
            buckets=STEP_BUCKETS, registry=r)

    def render(self) -> bytes:
        return generate_latest(self.registry)
