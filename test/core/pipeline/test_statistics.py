"""The one percentile code (core.pipeline.statistics) against numpy and on empty input."""
import math

import numpy as np
import pytest

from openpano_ros.core.pipeline.statistics import median_p95, percentile


def test_percentiles_match_numpy_and_are_nan_without_values():
    values = [0.03, 0.01, 0.02, 0.5]
    assert percentile(values, 50) == np.median(values)
    assert median_p95(values, 1e3) == pytest.approx((1e3 * np.median(values), 1e3 * np.percentile(values, 95)))
    assert median_p95(np.array([0.2]), 1e3) == (200.0, 200.0)
    assert all(math.isnan(v) for v in (percentile([], 50), *median_p95([])))
