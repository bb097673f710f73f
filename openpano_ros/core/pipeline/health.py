"""Health of a running stitcher, judged over a recent window (diagnostic_updater's levels, ROS-free).

WARN when the output rate falls below `min_rate_fraction` of the input rate, more than
`max_drop_percent` of the window's groups were dropped, the median latency exceeds
`max_median_latency_s`, a camera is absent, input images were rejected, or state jobs are starved
(`JobAges`: one is waiting and none finished for `state_stale_s`); ERROR when images arrive but no
ERP was published for `stall_s`, with the reason: every image rejected, no complete group,
rendering stalled, or the node itself stalled (a judgement overdue by `stall_s`: its process was
stopped, as by SIGSTOP, or starved, so it could not say so while it lasted). The counts are
cumulative; the window keeps samples of them, so a drop at start-up does not hold the level at WARN
for the rest of the run.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels


@dataclass(frozen=True)
class HealthThresholds:
    min_rate_fraction: float = 0.95
    max_drop_percent: float = 1.0
    max_median_latency_s: float = 0.1
    stall_s: float = 1.0
    state_stale_s: float = 10.0


@dataclass(frozen=True)
class Since:
    """Seconds since the last published ERP, arriving image, accepted image and complete group
    (inf: never), and how long the node itself did not run before this judgement (its periodic
    diagnostics overdue by that much: the process was stopped or starved)."""

    output_s: float
    image_s: float
    accepted_s: float
    group_s: float
    paused_s: float = 0.0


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


class JobAges:
    """When each state job kind last finished, followed from the scheduler's cumulative counters
    (accepted per kind, failed) sampled once per diagnostics period."""

    def __init__(self, now: float) -> None:
        self.started = now
        self.counts: dict[str, int] = {}
        self.failed = 0
        self.last: dict[str, float] = {}  # kind -> time of its last accepted result
        self.last_finish = now  # any job accepted or failed (start-up counts as a finish)

    def update(self, now: float, accepted_by_kind: Mapping[str, int], failed: int) -> None:
        for kind, count in accepted_by_kind.items():
            if count != self.counts.get(kind, 0):
                self.last[kind] = self.last_finish = now
            self.counts[kind] = count
        if failed != self.failed:
            self.failed, self.last_finish = failed, now

    def ages(self, now: float) -> dict[str, float]:
        """Seconds since each kind's last update (inf: none since start)."""
        return {kind: now - self.last[kind] if kind in self.last else math.inf for kind in self.counts}

    def stale(self, now: float, waiting: bool, stale_s: float) -> str:
        """The WARN text when a job is `waiting` and none finished for `stale_s`, else ''."""
        idle = now - self.last_finish
        if not waiting or idle < stale_s:
            return ''
        ages = ', '.join(f'{kind} {age:.1f} s' if age < math.inf else f'{kind} never'
                         for kind, age in self.ages(now).items())
        return f'state jobs starved: none finished for {idle:.1f} s (last update: {ages})'


def judge(input_hz: float, output_hz: float, drop_percent: float, median_latency_s: float, absent: list[int],
          rejected: int, since: Since, th: HealthThresholds, silent: Sequence[int] = (),
          stale: str = '') -> tuple[int, list[str]]:
    """(level, problems) of one diagnostics period. `silent` are the cameras with no accepted image
    for `stall_s`, `stale` the JobAges text."""
    if since.paused_s >= th.stall_s and since.image_s - since.paused_s < th.stall_s:
        return ERROR, [f'no ERP for {since.paused_s:.1f} s while images arrived: the node stalled (its process '
                       'stopped or starved; no diagnostics either)']
    if since.image_s < th.stall_s and since.output_s >= th.stall_s:
        if since.accepted_s >= th.stall_s:
            reason = f'every image rejected ({rejected} in the window)'
        elif since.group_s >= th.stall_s:
            reason = 'no complete group' + (f" (no image accepted from cameras {','.join(map(str, silent))})"
                                            if silent else '')
        else:
            reason = 'rendering stalled (groups complete, none rendered)'
        return ERROR, [f'no ERP for {since.output_s:.1f} s while images arrive: {reason}']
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
    if stale:
        problems.append(stale)
    return (WARN if problems else OK), problems
