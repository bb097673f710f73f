"""Render-side parallelism: independent pieces of one render (per-overlap seams, per-camera low
bands, row chunks of the fusion kernel) on helper threads.

The pieces run OpenCV calls and numba kernels compiled with nogil=True, so threads overlap
without the GIL; the calling thread takes a share of the pieces itself. The helpers are daemon
threads kept for the life of the process and shared by every call (started on first need, as many
as the largest call asks for), so a formation owns no thread and needs no shutdown. They are not
started per call: OpenCV keeps its per-thread data of every thread that ever called it (about
0.9 KB each, opencv/opencv#23912), which with fresh threads per render grew the stitcher's heap by
about 1 MB per minute at 20 Hz.
"""
from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable, Sequence
from typing import TypeVar

from openpano_ros.core.pipeline.process_tuning import name_native_thread

Item = TypeVar('Item')
Result = TypeVar('Result')


class _Call:
    """One parallel_map: items handed out by index; helpers that joined are counted until they leave."""

    def __init__(self, fn: Callable, items: Sequence) -> None:
        self.fn, self.items = fn, items
        self.results: list = [None] * len(items)
        self.errors: list[BaseException] = []
        self._next = 0
        self._inside = 0
        self._closed = False
        self._cond = threading.Condition()

    def drain(self) -> None:
        while True:
            with self._cond:
                if self.errors or self._next >= len(self.items):
                    return
                index, self._next = self._next, self._next + 1
            try:
                self.results[index] = self.fn(self.items[index])
            except BaseException as exc:  # re-raised on the calling thread
                with self._cond:
                    self.errors.append(exc)

    def help(self) -> None:
        """A helper's share; nothing once the caller has finished (a helper that came late)."""
        with self._cond:
            if self._closed:
                return
            self._inside += 1
        try:
            self.drain()
        finally:
            with self._cond:
                self._inside -= 1
                self._cond.notify_all()

    def finish(self) -> None:
        """Caller, after its own share: close the call and wait for the helpers inside it."""
        with self._cond:
            self._closed = True
            self._cond.wait_for(lambda: self._inside == 0)


class _Helpers:
    """Daemon threads that run the tasks handed to them, as many as the largest call has asked for.
    Calls from several threads at once share them (a caller always works through its own items)."""

    def __init__(self) -> None:
        self._tasks: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self.started = 0

    def hand(self, task: Callable[[], None], count: int) -> None:
        """Queue `task` for `count` helpers (starting the ones missing)."""
        with self._lock:
            missing = max(0, count - self.started)
            self.started += missing
        for _ in range(missing):
            threading.Thread(target=self._serve, name='openpano-render', daemon=True).start()
        for _ in range(count):
            self._tasks.put(task)

    def _serve(self) -> None:
        name_native_thread()
        while True:
            self._tasks.get()()  # tasks never raise (_Call.help keeps the errors)


_HELPERS = _Helpers()


def parallel_map(fn: Callable[[Item], Result], items: Sequence[Item], threads: int) -> list[Result]:
    """[fn(item) for item in items] on up to `threads` threads (the caller's included), results in
    item order; the first exception is raised after every thread has left the call."""
    if threads < 1:
        raise ValueError(f'threads must be >= 1, got {threads}')
    count = len(items)
    if threads == 1 or count < 2:
        return [fn(item) for item in items]
    call = _Call(fn, items)
    _HELPERS.hand(call.help, min(threads, count) - 1)
    call.drain()
    call.finish()
    if call.errors:
        raise call.errors[0]
    return call.results


def helper_threads_started() -> int:
    """How many helper threads this process has started (the largest call's, not one per call)."""
    return _HELPERS.started


def row_chunks(height: int, pieces: int) -> list[tuple[int, int]]:
    """[start, stop) row ranges splitting 0..height into `pieces` nearly equal chunks."""
    pieces = max(1, min(pieces, height))
    bounds = [round(k * height / pieces) for k in range(pieces + 1)]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:])]


def lower_thread_priority(nice: int) -> None:
    """Make the calling thread yield the CPU to rendering (Linux per-thread nice; no-op elsewhere)."""
    if nice <= 0 or not hasattr(os, 'setpriority'):
        return
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError:
        pass


def start_worker_thread(nice: int) -> None:
    """A background worker thread's start (a ThreadPoolExecutor's initializer): its kernel name
    (`name_native_thread`), then `lower_thread_priority`."""
    name_native_thread()
    lower_thread_priority(nice)
