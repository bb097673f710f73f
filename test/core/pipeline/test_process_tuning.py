"""Process settings for large frames (core.pipeline.process_tuning): GIL switch interval, allocator."""
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from openpano_ros.paths import SHM_DIR


def test_tuning_shortens_the_gil_switch_interval_and_keeps_opencv_on_one_thread():
    code = ('import sys, cv2\n'
            'from openpano_ros.core.pipeline.process_tuning import GIL_SWITCH_INTERVAL_S, tune_for_large_frames\n'
            'assert sys.getswitchinterval() == 0.005\n'
            'tune_for_large_frames()\n'
            'assert sys.getswitchinterval() == GIL_SWITCH_INTERVAL_S == 0.0005 and cv2.getNumThreads() == 1\n')
    subprocess.run([sys.executable, '-c', code], check=True)


@pytest.mark.skipif(platform.system() != 'Linux' or platform.libc_ver()[0] != 'glibc', reason='glibc only')
def test_large_buffers_reuse_heap_pages_after_tuning():
    """A freed 4 MB buffer comes back without fresh page faults once the allocator is tuned."""
    code = ('import resource, sys\n'
            'import numpy as np\n'
            'from openpano_ros.core.pipeline.process_tuning import reuse_freed_frames\n'
            'if sys.argv[1] == "tuned":\n'
            '    assert reuse_freed_frames()\n'
            'def faults():\n'
            '    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n'
            'np.ones(4 << 20, np.uint8)\n'
            'before = faults()\n'
            'for _ in range(20):\n'
            '    np.ones(4 << 20, np.uint8)\n'
            'print(faults() - before)\n')

    def run(mode):
        out = subprocess.run([sys.executable, '-c', code, mode], check=True, capture_output=True, text=True)
        return int(out.stdout.strip())
    assert run('tuned') < 100 < run('default')  # 20 x 1024 pages would fault without reuse


@pytest.mark.skipif(platform.system() != 'Linux' or platform.libc_ver()[0] != 'glibc', reason='glibc only')
def test_freed_frames_kept_by_the_tuned_heap_are_released_after_a_backlog():
    """A backlog's frames, freed below later small allocations, stay in the tuned heap until
    release_freed_memory hands them back."""
    code = ('import numpy as np\n'
            'from openpano_ros.core.pipeline.process_tuning import release_freed_memory, reuse_freed_frames\n'
            'def rss_mb():\n'
            '    return int(next(l for l in open("/proc/self/status") if l.startswith("VmRSS")).split()[1]) >> 10\n'
            'assert reuse_freed_frames()\n'
            'base = rss_mb()\n'
            'frames = [np.ones(4 << 20, np.uint8) for _ in range(40)]\n'
            'small = [np.ones(1000, np.uint8) for _ in range(2000)]\n'
            'del frames\n'
            'kept = rss_mb()\n'
            'assert release_freed_memory()\n'
            'print(base, kept, rss_mb())\n')
    out = subprocess.run([sys.executable, '-c', code], check=True, capture_output=True, text=True)
    base, kept, released = map(int, out.stdout.split())
    assert kept - base > 120  # 160 MB of frames kept after free
    assert released - base < 40


@pytest.mark.skipif(not SHM_DIR.is_dir(), reason=f'no {SHM_DIR}')
def test_tuning_removes_a_dead_processs_segment_from_the_shared_memory_directory():
    name = f'fastrtps_{os.getpid():016x}'  # no live participant's: theirs are random 64-bit ids
    segment = SHM_DIR / name
    segment.write_bytes(bytes(1 << 20))
    lock = SHM_DIR / f'{name}_el'
    lock.touch()
    os.utime(lock, (time.time() - 3600,) * 2)
    try:
        code = ('from openpano_ros.core.pipeline.process_tuning import tune_for_large_frames\n'
                'print(*tune_for_large_frames(), sep="\\n")\n')
        out = subprocess.run([sys.executable, '-c', code], check=True, capture_output=True, text=True)
        assert not segment.exists() and not lock.exists()
        assert out.stdout.startswith('removed ') and ' segments (' in out.stdout.splitlines()[0]
    finally:
        segment.unlink(missing_ok=True)
        lock.unlink(missing_ok=True)


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's reaper may be slow)."""
    try:
        return Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0] != 'Z'
    except OSError:
        return False


CHILD = ('import os, sys, time\n'
         'from openpano_ros.core.pipeline.process_tuning import END_WITH_PARENT_ENV, end_with_parent\n'
         'end_with_parent()\n'
         'print(os.getpid(), END_WITH_PARENT_ENV in os.environ, flush=True)\n'
         'time.sleep(600)\n')


@pytest.mark.skipif(platform.system() != 'Linux', reason='PR_SET_PDEATHSIG is Linux')
def test_a_child_given_its_parents_pid_ends_when_the_parent_is_killed():
    parent = ('import os, subprocess, sys, time\n'
              'from openpano_ros.core.pipeline.process_tuning import END_WITH_PARENT_ENV\n'
              'subprocess.Popen([sys.executable, "-c", sys.argv[1]], '
              'env=dict(os.environ, **{END_WITH_PARENT_ENV: str(os.getpid())}))\n'
              'time.sleep(600)\n')
    # SIGINT ignored, as in the background of a script: the child must interrupt all the same
    proc = subprocess.Popen([sys.executable, '-c', parent, CHILD], stdout=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert proc.stdout is not None
    pid, inherited = proc.stdout.readline().split()
    assert inherited == 'False' and _running(int(pid))  # its own children would not inherit it
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 60
    while _running(int(pid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(int(pid))


@pytest.mark.skipif(platform.system() != 'Linux', reason='PR_SET_PDEATHSIG is Linux')
def test_a_child_whose_named_parent_has_gone_exits_at_once():
    env = dict(os.environ, OPENPANO_END_WITH_PARENT='1')  # its parent is this process, not pid 1
    out = subprocess.run([sys.executable, '-c', CHILD], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 130 and out.stdout == ''
