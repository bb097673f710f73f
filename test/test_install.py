"""Install the package into a prefix the way colcon does (ament_python) and check the ROS layout."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from support.launch_file import launch_names

REPO = Path(__file__).resolve().parents[1]
EXECUTABLES = ('camera_group', 'stitcher', 'nav_bridge')


def _colcon() -> str:
    pytest.importorskip('colcon_core', reason='colcon is not installed (pip install colcon-core colcon-ros '
                                              'colcon-python-setup-py colcon-recursive-crawl catkin_pkg)')
    pytest.importorskip('colcon_ros', reason='colcon-ros is not installed')
    exe = Path(sys.executable).with_name('colcon')
    return str(exe) if exe.exists() else shutil.which('colcon') or pytest.skip('no colcon executable')


def _source_state() -> dict:
    egg = REPO / 'openpano_ros.egg-info'
    return {'dirs': {p.name for p in REPO.iterdir() if p.name in ('build', 'install', 'log')},
            'egg': egg.stat().st_mtime_ns if egg.exists() else None}


def test_colcon_install_layout(tmp_path):
    colcon = _colcon()
    before = _source_state()
    env = {k: v for k, v in os.environ.items() if not k.startswith(('COLCON', 'AMENT_PREFIX'))}
    result = subprocess.run([colcon, '--log-base', str(tmp_path / 'log'), 'build', '--merge-install',
                             '--base-paths', str(REPO), '--build-base', str(tmp_path / 'build'),
                             '--install-base', str(tmp_path / 'install')],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    prefix = tmp_path / 'install'
    for name in EXECUTABLES:
        exe = prefix / 'lib' / 'openpano_ros' / name
        assert exe.is_file() and os.access(exe, os.X_OK), exe
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'openpano_ros').is_file()
    share = prefix / 'share' / 'openpano_ros'
    for path in ('package.xml', 'config/fastdds_large_shm.xml', 'config/stitcher.yaml',
                 'config/camera_group.yaml', 'calib/openpano_rig.yaml'):
        assert (share / path).is_file(), path
    # the launch file and everything it names
    names = launch_names(share / 'launch' / 'openpano.launch.py')
    for executable, params_file in names['PARAMS_FILES'].items():
        assert os.access(prefix / 'lib' / names['PACKAGE'] / executable, os.X_OK), executable
        assert (share / 'config' / params_file).is_file(), params_file
    assert (share / 'config' / names['FASTDDS_PROFILE']).is_file()
    # the installed package finds its data through the ament index
    site = next(prefix.glob('lib/python3*/site-packages'))
    code = ('import openpano_ros, openpano_ros.paths as p, openpano_ros.ros.nodes.stitcher as s; '
            'print(openpano_ros.__file__); print(p.default_calib()); print(p.fastdds_profile())')
    env = dict(env, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site), PYTHONNOUSERSITE='1')
    out = subprocess.run([sys.executable, '-c', code], env=env, cwd=tmp_path, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    module, calib, profile = out.stdout.split()
    assert calib == str(share / 'calib' / 'openpano_rig.yaml')
    assert profile == str(share / 'config' / 'fastdds_large_shm.xml')
    # colcon built out of tree: nothing was written into the repository
    assert _source_state() == before
