"""Process settings for moving large frames through Python (the nodes, the paced replay and the job
process).

Measured in `openpano bench-nodes` (ours, 4 x 4 MB images per group at 20 Hz on 2 cores): the
stitcher's median render time fell from 46-47 to 34-40 ms with the allocator setting and from
50-57 to 43-51 ms with the shorter GIL switch interval.
"""
from __future__ import annotations

import ctypes
import gc
import os
import signal
import sys
import threading

import cv2

from openpano_ros.paths import SHM_DIR, remove_dead_shm_segments, shm_shortfall, use_large_shm_profile

M_TRIM_THRESHOLD = -1  # glibc mallopt parameters
M_MMAP_THRESHOLD = -3
HEAP_ALLOCATION_LIMIT = 64 << 20  # bytes served from the heap (reused) instead of fresh mappings
HEAP_TRIM_THRESHOLD = 512 << 20  # free memory kept by the heap before it is returned to the system
GIL_SWITCH_INTERVAL_S = 0.0005  # Python's default is 0.005
PR_SET_PDEATHSIG = 1  # prctl options (Linux): a signal when the parent ends...
PR_SET_NAME = 15  # ... the calling thread's kernel name (at most 15 bytes)
END_WITH_PARENT_ENV = 'OPENPANO_END_WITH_PARENT'  # the pid of the parent whose end stops this process


def reuse_freed_frames() -> bool:
    """glibc: serve allocations up to 64 MiB from the heap and keep freed memory there, so every
    new frame buffer reuses mapped pages instead of page-faulting fresh ones (the default maps
    each large buffer anew). False where the C library is not glibc."""
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library the interpreter runs on
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, HEAP_ALLOCATION_LIMIT)) and bool(mallopt(M_TRIM_THRESHOLD,
                                                                                    HEAP_TRIM_THRESHOLD))


def release_freed_memory() -> bool:
    """glibc: return the freed pages the heap kept (see `reuse_freed_frames`) to the system
    (malloc_trim). After a backlog (a stall, then a burst of queued and dropped frames) the heap
    keeps its high-water mark; measured in `bench-nodes` with the stitcher stopped for 0.2-1.5 s:
    heap +111 MB that never came back. A trim costs about 8 ms per 150 MB freed, about 0.03 ms
    when nothing is to be freed. False where the C library is not glibc."""
    try:
        return bool(ctypes.CDLL(None).malloc_trim(0))
    except (OSError, AttributeError):
        return False


def tune_process() -> None:
    """Allocator reuse (above), a short GIL switch interval (a thread returning from OpenCV or
    numba waits at most 0.5 ms, not 5 ms, for a Python-busy thread, an executor or a reader, to
    hand over) and OpenCV on one thread: the render runs its pieces (the cameras' warps, seams, low
    bands, fusion rows) on its own render threads, and OpenCV's pool under them woke a worker for
    every call (`bench-nodes --methods depth`, two alternated rounds: stitcher 0.80 / 0.84 against
    0.94 / 0.89 cores, median latency 32.5 / 35.7 against 40.6 / 35.9 ms)."""
    reuse_freed_frames()
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    cv2.setNumThreads(1)


def _prctl(option: int, argument) -> bool:
    """Linux prctl(option, argument); False where that is not available or it failed."""
    try:
        return ctypes.CDLL(None).prctl(option, argument, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def signal_when_parent_ends(signum: int) -> bool:
    """Linux: the kernel sends `signum` to this process when its parent ends, even by SIGKILL.
    False where that is not available."""
    return _prctl(PR_SET_PDEATHSIG, signum)


def name_native_thread() -> bool:
    """Linux: the calling thread's Python name, cut to 15 bytes, as its kernel name too (Python 3.11
    keeps it to itself), so that /proc/<pid>/task/<tid>/comm, `top -H` and bench-nodes' thread
    breakdown tell the stitcher's threads apart. False where that is not available."""
    return _prctl(PR_SET_NAME, ctypes.c_char_p(threading.current_thread().name.encode()[:15]))


def end_with_parent() -> None:
    """A process started with OPENPANO_END_WITH_PARENT set to its parent's pid (the nodes that
    `bench-nodes` and `demo` start) gets SIGINT, a clean shutdown, when that parent ends, so no
    orphan keeps the CPU or its DDS segment; a SIGINT ignored since the start (a parent run in the
    background of a script) is made to interrupt again. It exits now if the parent has already
    gone. The variable is removed, so this process's own children do not inherit it."""
    parent = os.environ.pop(END_WITH_PARENT_ENV, '')
    if not parent or not signal_when_parent_ends(signal.SIGINT):
        return
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if os.getppid() != int(parent):
        raise SystemExit(130)


def tune_for_large_frames() -> list[str]:
    """Before ``rclpy.init``: `end_with_parent`, the shipped large-SHM Fast DDS profile unless the
    user set one (`paths.use_large_shm_profile`), the segments of ended processes removed and
    `tune_process`. Returns warnings for the caller's log: how many segments were removed, and
    `paths.shm_shortfall`."""
    end_with_parent()
    use_large_shm_profile()
    removed, freed = remove_dead_shm_segments()
    tune_process()
    notes = [f'removed {removed} shared-memory segments ({freed / 2**20:.0f} MiB) that ended Fast DDS processes '
             f'had left in {SHM_DIR}'] if removed else []
    shortfall = shm_shortfall()
    return notes + [shortfall] if shortfall else notes


def freeze_startup_objects() -> None:
    """Move everything alive now (modules, JIT code, tables) out of the cyclic garbage collector's
    view, so a full collection scans only what came later. Measured in the stitcher under
    `bench-nodes`: full collections of 19-55 ms while rendering (they hold the GIL: the render
    thread and the callbacks stop), 0.3 ms after freezing. Frozen objects are never collected, so
    what is replaced later (a formation after a method change) is freed only by reference
    counting."""
    gc.collect()
    gc.freeze()
