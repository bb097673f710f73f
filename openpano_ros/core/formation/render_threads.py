"""Render-side parallelism: independent pieces of one render (per-overlap seams, per-camera low
bands, row chunks of the fusion kernel) on short-lived threads.

The pieces run OpenCV calls and numba kernels compiled with nogil=True, so threads overlap
without the GIL. Threads live only for one call (started and joined inside it), so a formation
owns no thread and needs no shutdown; the calling thread takes a share of the pieces itself.
"""
from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import TypeVar

Item = TypeVar('Item')
Result = TypeVar('Result')


def parallel_map(fn: Callable[[Item], Result], items: Sequence[Item], threads: int) -> list[Result]:
    """[fn(item) for item in items] on up to `threads` threads (the caller's included), results in
    item order; the first exception is raised after every thread has stopped."""
    if threads < 1:
        raise ValueError(f'threads must be >= 1, got {threads}')
    count = len(items)
    if threads == 1 or count < 2:
        return [fn(item) for item in items]
    results: list = [None] * count
    errors: list[BaseException] = []
    indices = iter(range(count))
    lock = threading.Lock()

    def drain() -> None:
        while True:
            with lock:
                index = next(indices, None) if not errors else None
            if index is None:
                return
            try:
                results[index] = fn(items[index])
            except BaseException as exc:  # re-raised on the calling thread
                with lock:
                    errors.append(exc)

    helpers = [threading.Thread(target=drain, name='openpano-render', daemon=True)
               for _ in range(min(threads, count) - 1)]
    for helper in helpers:
        helper.start()
    drain()
    for helper in helpers:
        helper.join()
    if errors:
        raise errors[0]
    return results


def row_chunks(height: int, pieces: int) -> list[tuple[int, int]]:
    """[start, stop) row ranges splitting 0..height into `pieces` nearly equal chunks."""
    pieces = max(1, min(pieces, height))
    bounds = [round(k * height / pieces) for k in range(pieces + 1)]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
