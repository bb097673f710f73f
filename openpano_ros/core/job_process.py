"""Helper process for the state jobs (radius candidates, exposure gains).

A nice'd worker *thread* cannot keep the CPU free for rendering on a small CPU: it shares the
GIL with the render thread (a starved low-priority thread holding the GIL stalls rendering), and
OpenCV's thread pool and OpenBLAS's spinning threads run its parallel parts at normal priority.
`JobProcess` runs jobs in a child process at nice +19 (Linux: SCHED_IDLE, which measured 30 vs
38 ms median render while it ran) with one OpenCV, BLAS and numba thread; the
scheduler's worker thread hands a job over and waits for its result, so the scheduling (Sec. IV-E)
is unchanged. Jobs travel pickled (protocol 5; image buffers are written to the pipe without a
copy); only portable jobs (`PortableJob.portable`) go, any other runs in the worker thread itself.
"""
from __future__ import annotations

import os
import pickle
import subprocess
import sys
import threading
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

THREAD_LIMITS = {name: '1' for name in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS',
                                         'NUMBA_NUM_THREADS', 'OPENCV_FOR_THREADS_NUM')}


class PortableJob:
    """A job the helper process can run: picklable, every input in its fields, `__call__` computes."""

    def __call__(self) -> Any:
        raise NotImplementedError

    @property
    def portable(self) -> bool:
        """Whether it may leave this process (a wrapper is portable when what it wraps is)."""
        return True


def send(connection: Connection, value: Any) -> None:
    """Pickle `value` and write it with its out-of-band buffers (numpy arrays are not copied)."""
    buffers: list[pickle.PickleBuffer] = []
    payload = pickle.dumps(value, protocol=5, buffer_callback=buffers.append)
    connection.send((len(buffers), payload))
    for buffer in buffers:
        connection.send_bytes(buffer.raw())


def receive(connection: Connection) -> Any:
    """Inverse of `send`."""
    count, payload = connection.recv()
    return pickle.loads(payload, buffers=[connection.recv_bytes() for _ in range(count)])


class JobProcess:
    """Runs `PortableJob`s in one child process (started on first use, restarted after a crash)."""

    def __init__(self, nice: int = 19) -> None:
        self.nice = nice
        self._lock = threading.Lock()  # one job at a time
        self._child: subprocess.Popen | None = None
        self._to_child: Connection | None = None
        self._from_child: Connection | None = None
        self._closed = False

    def _start(self) -> None:
        job_read, job_write = os.pipe()
        result_read, result_write = os.pipe()
        # the child imports what this process can: jobs may come from any module on its path
        path = [str(Path(__file__).resolve().parents[2]), *(p for p in sys.path if p)]
        env = {**os.environ, **THREAD_LIMITS, 'PYTHONPATH': os.pathsep.join(path)}
        self._child = subprocess.Popen(
            [sys.executable, '-m', 'openpano_ros.core.job_process', str(job_read), str(result_write), str(self.nice)],
            pass_fds=(job_read, result_write), env=env, stdin=subprocess.DEVNULL)
        os.close(job_read)
        os.close(result_write)
        self._to_child = Connection(job_write, readable=False)
        self._from_child = Connection(result_read, writable=False)

    def run(self, job: PortableJob) -> Any:
        """Run `job` in the child and return its result; RuntimeError if it raised or the child ended."""
        with self._lock:
            if self._closed:
                raise RuntimeError('job process is closed')
            if self._child is None or self._child.poll() is not None:
                self._discard()
                self._start()
            try:
                send(self._to_child, job)
                status, value = receive(self._from_child)
            except (EOFError, OSError) as exc:
                code = self._child.wait()
                self._discard()
                raise RuntimeError(f'state job process ended (exit code {code})') from exc
        if status == 'error':
            raise RuntimeError(value)
        return value

    def _discard(self) -> None:
        for connection in (self._to_child, self._from_child):
            if connection is not None:
                connection.close()
        self._to_child = self._from_child = None
        self._child = None

    @property
    def pid(self) -> int | None:
        return self._child.pid if self._child is not None else None

    def close(self) -> None:
        """Stop the child (a running job ends with RuntimeError) and release the pipes."""
        self._closed = True
        child = self._child
        if child is not None and child.poll() is None:
            child.kill()
            child.wait()
        with self._lock:
            self._discard()


def serve(job_fd: int, result_fd: int, nice: int) -> None:
    """Child side: run jobs until the parent closes the pipe."""
    if nice > 0:
        os.nice(nice)
        if hasattr(os, 'SCHED_IDLE'):  # Linux: run only when a CPU would otherwise idle
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    import cv2
    cv2.setNumThreads(1)
    jobs, results = Connection(job_fd, writable=False), Connection(result_fd, readable=False)
    while True:
        try:
            count, payload = jobs.recv()
            buffers = [jobs.recv_bytes() for _ in range(count)]
        except EOFError:
            return
        try:
            send(results, ('ok', pickle.loads(payload, buffers=buffers)()))
        except Exception as exc:  # reported to the parent, which counts the failed job
            send(results, ('error', f'{type(exc).__name__}: {exc}'))

if __name__ == '__main__':
    serve(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))
