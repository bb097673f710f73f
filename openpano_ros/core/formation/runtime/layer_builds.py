"""Layer builds off the render thread (live use, `layer_builds: background`).

What an accepted state change costs (new overlap-band layers for the cameras it touches, then the
partial-warp plans of every camera) is a pure function of the accepted state: measured on the
built-in rig at 1280x640, about 14 ms per radius switch and 25 ms per depth update, which a render
on the render thread would otherwise carry. Here the render thread still decides what is accepted
(and snapshots it); one process-wide build thread at nice +19 computes the layers and plans, and
the render thread installs a finished build at the start of a later render. So a change shows one
or more groups after the group that accepted it (offline evaluation builds inline instead: the
paper's order, the accepting group rendered with the new state).

One thread serves every formation of the process, kept for its life (OpenCV keeps per-thread data
of every thread that ever called it; see core.formation.runtime.render_threads).
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Generic, TypeVar

from openpano_ros.core.formation.runtime.render_threads import start_worker_thread

Built = TypeVar('Built')
BUILD_NICE = 19

_lock = threading.Lock()
_worker: ThreadPoolExecutor | None = None


def _build_thread() -> ThreadPoolExecutor:
    global _worker
    with _lock:
        if _worker is None:
            _worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix='openpano-build',
                                         initializer=start_worker_thread, initargs=(BUILD_NICE,))
        return _worker


def wait_for_builds() -> None:
    """Block until the builds started so far have finished (a warm-up, before a clock starts)."""
    with _lock:
        worker = _worker
    if worker is not None:
        worker.submit(int).result()


def _timed(build: Callable[[], Built]) -> tuple[Built, float]:
    start = time.thread_time()
    return build(), time.thread_time() - start


class LayerBuilds(Generic[Built]):
    """One formation's background builds: at most one in flight; the render thread takes its result."""

    def __init__(self) -> None:
        self._running: Future | None = None
        self.last_cpu_s = float('nan')  # CPU seconds of the last build taken

    @property
    def busy(self) -> bool:
        """A build was started and its result not yet taken."""
        return self._running is not None

    @property
    def ready(self) -> bool:
        """The build in flight has finished: `take` returns it."""
        return self._running is not None and self._running.done()

    def start(self, build: Callable[[], Built]) -> None:
        if self._running is not None:
            raise RuntimeError('a layer build is still in flight')
        self._running = _build_thread().submit(_timed, build)

    def take(self) -> Built | None:
        """The finished build's result (once; its error re-raised), or None while it runs or when
        none is in flight."""
        running = self._running
        if running is None or not running.done():
            return None
        self._running = None
        built, self.last_cpu_s = running.result()
        return built
