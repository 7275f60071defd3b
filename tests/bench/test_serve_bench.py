"""ogm-bench serve's figures: the soak's RSS slope and --find-rate's verdict on a step."""

from __future__ import annotations

import pytest

from ogm_bench.serve import RateStep, build_parser, rss_slope


def test_the_rss_slope_is_the_least_squares_line_after_the_warm_up():
    # Flat at 100 MB, then, from t = 300 s, 0.5 MB a minute with a +-0.2 MB wobble.
    samples = [(t, 100.0) for t in range(0, 300, 10)]
    samples += [(t, 100.0 + 0.5 * (t - 300) / 60 + (0.2 if t % 20 else -0.2))
                for t in range(300, 1800, 10)]
    assert rss_slope(samples, 300) == pytest.approx(0.5, abs=0.01)
    assert rss_slope(samples, 0) < 0.49           # the flat start pulls the line down
    assert rss_slope(samples[:30], 0) == pytest.approx(0.0, abs=1e-9)
    assert rss_slope(samples, 1795) is None       # one sample is no line


@pytest.mark.parametrize("requests,errors,p95_ms,sustained", [
    (240, 0, 200.0, True),      # 4 req/s for 60 s, answers well inside the 500 ms period
    (236, 0, 200.0, True),      # 98.3 % of the target
    (230, 0, 200.0, False),     # 95.8 %: the clients fell behind
    (240, 1, 200.0, False),     # an error
    (240, 0, 500.0, False),     # p95 at the period: the next scan waits
    (240, 0, float("nan"), False),   # no answer at all
])
def test_a_step_is_sustained_only_at_its_rate_without_errors_within_the_period(
        requests, errors, p95_ms, sustained):
    step = RateStep(streams=2, rate=2.0, seconds=60.0, requests=requests, errors=errors,
                    p50_ms=100.0, p95_ms=p95_ms)
    assert step.target == 4.0 and step.period_ms == 500.0
    assert step.sustained is sustained
    assert ("NOT sustained" in step.line()) is not sustained


def test_find_rate_options():
    args = build_parser().parse_args(["--find-rate", "--rates", "3,4.5, 6"])
    assert args.find_rate and args.rates == (3.0, 4.5, 6.0) and args.step_minutes == 1.5
    for bad in ("3,x", "0,2", "2,11", ""):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["--rates", bad])
