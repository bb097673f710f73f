"""Helper processes for the state jobs (radius candidates, exposure gains, band depth).

A nice'd worker *thread* cannot keep the CPU free for rendering on a small CPU: it shares the
GIL with the render thread (a starved low-priority thread holding the GIL stalls rendering), and
OpenCV's thread pool and OpenBLAS's spinning threads run its parallel parts at normal priority.
`JobProcess` runs jobs in a child process at nice +19 (Linux: SCHED_IDLE, which measured 30 vs
38 ms median render while it ran; `idle` False keeps normal scheduling at the given nice level, so
the jobs get a share of a CPU that other software keeps busy) with one OpenCV, BLAS and numba thread; the
scheduler's worker thread hands a job over and waits for its result, so the scheduling (Sec. IV-E)
is unchanged; the scheduler has one such process for each lane of jobs (`lane`, named in the
child's command line). Jobs travel pickled (protocol 5); their large buffers (the group's images) are
copied once into a shared-memory arena the child maps (Linux memfd) instead of through the pipe,
which measured 23 + 26 ms of CPU per 16 MB group (pipe writes, reads and fresh pages) against
~3 ms; where the arena cannot grow (a file size limit) they take the pipe. Only portable jobs
(`PortableJob.portable`) go, any other runs in the worker thread itself.
The scheduler pauses the child while it renders (`pause` / `resume`): SCHED_IDLE alone does not
keep a running job from slowing OpenCV's parallel loops on the other core (measured in
`openpano bench-nodes`, ours: render median 44 ms -> 31 ms in alternating windows of one run).
The child does not import from the caller's working directory (a stray `cv2.py` there): its path is
the package's and the parent's absolute `sys.path`. The child has a session of its own (a
terminal's Ctrl-C is the parent's to handle) and dies with the parent (PR_SET_PDEATHSIG). Every
restart after a crash is counted (`restarts`) and reported to `on_restart`.
"""
from __future__ import annotations

import mmap
import os
import pickle
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from openpano_ros.core.pipeline.process_tuning import signal_when_parent_ends

THREAD_LIMITS = dict.fromkeys(('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS', 'NUMBA_NUM_THREADS',
                               'OPENCV_FOR_THREADS_NUM'), '1')


class PortableJob:
    """A job the helper process can run: picklable, every input in its fields, `__call__` computes."""

    def __call__(self) -> Any:
        raise NotImplementedError

    @property
    def portable(self) -> bool:
        """Whether it may leave this process (a wrapper is portable when what it wraps is)."""
        return True


SHARED_MIN_BYTES = 1 << 16  # buffers at least this large go through the arena
# `python -c` puts '' (the working directory) first on sys.path: the child takes it off before any import
CHILD_MAIN = ("import sys; sys.path[:] = [p for p in sys.path if p]; "
              "from openpano_ros.core.pipeline.job_process import serve; serve(*map(int, sys.argv[1:6]))")
LANE_ARGUMENT = 'openpano-job-lane='  # the child's last argument names its lane (for process monitors)
_ALIGN = 64


class Arena:
    """Growable shared memory on a file descriptor (memfd): the parent writes, the child maps."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._map: mmap.mmap | None = None

    @classmethod
    def create(cls) -> Arena | None:
        return cls(os.memfd_create('openpano-jobs')) if hasattr(os, 'memfd_create') else None

    def view(self, size: int) -> memoryview:
        """The first `size` bytes (mapped again after the file grew: earlier views stay valid)."""
        if self._map is None or len(self._map) < size:
            length = os.fstat(self.fd).st_size
            if length < size:  # parent side: grow with headroom
                length = size + size // 2
                os.ftruncate(self.fd, length)
            self._map = mmap.mmap(self.fd, length)
        return memoryview(self._map)[:size]

    def close(self) -> None:
        self._map = None
        os.close(self.fd)


def send(connection: Connection, value: Any, arena: Arena | None = None) -> None:
    """Pickle `value` (protocol 5) and send it; its out-of-band buffers (numpy arrays) go into
    `arena` when they are large and there is one, else after it on the pipe."""
    buffers: list[pickle.PickleBuffer] = []
    payload = pickle.dumps(value, protocol=5, buffer_callback=buffers.append)
    raws = [buffer.raw() for buffer in buffers]
    spans, end = [], 0
    for raw in raws:
        spans.append((end, raw.nbytes))
        end += raw.nbytes + (-raw.nbytes % _ALIGN)
    shared = None
    if arena is not None and end >= SHARED_MIN_BYTES:
        try:
            shared = arena.view(end)
        except OSError:  # the arena cannot grow (a file size limit, no memory): the pipe carries them
            shared = None
    if shared is None:
        connection.send((payload, len(raws), None))
        for raw in raws:
            connection.send_bytes(raw)
        return
    for (offset, size), raw in zip(spans, raws):  # numpy copies without holding the GIL
        np.copyto(np.frombuffer(shared, np.uint8, size, offset), np.frombuffer(raw, np.uint8))
    connection.send((payload, len(raws), spans))


def receive(connection: Connection, arena: Arena | None = None) -> Any:
    """Inverse of `send` (buffers from the arena are views of it, valid until the next value)."""
    payload, count, spans = connection.recv()
    if spans is None:
        return pickle.loads(payload, buffers=[connection.recv_bytes() for _ in range(count)])
    if arena is None:
        raise RuntimeError('received shared buffers without an arena')
    shared = arena.view(max(offset + size for offset, size in spans))
    return pickle.loads(payload, buffers=[shared[offset:offset + size] for offset, size in spans])


class JobProcess:
    """Runs `PortableJob`s in one child process (started on first use, restarted after a crash).

    `on_restart(message)` is called (from the thread that runs the next job) each time a child that
    ended is replaced; `restarts` counts them.
    """

    def __init__(self, nice: int = 19, on_restart: Callable[[str], None] | None = None,
                 lane: str = 'state', idle: bool = True) -> None:
        self.nice, self.idle = nice, idle
        self.lane = lane
        self.on_restart = on_restart
        self.restarts = 0
        self._ended: str | None = None  # how the last child ended, until it is replaced
        self._lock = threading.Lock()  # one job at a time
        self._child: subprocess.Popen | None = None
        self._to_child: Connection | None = None
        self._from_child: Connection | None = None
        self._arena: Arena | None = None
        self._closed = False

    def _start(self) -> None:
        job_read, job_write = os.pipe()
        result_read, result_write = os.pipe()
        # the child imports what this process can: jobs may come from any module on its path ('' is
        # the working directory, which stays out)
        path = [str(Path(__file__).resolve().parents[3]), *(os.path.abspath(p) for p in sys.path if p)]
        env = {**os.environ, **THREAD_LIMITS, 'PYTHONPATH': os.pathsep.join(path)}
        self._arena = Arena.create()
        arena_fd = self._arena.fd if self._arena is not None else -1
        self._child = subprocess.Popen(
            [sys.executable, '-c', CHILD_MAIN, str(job_read), str(result_write), str(arena_fd), str(self.nice),
             str(int(self.idle)), LANE_ARGUMENT + self.lane],
            pass_fds=(job_read, result_write) + ((arena_fd,) if arena_fd >= 0 else ()), env=env,
            stdin=subprocess.DEVNULL, start_new_session=True)  # out of reach of a terminal's Ctrl-C
        os.close(job_read)
        os.close(result_write)
        self._to_child = Connection(job_write, readable=False)
        self._from_child = Connection(result_read, writable=False)

    def run(self, job: PortableJob) -> Any:
        """Run `job` in the child and return its result; RuntimeError if it raised or the child ended."""
        with self._lock:
            if self._closed:
                raise RuntimeError('job process is closed')
            if self._child is not None and self._child.poll() is not None:  # ended while idle
                self._ended = f'pid {self._child.pid} ended while idle (exit code {self._child.returncode})'
                self._discard()
            started = self._child is None
            if started:
                self._start()
            child, to_child, from_child = self._child, self._to_child, self._from_child
            assert child is not None and to_child is not None and from_child is not None  # started above
            if started and self._ended is not None:
                self.restarts += 1
                if self.on_restart is not None:
                    self.on_restart(f'{self.lane} job process restarted (restart {self.restarts}; the previous '
                                    f'{self._ended}), now pid {child.pid}')
                self._ended = None
            try:
                send(to_child, job, self._arena)
            except OSError as exc:  # a job half sent leaves the pipe unreadable: the child goes, never waited on
                self._ended = f'pid {child.pid} stopped after a job could not be sent ({exc})'
                child.kill()
                child.wait()
                self._discard()
                raise RuntimeError(f'{self.lane} job could not be sent to its process: {exc}') from exc
            try:
                status, value = receive(from_child)
            except (EOFError, OSError) as exc:
                pid, code = child.pid, child.wait()
                self._ended = f'pid {pid} ended during a job (exit code {code})'
                self._discard()
                raise RuntimeError(f'{self.lane} job process ended (exit code {code})') from exc
        if status == 'error':
            raise RuntimeError(value)
        return value

    def _discard(self) -> None:
        for connection in (self._to_child, self._from_child):
            if connection is not None:
                connection.close()
        if self._arena is not None:
            self._arena.close()
        self._to_child = self._from_child = self._arena = None
        self._child = None

    @property
    def pid(self) -> int | None:
        return self._child.pid if self._child is not None else None

    def _signal(self, signum: int) -> None:
        child = self._child
        if child is not None and child.poll() is None:
            try:
                os.kill(child.pid, signum)
            except ProcessLookupError:
                pass

    def pause(self) -> None:
        """Stop the child (SIGSTOP) where it is; a job in progress continues after `resume`."""
        self._signal(signal.SIGSTOP)

    def resume(self) -> None:
        self._signal(signal.SIGCONT)

    def close(self) -> None:
        """Stop the child (a running job ends with RuntimeError) and release the pipes."""
        self._closed = True
        child = self._child
        if child is not None and child.poll() is None:
            child.kill()
            child.wait()
        with self._lock:
            self._discard()


def serve(job_fd: int, result_fd: int, arena_fd: int, nice: int, idle: int = 1) -> None:
    """Child side: run jobs until the parent closes the pipe. The child runs in a session of its own,
    so a terminal's Ctrl-C (sent to the foreground process group) never reaches it, not even while
    its interpreter starts; the parent handles it and stops the child."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal_when_parent_ends(signal.SIGKILL)  # also while it is paused
    if nice > 0:
        os.nice(nice)
    if idle and hasattr(os, 'SCHED_IDLE'):  # Linux: run only when a CPU would otherwise idle
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    import cv2

    from openpano_ros.core.pipeline.process_tuning import reuse_freed_frames
    cv2.setNumThreads(1)
    reuse_freed_frames()
    jobs, results = Connection(job_fd, writable=False), Connection(result_fd, readable=False)
    arena = Arena(arena_fd) if arena_fd >= 0 else None
    while True:
        try:
            reply = ('ok', receive(jobs, arena)())
        except EOFError:  # the parent closed the pipe
            return
        except Exception as exc:  # reported to the parent, which counts the failed job
            reply = ('error', f'{type(exc).__name__}: {exc}')
        send(results, reply)
