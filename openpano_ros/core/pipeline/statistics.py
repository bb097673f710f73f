"""What a stitcher delivered over a window (ROS-free): the drop, rate and latency-percentile arithmetic
of the node's diagnostics, bench, bench-nodes, the soak slices, the evaluation and replay reports."""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import overload

import numpy as np


def percentile(values: Iterable[float], q: float) -> float:
    """The `q`-th percentile of `values` (NaN where there are none)."""
    array = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, float)
    return float(np.percentile(array, q)) if array.size else float('nan')


def median_p95(values: Iterable[float], scale: float = 1.0) -> tuple[float, float]:
    """Median and 95th percentile of `values` times `scale` (1e3: seconds to ms); NaN where empty."""
    array = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, float) * scale
    return percentile(array, 50), percentile(array, 95)


@overload
def rate_hz(times: Sequence[float], default: float = math.nan) -> float: ...


@overload
def rate_hz(times: Sequence[float], default: None) -> float | None: ...


def rate_hz(times: Sequence[float], default: float | None = math.nan) -> float | None:
    """Events per second over the span of `times` (n - 1 intervals); `default` with fewer than two or no span."""
    if len(times) < 2 or times[-1] <= times[0]:
        return default
    return (len(times) - 1) / (times[-1] - times[0])


@dataclass(frozen=True)
class OutputStatistics:
    """`groups` offered to a stitcher over a window, `outputs` of them rendered, and the latencies of
    those (seconds)."""

    groups: int
    outputs: int
    latencies_s: Sequence[float] = ()

    @property
    def dropped(self) -> int:
        return self.groups - self.outputs

    @property
    def drop_percent(self) -> float:
        """Groups without an ERP, % of those offered (NaN without any)."""
        return 100.0 * self.dropped / self.groups if self.groups else math.nan

    def latency_ms(self) -> tuple[float, float]:
        """Median and P95 latency (ms); NaN without outputs."""
        return median_p95(self.latencies_s, 1e3)
