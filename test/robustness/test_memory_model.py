"""The memory model (issue 33 defect 6): the estimate against the RSS growth measured in a fresh
process, and a configuration over the limit refused at start-up with the figure, before anything
is allocated (8192x4096 grew replay past 5 GB)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from openpano_ros.cli.main import main
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.pipeline.memory_model import CALIBRATION, DEFAULT_SHARE, MIB, estimate, limit_bytes
from openpano_ros.paths import default_calib

FACTOR = 1.5  # the estimate is within this factor of the measured growth
MEASURE = """
import json, sys
import numpy as np
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.pipeline.assembly import assemble
from openpano_ros.core.pipeline.group import Group
from openpano_ros.paths import default_calib

def status(key):
    return next(int(line.split()[1]) * 1024 for line in open('/proc/self/status') if line.startswith(key))

method, width = sys.argv[1], int(sys.argv[2])
rig = load_camchain(default_calib())
images = [np.random.default_rng(0).integers(0, 255, (c.height, c.width, 3), np.uint8) for c in rig.cameras]
base = status('VmRSS')
pipeline = assemble({'erp_width': width, 'erp_height': width // 2, 'method': method, 'job_runner': 'thread'}, rig=rig)
for i in range(8):
    pipeline.scheduler.process(Group(1_000_000_000 + i * 50_000_000, images))
    pipeline.scheduler.wait_for_jobs(120)
print(json.dumps(status('VmHWM') - base))
pipeline.close()
"""


def measured_growth(method: str, width: int) -> int:
    """Peak RSS growth of assemble() and 8 renders in a fresh process (the CALIBRATION procedure)."""
    result = subprocess.run([sys.executable, '-c', MEASURE, method, str(width)], capture_output=True, text=True,
                            timeout=600, check=True)
    return json.loads(result.stdout.splitlines()[-1])


@pytest.mark.parametrize('method', ['fixed_feather', 'depth'])
@pytest.mark.parametrize('width', [640, 1280])
def test_estimate_is_within_a_factor_of_the_measured_growth(method, width):
    rig = load_camchain(default_calib())
    need = estimate(rig, width, width // 2, method, job_runner='thread')
    model = need.bank + need.tables  # the measurement holds no camera group in flight
    growth = measured_growth(method, width)
    assert growth / FACTOR < model < growth * FACTOR, (model / MIB, growth / MIB)
    assert need.buffers == 4 * 4 * 1280 * 1088 * 3  # queue 2 + 2 groups of four 1280x1088 RGB images


def test_a_method_without_calibration_gets_an_upper_bound():
    rig = load_camchain(default_calib())
    unknown = estimate(rig, 1280, 640, 'a_new_method').total
    assert all(unknown >= estimate(rig, 1280, 640, method).total for method in CALIBRATION)


def test_default_limit_is_a_share_of_the_available_memory():
    with open('/proc/meminfo') as meminfo:
        available = next(int(line.split()[1]) * 1024 for line in meminfo if line.startswith('MemAvailable'))
    limit, source = limit_bytes(0)
    assert abs(limit - DEFAULT_SHARE * available) < 0.05 * available and 'available' in source
    assert limit_bytes(512) == (512 * MIB, 'memory_limit_mb 512')


def test_calib_check_prints_the_estimate_and_refuses_8192_under_a_small_limit(tmp_path, capsys):
    assert main(['calib-check', default_calib(), '--out', str(tmp_path / 'c.png'), '--width', '640']) == 0
    [line] = [x for x in capsys.readouterr().out.splitlines() if x.startswith('memory: ')]
    assert 'ERP 640x320, 4 cameras, method depth: needs about' in line and 'bank 34' in line
    assert main(['calib-check', default_calib(), '--out', str(tmp_path / 'c.png'), '--width', '8192',
                 '--memory-limit-mb', '2000']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'ERP 8192x4096, 4 cameras, method depth: needs about 10059 MiB' in err
    assert 'limit 2000 MiB (memory_limit_mb 2000): refused' in err


def test_stitcher_refuses_8192_before_allocating():
    """The node: one line with the figure, status 2, and the process never grew near the estimate."""
    env = {k: v for k, v in os.environ.items() if k != 'OPENPANO_DEBUG'}
    # a fresh parent reports the stitcher's own peak RSS (this process's RUSAGE_CHILDREN holds every earlier child's)
    measure = ('import resource, subprocess, sys; code = subprocess.call(sys.argv[1:], stdout=subprocess.DEVNULL); '
               'print(code, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)')
    result = subprocess.run([sys.executable, '-c', measure, sys.executable, '-m', 'openpano_ros.ros.nodes.stitcher',
                             '--ros-args', '-p', 'erp_width:=8192', '-p', 'erp_height:=4096', '-p',
                             'memory_limit_mb:=1000'], capture_output=True, text=True, timeout=120, env=env)
    code, max_rss_kib = map(int, result.stdout.split())
    assert code == 2 and 'Traceback' not in result.stderr
    [line] = [x for x in result.stderr.splitlines() if not x.startswith('[')]
    assert line.startswith('Stitcher: error: ERP 8192x4096, 4 cameras, method depth: needs about ')
    assert line.endswith('limit 1000 MiB (memory_limit_mb 1000): refused (a smaller ERP, or a larger '
                         'memory_limit_mb)')
    assert max_rss_kib * 1024 < 1000 * MIB


def test_replay_refuses_8192_from_its_config(tmp_path, capsys):
    config = tmp_path / 'stitcher.yaml'
    config.write_text('stitcher:\n  ros__parameters:\n    erp_width: 8192\n    erp_height: 4096\n'
                      '    memory_limit_mb: 1000\n')
    bag = Path(__file__).resolve().parents[1] / 'no_such_bag'
    assert main(['replay', str(bag), '--out', str(tmp_path / 'out'), '--config', str(config)]) == 2
    err = capsys.readouterr().err
    assert 'ERP 8192x4096' in err and 'refused' in err
