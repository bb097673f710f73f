"""The state jobs' CPU budget (`job_cpu_cores`): on average they use at most that many cores.

Each finished job is charged the CPU time it took (its job process's CPU time over the job, read
from /proc, which includes receiving the group; or the worker thread's own CPU time when it ran
in the thread), except the first job of each type in a process, which imports and compiles
(core.pipeline.scheduler.Lane). The balance refills at `cores` CPU-seconds per second of wall time
up to a burst of `BURST_S` seconds' worth; new jobs are submitted only while it is positive. A job
is never cut short, so the jobs started together (one per lane) may take the balance below zero,
and the next ones wait until it is paid back, but never longer than `MAX_WAIT_S` (a kernel compiled
late, for a new case, costs seconds of CPU that no later job costs). So over a long window the
jobs' CPU is at most `cores` × the window plus one burst and the jobs still running, as long as
one round of jobs costs at most `cores` × MAX_WAIT_S CPU seconds.
Offline evaluation passes 0 (no budget), so its schedule does not depend on timing.
"""
from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

BURST_S = 2.0  # wall seconds of budget idle jobs may save up
MAX_WAIT_S = 60.0  # the longest the jobs wait for the budget after one long job: debt beyond it is forgiven
# (10 s forgave most of a round of a depth estimate, a transport and a radius job started together: 0.32
# cores charged against 0.25)
_TICKS_PER_S = os.sysconf('SC_CLK_TCK') if hasattr(os, 'sysconf') else 100


def stat_fields(stat_line: str) -> list[str]:
    """The fields of a /proc/<pid>/stat line after the command name (which may hold spaces and ')'):
    [0] is the state, [1] the ppid, [11] and [12] the user and system ticks."""
    return stat_line[stat_line.rindex(')') + 2:].split()


def stat_cpu_s(stat_line: str) -> float:
    """User + system CPU seconds of a /proc/<pid>/stat (or /proc/<pid>/task/<tid>/stat) line."""
    fields = stat_fields(stat_line)
    return (int(fields[11]) + int(fields[12])) / _TICKS_PER_S


def process_cpu_s(pid: int, proc: Path = Path('/proc')) -> float | None:
    """User + system CPU seconds of process `pid` (all its threads) from /proc/<pid>/stat; None when
    it is gone or there is no /proc."""
    try:
        return stat_cpu_s((proc / str(pid) / 'stat').read_text())
    except OSError:
        return None


class JobBudget:
    """CPU-seconds available to the state jobs; thread-safe. `cores` <= 0: no budget."""

    def __init__(self, cores: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.cores = float(cores)
        self.clock = clock
        self.cap, self.floor = self.cores * BURST_S, -self.cores * MAX_WAIT_S
        self._balance = self.cap
        self._at = clock()
        self.spent_s = 0.0  # CPU seconds charged so far
        self._lock = threading.Lock()

    def _refill(self) -> None:
        now = self.clock()
        self._balance = min(self.cap, self._balance + self.cores * (now - self._at))
        self._at = now

    def available(self) -> bool:
        """Whether a new job may be submitted now."""
        if self.cores <= 0:
            return True
        with self._lock:
            self._refill()
            return self._balance > 0

    def charge(self, cpu_s: float) -> None:
        """A finished job took `cpu_s` CPU seconds."""
        with self._lock:
            self._refill()
            self._balance = max(self.floor, self._balance - max(0.0, cpu_s))
            self.spent_s += max(0.0, cpu_s)
