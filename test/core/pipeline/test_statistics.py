"""Window statistics (core.pipeline.statistics): percentiles against numpy, drops, rates, empty input."""
import math

import numpy as np
import pytest

from openpano_ros.core.pipeline.statistics import OutputStatistics, median_p95, percentile, rate_hz


def test_percentiles_match_numpy_and_are_nan_without_values():
    values = [0.03, 0.01, 0.02, 0.5]
    assert percentile(values, 50) == np.median(values)
    assert median_p95(values, 1e3) == pytest.approx((1e3 * np.median(values), 1e3 * np.percentile(values, 95)))
    assert median_p95(np.array([0.2]), 1e3) == (200.0, 200.0)
    assert all(math.isnan(v) for v in (percentile([], 50), *median_p95([])))


def test_output_statistics_count_drops_and_latencies_of_a_window():
    window = OutputStatistics(groups=8, outputs=6, latencies_s=[0.030, 0.020, 0.040, 0.025, 0.035, 0.100])
    assert (window.dropped, window.drop_percent) == (2, 25.0)
    median, p95 = window.latency_ms()
    assert median == pytest.approx(32.5) and p95 == pytest.approx(np.percentile([30, 20, 40, 25, 35, 100], 95))
    empty = OutputStatistics(0, 0)
    assert math.isnan(empty.drop_percent) and all(math.isnan(v) for v in empty.latency_ms())


def test_rates_count_intervals_over_the_span():
    assert rate_hz([10.0, 10.5, 11.0, 12.0]) == pytest.approx(1.5)  # 3 intervals in 2 s
    assert math.isnan(rate_hz([1.0])) and rate_hz([], default=None) is None and rate_hz([2.0, 2.0], default=0.0) == 0.0
