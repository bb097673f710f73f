"""Latency statistics of a stitcher's outputs (ROS-free): the one percentile code of the node's
diagnostics, bench, bench-nodes, the soak slices and the evaluation report."""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np


def percentile(values: Iterable[float], q: float) -> float:
    """The `q`-th percentile of `values` (NaN where there are none)."""
    array = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, float)
    return float(np.percentile(array, q)) if array.size else float('nan')


def median_p95(values: Iterable[float], scale: float = 1.0) -> tuple[float, float]:
    """Median and 95th percentile of `values` times `scale` (1e3: seconds to ms); NaN where empty."""
    array = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, float) * scale
    return percentile(array, 50), percentile(array, 95)
