"""Process settings for large frames: the GIL switch interval and glibc's allocator thresholds."""
import platform
import subprocess
import sys

import pytest


def test_tuning_shortens_the_gil_switch_interval():
    code = ('import sys\n'
            'from openpano_ros.core.pipeline.process_tuning import GIL_SWITCH_INTERVAL_S, tune_for_large_frames\n'
            'assert sys.getswitchinterval() == 0.005\n'
            'tune_for_large_frames()\n'
            'assert sys.getswitchinterval() == GIL_SWITCH_INTERVAL_S == 0.0005\n')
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
