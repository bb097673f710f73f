"""Health of a running stitcher, judged over a recent window (diagnostic_updater's levels, ROS-free).

WARN when the output rate falls below `min_rate_fraction` of the input rate, more than
`max_drop_percent` of the window's groups were dropped, the median latency exceeds
`max_median_latency_s`, a camera is absent, or input images were rejected; ERROR when input
arrives but nothing was output for `stall_s`. The counts are cumulative; the window keeps samples
of them, so a drop at start-up does not hold the level at WARN for the rest of the run.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels


@dataclass(frozen=True)
class HealthThresholds:
    min_rate_fraction: float = 0.95
    max_drop_percent: float = 1.0
    max_median_latency_s: float = 0.1
    stall_s: float = 1.0


@dataclass
class HealthWindow:
    """Samples of the cumulative counters; `judge` compares the newest with the oldest within `span_s`."""

    span_s: float = 5.0
    samples: deque = field(default_factory=deque)  # (time s, input groups, dropped, outputs, rejected images)

    def add(self, now: float, inputs: int, dropped: int, outputs: int, rejected: int) -> None:
        self.samples.append((now, inputs, dropped, outputs, rejected))
        while len(self.samples) > 2 and now - self.samples[1][0] >= self.span_s:
            self.samples.popleft()

    def rates(self) -> tuple[float, float, float, int]:
        """(input Hz, output Hz, drop %, rejected images) over the window; zeros before two samples."""
        if len(self.samples) < 2:
            return 0.0, 0.0, 0.0, 0
        (t0, i0, d0, o0, r0), (t1, i1, d1, o1, r1) = self.samples[0], self.samples[-1]
        span = max(t1 - t0, 1e-9)
        return (i1 - i0) / span, (o1 - o0) / span, 100.0 * (d1 - d0) / (i1 - i0) if i1 > i0 else 0.0, r1 - r0


def judge(input_hz: float, output_hz: float, drop_percent: float, median_latency_s: float, absent: list[int],
          rejected: int, since_output_s: float, since_input_s: float, th: HealthThresholds) -> tuple[int, list[str]]:
    """(level, problems) of one diagnostics period. `since_*` are the seconds since the last output
    and the last input group (inf when there was none)."""
    if since_input_s < th.stall_s and since_output_s >= th.stall_s:
        return ERROR, [f'no output for {min(since_output_s, 1e6):.1f} s while input arrives']
    problems = []
    if input_hz > 0 and output_hz < th.min_rate_fraction * input_hz:
        problems.append(f'output {output_hz:.2f} Hz < {100 * th.min_rate_fraction:.0f} % of input {input_hz:.2f} Hz')
    if drop_percent > th.max_drop_percent:
        problems.append(f'{drop_percent:.1f} % of groups dropped')
    if median_latency_s == median_latency_s and median_latency_s > th.max_median_latency_s:
        problems.append(f'median latency {1e3 * median_latency_s:.0f} ms > {1e3 * th.max_median_latency_s:.0f} ms')
    if absent:
        problems.append(f'cameras {",".join(str(c) for c in absent)} absent (degraded ERP)')
    if rejected:
        problems.append(f'{rejected} input images rejected')
    return (WARN if problems else OK), problems
