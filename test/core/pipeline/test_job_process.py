"""The job process: results and errors come back (pipe and shared arena), priority, thread limits, crashes,
restarts reported, isolation from the caller's working directory."""
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from openpano_ros.core.pipeline.job_process import JobProcess, PortableJob
from openpano_ros.core.pipeline.scheduler import job_niceness


@dataclass(frozen=True)
class ChannelSums(PortableJob):
    images: tuple

    def __call__(self):
        return [image.reshape(-1, image.shape[-1]).sum(axis=0) for image in self.images]


@dataclass(frozen=True)
class Environment(PortableJob):
    def __call__(self):
        import cv2
        return (os.getpid(), os.nice(0), os.sched_getscheduler(0), cv2.getNumThreads(),
                os.environ['OPENBLAS_NUM_THREADS'])


@dataclass(frozen=True)
class ModuleOrigin(PortableJob):
    def __call__(self):
        import cv2
        return cv2.__file__, os.getcwd()


@dataclass(frozen=True)
class Fails(PortableJob):
    def __call__(self):
        raise ValueError('no features in overlap 2')


@dataclass(frozen=True)
class Exits(PortableJob):
    def __call__(self):
        os._exit(3)


@dataclass(frozen=True)
class Sleeps(PortableJob):
    seconds: float

    def __call__(self):
        start = time.monotonic()
        time.sleep(self.seconds)
        return time.monotonic() - start


def _state(pid: int) -> str:
    with open(f'/proc/{pid}/stat') as f:
        return f.read().rsplit(')', 1)[1].split()[0]


@pytest.fixture()
def process():
    runner = JobProcess()
    yield runner
    runner.close()


def test_large_images_go_and_results_come_back(process):
    rng = np.random.default_rng(1)
    images = tuple(rng.integers(0, 256, (1088, 1280, 3), dtype=np.uint8) for _ in range(4))
    sums = process.run(ChannelSums(images))
    assert [s.tolist() for s in sums] == [i.reshape(-1, 3).sum(axis=0).tolist() for i in images]


def test_growing_jobs_reuse_the_shared_arena_and_small_ones_take_the_pipe(process):
    rng = np.random.default_rng(2)
    for shape in [(8, 8, 3), (480, 640, 3), (1088, 1280, 3), (240, 320, 3), (2176, 1280, 3)]:
        images = tuple(rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(3))
        sums = process.run(ChannelSums(images))
        assert [s.tolist() for s in sums] == [i.reshape(-1, 3).sum(axis=0).tolist() for i in images]
    assert os.fstat(process._arena.fd).st_size >= 3 * 2176 * 1280 * 3


def test_child_runs_idle_with_one_thread(process):
    pid, nice, policy, cv_threads, blas = process.run(Environment())
    assert pid != os.getpid() and pid == process.pid
    assert nice == 19 and policy == os.SCHED_IDLE
    assert cv_threads == 1 and blas == '1'


def test_a_nice_level_priority_keeps_normal_scheduling():
    """job_priority '5': the child takes a share of a busy CPU (SCHED_OTHER at nice +5), not only idle time."""
    nice, idle = job_niceness('5')
    child = JobProcess(nice, idle=idle)
    try:
        _, child_nice, policy, _, _ = child.run(Environment())
    finally:
        child.close()
    assert child_nice == min(19, os.nice(0) + 5) and policy == os.SCHED_OTHER
    assert job_niceness('idle') == (19, True)
    with pytest.raises(ValueError, match="'idle' or a nice level 0..19"):
        job_niceness('20')


def test_job_errors_are_reported_and_the_child_lives_on(process):
    with pytest.raises(RuntimeError, match='ValueError: no features in overlap 2'):
        process.run(Fails())
    pid = process.pid
    assert process.run(Environment())[0] == pid


def test_a_crashed_child_fails_its_job_and_is_restarted(process):
    first = process.run(Environment())[0]
    with pytest.raises(RuntimeError, match='exit code 3'):
        process.run(Exits())
    assert process.run(Environment())[0] != first


def test_every_restart_is_reported_and_counted_under_its_lane():
    messages = []
    runner = JobProcess(on_restart=messages.append, lane='depth')
    try:
        first = runner.run(Environment())[0]
        assert runner.restarts == 0 and messages == []  # the first start is no restart
        with open(f'/proc/{first}/cmdline', 'rb') as f:
            assert f.read().split(b'\0')[-2] == b'openpano-job-lane=depth'  # what process monitors find
        with pytest.raises(RuntimeError, match='exit code 3'):
            runner.run(Exits())
        second = runner.run(Environment())[0]
        os.kill(second, 9)  # killed while idle (e.g. by the OOM killer)
        runner._child.wait()
        third = runner.run(Environment())[0]
    finally:
        runner.close()
    assert len({first, second, third}) == 3 and runner.restarts == 2
    assert messages == [f'depth job process restarted (restart 1; the previous pid {first} ended during a job '
                        f'(exit code 3)), now pid {second}',
                        f'depth job process restarted (restart 2; the previous pid {second} ended while idle '
                        f'(exit code -9)), now pid {third}']


def test_child_does_not_import_from_the_callers_working_directory(tmp_path, monkeypatch):
    (tmp_path / 'cv2.py').write_text('raise SystemExit("poisoned cv2 imported from the working directory")\n')
    monkeypatch.chdir(tmp_path)
    runner = JobProcess()
    try:
        origin, cwd = runner.run(ModuleOrigin())
    finally:
        runner.close()
    assert cwd == str(tmp_path)  # relative paths in jobs still mean the caller's directory
    assert Path(origin).parent != tmp_path and Path(origin).resolve() == Path(cv2_file()).resolve()


def cv2_file() -> str:
    import cv2
    return cv2.__file__


def test_closed_process_refuses_jobs():
    runner = JobProcess()
    runner.run(Environment())
    child = runner._child
    runner.close()
    assert child.poll() is not None
    with pytest.raises(RuntimeError, match='closed'):
        runner.run(Environment())


@pytest.mark.skipif(not os.path.exists('/proc/self/stat'), reason='needs /proc')
def test_paused_child_stops_and_its_job_resumes(process):
    process.run(Environment())  # started
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault('slept', process.run(Sleeps(0.2))))
    worker.start()
    time.sleep(0.05)
    process.pause()
    time.sleep(0.1)
    assert _state(process.pid) == 'T'
    time.sleep(0.4)  # the job cannot finish while stopped
    assert worker.is_alive()
    process.resume()
    worker.join(timeout=5)
    assert _state(process.pid) != 'T'
    assert result['slept'] >= 0.5  # its clock ran on while it was stopped


@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='Linux parent-death signal')
def test_a_paused_child_dies_with_its_parent():
    code = ('import os\n'
            'from openpano_ros.core.pipeline.job_process import JobProcess\n'
            'from test_job_process import Environment\n'
            'runner = JobProcess()\n'
            'runner.run(Environment())\n'
            'runner.pause()\n'
            'print(runner.pid, flush=True)\n'
            'os._exit(0)\n')
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(__file__), *sys.path]))
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, env=env, check=True,
                         timeout=30)  # a surviving child keeps the output pipe open
    pid = int(out.stdout.split()[-1])
    deadline = time.monotonic() + 5
    while os.path.exists(f'/proc/{pid}') and _state(pid) != 'Z' and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not os.path.exists(f'/proc/{pid}') or _state(pid) == 'Z'


def test_under_a_file_size_limit_the_images_take_the_pipe(process):
    """`ulimit -f`: the shared arena (a memfd) cannot grow past the limit; the job still runs, its
    images through the pipe (it hung before: the arena's error left the parent waiting on a live child)."""
    import resource
    images = (np.full((600, 800, 3), 3, np.uint8),)
    assert process.run(ChannelSums(images[:0])) == []  # the child runs, its arena still empty
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 16, hard))
    try:
        sums = process.run(ChannelSums(images))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    assert sums[0].tolist() == [3 * 600 * 800] * 3 and process.restarts == 0


def test_a_job_that_cannot_be_sent_fails_at_once_and_the_child_is_replaced(process, monkeypatch):
    from openpano_ros.core.pipeline import job_process
    assert process.run(ChannelSums(())) == []
    first = process.pid

    def broken(*args):
        raise OSError(28, 'No space left on device')
    monkeypatch.setattr(job_process, 'send', broken)
    started = time.monotonic()
    with pytest.raises(RuntimeError, match='could not be sent.*No space left'):
        process.run(ChannelSums(()))
    assert time.monotonic() - started < 10  # not waiting for the live child to end
    monkeypatch.undo()
    assert process.run(ChannelSums(())) == [] and process.pid != first and process.restarts == 1
