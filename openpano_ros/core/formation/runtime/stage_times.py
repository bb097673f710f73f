"""Per-stage wall times of renders, kept for the last renders (ROS-free; a few perf_counter calls
per stage, negligible against a render).

A render is `begin()` ... `end()`; `stage(name)` times one sequential piece of it on the render
thread (these top-level stages cover the render, so they sum to its total up to the bookkeeping
between them). A name with a dot (`seams.cost`) is a detail: time summed over the render threads
inside a parallel top-level stage (`seams`), so details may add up to more than their stage.
Stages timed before `begin` (the acceptance of a job result on the render thread) go to the next
render; `add_to_last` adds a stage the caller timed after the render (input conversion, publish).
Estimation jobs report their CPU time per update with `job`.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

WINDOW = 600  # renders (and job updates per kind) kept: 30 s at 20 Hz


OUTSIDE_RENDER = ('input', 'publish')  # stages timed by the caller around the render (add_to_last)


def is_detail(name: str) -> bool:
    return '.' in name


def stage_sum(record: dict[str, float]) -> float:
    """Sum of a record's top-level render stages (what should add up to its 'total')."""
    return sum(v for k, v in record.items() if not is_detail(k) and k != 'total' and k not in OUTSIDE_RENDER)


class StageTimes:
    """Stage seconds of the last `window` renders; thread-safe `add` (render threads add details)."""

    def __init__(self, window: int = WINDOW) -> None:
        self._history: deque[dict[str, float]] = deque(maxlen=window)
        self._jobs: dict[str, deque[float]] = {}
        self._window = window
        self._lock = threading.Lock()
        self._pending: dict[str, float] = {}
        self._current: dict[str, float] | None = None
        self._started = 0.0

    def begin(self) -> None:
        """Start a render's record (stages timed since the last `end` are carried into it)."""
        with self._lock:
            self._current, self._pending = self._pending, {}
            self._started = time.perf_counter() - sum(v for k, v in self._current.items() if not is_detail(k))

    def end(self) -> float:
        """Close the render's record; returns its total seconds (carried stages included)."""
        with self._lock:
            record, self._current = self._current, None
            if record is None:
                return 0.0
            record['total'] = time.perf_counter() - self._started
            self._history.append(record)
            return record['total']

    def add(self, name: str, seconds: float) -> None:
        with self._lock:
            target = self._current if self._current is not None else self._pending
            target[name] = target.get(name, 0.0) + seconds

    def add_to_last(self, name: str, seconds: float) -> None:
        """Add a stage timed outside the render (not part of its total) to the last record."""
        with self._lock:
            if self._history:
                record = self._history[-1]
                record[name] = record.get(name, 0.0) + seconds

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - start)

    def job(self, kind: str, cpu_seconds: float) -> None:
        """CPU seconds of one estimation update of `kind` (radius, exposure)."""
        if cpu_seconds == cpu_seconds:  # NaN: not measured
            with self._lock:
                self._jobs.setdefault(kind, deque(maxlen=self._window)).append(cpu_seconds)

    def records(self) -> list[dict[str, float]]:
        with self._lock:
            return [dict(r) for r in self._history]

    def summary(self) -> dict[str, tuple[float, float]]:
        """Per stage (and `job.<kind>`) the median and P95 in ms over the kept renders; a stage
        missing from a render counts 0 there (margin strips are warped only when needed)."""
        with self._lock:
            history = list(self._history)
            jobs = {kind: list(values) for kind, values in self._jobs.items()}
        out: dict[str, tuple[float, float]] = {}
        names = sorted({name for record in history for name in record}, key=stage_order)
        for name in names:
            values = np.array([record.get(name, 0.0) for record in history]) * 1e3
            out[name] = (float(np.median(values)), float(np.percentile(values, 95)))
        for kind, values in sorted(jobs.items()):
            out[f'job.{kind}'] = (float(np.median(values)) * 1e3, float(np.percentile(values, 95)) * 1e3)
        return out


STAGE_ORDER = ('input', 'accept', 'warp', 'gains', 'mesh', 'seams', 'margin_strips', 'low_band', 'fusion', 'blend',
               'total', 'publish')


def stage_order(name: str) -> tuple[int, str]:
    top = name.split('.')[0]
    return (STAGE_ORDER.index(top) if top in STAGE_ORDER else len(STAGE_ORDER), name)


def format_breakdown(summary: dict[str, tuple[float, float]], indent: str = '  ') -> list[str]:
    """Table lines `stage  median  p95` (details indented under their stage)."""
    lines = [f'{indent}{"stage":24s} {"median ms":>10s} {"p95 ms":>8s}']
    for name, (median, p95) in summary.items():
        label = f'  {name}' if is_detail(name) and not name.startswith('job.') else name
        lines.append(f'{indent}{label:24s} {median:10.2f} {p95:8.2f}')
    return lines
