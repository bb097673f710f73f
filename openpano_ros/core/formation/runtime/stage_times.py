"""Per-stage wall and CPU times of renders, kept for the last renders (ROS-free; a few perf_counter
and process_time calls per stage, negligible against a render).

A render is `begin()` ... `end()`; `stage(name)` times one sequential piece of it on the render
thread (these top-level stages cover the render, so they sum to its total up to the bookkeeping
between them). A name with a dot (`seams.cost`) is a detail: time summed over the render threads
inside a parallel top-level stage (`seams`), so details may add up to more than their stage.
Stages timed before `begin` (the acceptance of a job result on the render thread) go to the next
render; `add_to_last` adds a stage the caller timed after the render (input conversion, publish).
Estimation jobs report their CPU time per update with `job`.

The CPU time of a top-level stage is the process's (time.process_time: the render thread and its
helper threads, and whatever else runs in the process meanwhile; job processes are not in it),
timed by `stage` or passed to `add` by a caller that timed it; a render's 'total' CPU always. A
detail has wall time only.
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


def _accumulate(record: dict[str, float], name: str, seconds: float) -> None:
    record[name] = record.get(name, 0.0) + seconds


class StageTimes:
    """Stage seconds of the last `window` renders; thread-safe `add` (render threads add details)."""

    def __init__(self, window: int = WINDOW) -> None:
        self._history: deque[tuple[dict[str, float], dict[str, float]]] = deque(maxlen=window)  # (wall, CPU)
        self._jobs: dict[str, deque[float]] = {}
        self._window = window
        self._lock = threading.Lock()
        self._pending: tuple[dict[str, float], dict[str, float]] = ({}, {})
        self._current: tuple[dict[str, float], dict[str, float]] | None = None
        self._started = self._cpu_started = 0.0

    def begin(self) -> None:
        """Start a render's record (stages timed since the last `end` are carried into it)."""
        with self._lock:
            self._current, self._pending = self._pending, ({}, {})
            wall, cpu = self._current
            # the wall clock around the CPU clock: a preemption at the process_time system call is
            # in the render's (or stage's) wall time, not between two stages
            self._started = time.perf_counter() - sum(v for k, v in wall.items() if not is_detail(k))
            self._cpu_started = time.process_time() - sum(cpu.values())

    def end(self) -> float:
        """Close the render's record; returns its total seconds (carried stages included)."""
        with self._lock:
            record, self._current = self._current, None
            if record is None:
                return 0.0
            record[1]['total'] = time.process_time() - self._cpu_started
            record[0]['total'] = time.perf_counter() - self._started
            self._history.append(record)
            return record[0]['total']

    def add(self, name: str, seconds: float, cpu_seconds: float | None = None) -> None:
        """Add `seconds` of wall time (and `cpu_seconds` of the process's CPU time, top-level stages) to `name`."""
        with self._lock:
            wall, cpu = self._current if self._current is not None else self._pending
            _accumulate(wall, name, seconds)
            if cpu_seconds is not None and not is_detail(name):
                _accumulate(cpu, name, cpu_seconds)

    def add_to_last(self, name: str, seconds: float, cpu_seconds: float | None = None) -> None:
        """Add a stage timed outside the render (not part of its total) to the last record."""
        with self._lock:
            if self._history:
                wall, cpu = self._history[-1]
                _accumulate(wall, name, seconds)
                if cpu_seconds is not None:
                    _accumulate(cpu, name, cpu_seconds)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start, cpu_start = time.perf_counter(), time.process_time()  # the wall clock around the CPU clock
        try:
            yield
        finally:
            cpu_s = time.process_time() - cpu_start
            self.add(name, time.perf_counter() - start, cpu_s)

    def job(self, kind: str, cpu_seconds: float) -> None:
        """CPU seconds of one estimation update of `kind` (radius, exposure)."""
        if cpu_seconds == cpu_seconds:  # NaN: not measured
            with self._lock:
                self._jobs.setdefault(kind, deque(maxlen=self._window)).append(cpu_seconds)

    def records(self) -> list[dict[str, float]]:
        """Per kept render, its stages' wall seconds."""
        with self._lock:
            return [dict(wall) for wall, _ in self._history]

    def cpu_records(self) -> list[dict[str, float]]:
        """Per kept render, the CPU seconds of its top-level stages timed with CPU, and its 'total'."""
        with self._lock:
            return [dict(cpu) for _, cpu in self._history]

    def summary(self) -> dict[str, tuple[float, float]]:
        """Per stage (and `job.<kind>`) the median and P95 in ms over the kept renders; a stage
        missing from a render counts 0 there (margin strips are warped only when needed)."""
        with self._lock:
            history = [wall for wall, _ in self._history]
            jobs = {kind: list(values) for kind, values in self._jobs.items()}
        out: dict[str, tuple[float, float]] = {}
        names = sorted({name for record in history for name in record}, key=stage_order)
        for name in names:
            values = np.array([record.get(name, 0.0) for record in history]) * 1e3
            out[name] = (float(np.median(values)), float(np.percentile(values, 95)))
        for kind, values in sorted(jobs.items()):
            out[f'job.{kind}'] = (float(np.median(values)) * 1e3, float(np.percentile(values, 95)) * 1e3)
        return out


    def cpu_summary(self) -> dict[str, tuple[float, float]]:
        """Per top-level stage the median and P95 of its CPU time in ms over the kept renders (a stage
        missing from a render counts 0 there); NaN for a stage some render timed without CPU."""
        with self._lock:
            history = list(self._history)
        names = sorted({name for wall, _ in history for name in wall if not is_detail(name)}, key=stage_order)
        out: dict[str, tuple[float, float]] = {}
        for name in names:
            values = np.array([cpu.get(name, float('nan') if name in wall else 0.0) for wall, cpu in history]) * 1e3
            out[name] = (float(np.median(values)), float(np.percentile(values, 95)))
        return out


STAGE_ORDER = ('input', 'accept', 'warp', 'gains', 'mesh', 'seams', 'margin_strips', 'low_band', 'fusion', 'blend',
               'total', 'publish')


def stage_order(name: str) -> tuple[int, str]:
    top = name.split('.')[0]
    return (STAGE_ORDER.index(top) if top in STAGE_ORDER else len(STAGE_ORDER), name)


def format_breakdown(summary: dict[str, tuple[float, float]], indent: str = '  ',
                     cpu: dict[str, tuple[float, float]] | None = None) -> list[str]:
    """Table lines `stage  median  p95` (details indented under their stage), with `cpu`
    (`StageTimes.cpu_summary`) also each top-level stage's CPU median (n/a: timed without CPU)."""
    cpu_header = f' {"CPU median ms":>14s}' if cpu is not None else ''
    lines = [f'{indent}{"stage":24s} {"wall median ms":>14s} {"wall p95 ms":>11s}{cpu_header}']
    for name, (median, p95) in summary.items():
        label = f'  {name}' if is_detail(name) and not name.startswith('job.') else name
        cpu_median = (cpu or {}).get(name, (None,))[0]
        cpu_text = '' if cpu_median is None else f' {"n/a" if np.isnan(cpu_median) else f"{cpu_median:.2f}":>14s}'
        lines.append(f'{indent}{label:24s} {median:14.2f} {p95:11.2f}{cpu_text}')
    return lines
