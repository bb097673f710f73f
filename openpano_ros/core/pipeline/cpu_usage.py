"""CPU use of processes from /proc (Linux; ROS-free): the children of a process found by their command
line, and the CPU cores a process and those children used between two readings (the stitcher's
/diagnostics `cpu_cores` and `cpu_cores_jobs`).

A process's CPU time is the user + system time of all its threads, not its children's
(job_budget.process_cpu_s).
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from openpano_ros.core.pipeline.job_budget import process_cpu_s, stat_fields

PROC = Path('/proc')


def parent_pid(stat_line: str) -> int:
    """The ppid field of a /proc/<pid>/stat line."""
    return int(stat_fields(stat_line)[1])


def _thread_children(parent: int, proc: Path) -> Iterable[int] | None:
    """The children of `parent`'s threads (/proc/<pid>/task/<tid>/children, a few small reads); None
    where the kernel has no such lists (CONFIG_PROC_CHILDREN) or `parent` is gone."""
    if not (proc / str(parent) / 'task' / str(parent) / 'children').exists():
        return None
    pids: set[int] = set()
    try:
        tasks = list((proc / str(parent) / 'task').iterdir())
    except OSError:
        return None
    for task in tasks:
        try:
            pids.update(int(pid) for pid in (task / 'children').read_text().split())
        except OSError:  # the thread ended meanwhile
            continue
    return pids


def _children_by_ppid(parent: int, proc: Path) -> Iterable[int]:
    """The children of `parent` by the ppid of every process (a read per process)."""
    for entry in proc.iterdir():
        if entry.name.isdigit():
            try:
                if parent_pid((entry / 'stat').read_text()) == parent:
                    yield int(entry.name)
            except (OSError, ValueError):  # ended meanwhile
                continue


def child_pids(parent: int, marker: str, proc: Path = PROC) -> list[int]:
    """The children of `parent` whose command line contains `marker`, in pid order."""
    candidates = _thread_children(parent, proc)
    found = []
    for pid in sorted(candidates if candidates is not None else _children_by_ppid(parent, proc)):
        try:
            if marker in (proc / str(pid) / 'cmdline').read_bytes().replace(b'\0', b' ').decode(errors='replace'):
                found.append(pid)
        except OSError:
            continue
    return found


class CpuRates:
    """CPU cores this process (time.process_time: all its threads) and its children whose command line
    contains `marker` (/proc) used since the last `update` (or the construction). A child that started
    in the interval counts from its start; one that ended in it counts to the previous update."""

    def __init__(self, marker: str, clock: Callable[[], float] = time.monotonic, proc: Path = PROC) -> None:
        self.marker, self.clock, self.proc = marker, clock, proc
        self._at, self._own, self._children = clock(), time.process_time(), self._read_children()

    def _read_children(self) -> dict[int, float]:
        readings = {pid: process_cpu_s(pid, self.proc) for pid in child_pids(os.getpid(), self.marker, self.proc)}
        return {pid: cpu for pid, cpu in readings.items() if cpu is not None}

    def update(self) -> tuple[float, float]:
        """(own cores, children's cores) since the last update; NaN over no time."""
        at, own, children = self.clock(), time.process_time(), self._read_children()
        wall = at - self._at
        children_s = sum(cpu - self._children.get(pid, 0.0) for pid, cpu in children.items())
        rates = ((own - self._own) / wall, children_s / wall) if wall > 0 else (float('nan'), float('nan'))
        self._at, self._own, self._children = at, own, children
        return rates
