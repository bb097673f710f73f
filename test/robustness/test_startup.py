"""Start-up failures of the nodes (issue 33 defects 1, 2): one line naming the parameter, file or
topic, exit status 2, no traceback and no hang, whatever the half-built node had started."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from support import replay_bags as rb

from openpano_ros.cli.main import main

CALIB = Path(__file__).resolve().parents[2] / 'calib' / 'openpano_rig.yaml'
SMALL = ['-p', 'erp_width:=160', '-p', 'erp_height:=80', '-p', 'method:=fixed_feather']


def start_node(node: str, *ros_args: str) -> subprocess.CompletedProcess:
    """Run a node's main() in a fresh interpreter (120 s is the hang detector)."""
    env = {**os.environ, 'PYTHONUNBUFFERED': '1'}
    env.pop('OPENPANO_DEBUG', None)
    return subprocess.run([sys.executable, '-m', f'openpano_ros.ros.nodes.{node}', '--ros-args', *ros_args],
                          capture_output=True, text=True, timeout=120, env=env)


def assert_one_line(result: subprocess.CompletedProcess, node_class: str, *fragments: str) -> str:
    """Status 2, no traceback, and one error line (after the node's or rcl's own log lines) with `fragments`."""
    assert result.returncode == 2, result.stderr
    assert 'Traceback' not in result.stdout + result.stderr
    errors = [line for line in result.stderr.splitlines() if not line.startswith('[')]
    assert len(errors) == 1 and errors[0].startswith(f'{node_class}: error: '), result.stderr
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    assert ', at /' not in errors[0]  # rcl's C source locations are left out
    return errors[0]


@pytest.mark.parametrize('value, fragments', [
    ('-5', ('erp_width', 'out of range', '16', '16384', '-5')),
    ('abc', ('erp_width', "'abc'", 'INTEGER')),
])
def test_stitcher_bad_parameter_is_one_line_and_status_2(value, fragments):
    assert_one_line(start_node('stitcher', '-p', f'erp_width:={value}'), 'Stitcher', *fragments)


def test_stitcher_invalid_camchain_topic_names_the_file_and_camera(tmp_path):
    data = yaml.safe_load(CALIB.read_text())
    data['cam2']['rostopic'] = 'not a topic!!'
    calib = tmp_path / 'rig.yaml'
    calib.write_text(yaml.safe_dump(data))
    assert_one_line(start_node('stitcher', '-p', f'calib:={calib}', *SMALL), 'Stitcher',
                    f'{calib}: cam2.rostopic: ', 'not a topic!!')


def test_stitcher_invalid_topic_after_the_pipeline_started_does_not_hang():
    """`image_topics` is checked by rclpy when the subscriptions are made, after the job processes
    and their threads exist: still one line, status 2, and the process ends."""
    topics = "['/a/image', '/b/image', 'bad topic!', '/d/image']"
    result = start_node('stitcher', '-p', f'image_topics:={topics}', '-p', 'method:=depth', '-p', 'erp_width:=160',
                        '-p', 'erp_height:=80')
    assert_one_line(result, 'Stitcher', "image_topics[2]: 'bad topic!' is not a ROS topic name: character ' ' at 3")
    # the memory model's line was logged before anything was allocated (issue 33 defect 6)
    assert '[stitcher]: ERP 160x80, 4 cameras, method depth: needs about ' in result.stderr


def test_unparsable_ros_arguments_are_one_line():
    assert_one_line(start_node('stitcher', '-p', 'erp_width'), 'Stitcher', 'erp_width')


@pytest.mark.parametrize('node, node_class, parameter', [
    ('camera_group', 'CameraGroup', 'rate_hz:=fast'),
    ('nav_bridge', 'NavBridge', 'poll_rate_hz:=fast'),
])
def test_other_nodes_bad_parameter_is_one_line(node, node_class, parameter):
    assert_one_line(start_node(node, '-p', parameter), node_class, parameter.split(':=')[0], "'fast'")


def replay(capsys, *args: str) -> tuple[int, str]:
    capsys.readouterr()
    rc = main(['replay', *args])
    return rc, capsys.readouterr().err


@pytest.mark.parametrize('text, expected', [
    ('stitcher:\n  method: ours\n', 'stitcher: no ros__parameters (a ROS 2 params file is stitcher: '
     'ros__parameters: {name: value}; the node would not read this file)'),
    ('method: ours\n', 'no stitcher parameters (expected a node key /**/stitcher, stitcher, /stitcher, /** with '
     'ros__parameters under it)'),
    ('camera_group:\n  ros__parameters:\n    rate_hz: 5.0\n', 'no stitcher parameters'),
])
def test_replay_config_without_ros_parameters_names_the_file(tmp_path, capsys, text, expected):
    """Issue 33 defect 7: such a file was taken (or ignored) silently; the node would not read it."""
    config = tmp_path / 'params.yaml'
    config.write_text(text)
    rc, err = replay(capsys, str(tmp_path / 'bag'), '--out', str(tmp_path / 'out'), '--config', str(config))
    assert rc == 2 and err.count('\n') == 1
    assert err.startswith(f'openpano replay: error: {config}: {expected}')


def test_replay_out_under_an_existing_file_names_the_option(tmp_path, capsys):
    """Issue 33 defect 14: '[Errno 17] File exists' without naming --out."""
    (tmp_path / 'x.yaml').write_text('a: 1\n')
    bag = tmp_path / 'bag'
    bag.mkdir()
    for option in ('--out', '--export', '--png-dir'):
        target = tmp_path / 'x.yaml' / 'sub' / 'out'
        args = ['--out', str(tmp_path / 'o')] if option != '--out' else []
        rc, err = replay(capsys, str(bag), *args, option, str(target))
        assert rc == 2 and err == (f'openpano replay: error: {option} {target}: {tmp_path / "x.yaml"} is a file, '
                                   'not a folder\n')


@pytest.fixture(scope='module')
def long_bag(tmp_path_factory):
    """A scaled-rig bag of 400 groups (20 s at 20 Hz): a replay of it is still running when Ctrl-C comes."""
    root = tmp_path_factory.mktemp('interrupt')
    topics = [f'/cam{i}/image_raw' for i in range(4)]
    chain = rb.scaled_camchain(root / 'chain.yaml', topics)
    rng = np.random.default_rng(0)
    images = [[rng.integers(0, 255, (272, 320, 3), np.uint8) for _ in range(4)] for _ in range(2)]
    return chain, rb.write_records(root / 'bag', rb.camera_records(topics, rb.stamps(400), images))


def job_processes_of(pid: int) -> list[int]:
    """Children of `pid` (any of its threads') whose command line names a job lane (core.pipeline.job_process)."""
    found = []
    for task in Path(f'/proc/{pid}/task').glob('*'):
        try:
            children = (task / 'children').read_text().split()
        except OSError:
            continue
        for child in children:
            try:
                if b'openpano-job-lane=' in Path(f'/proc/{child}/cmdline').read_bytes():
                    found.append(int(child))
            except OSError:
                continue
    return found


def answer_sigint() -> None:
    """In the child before exec: SIGINT at its default, as at a terminal (a suite started in the background
    of a non-interactive shell inherits it ignored, and the replay would rightly ignore it too)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupted_replay(long_bag, tmp_path, when) -> subprocess.CompletedProcess:
    """`openpano replay` of `long_bag` in a process group of its own, sent a terminal's Ctrl-C (SIGINT to
    the whole group) as soon as `when(pid)` is true (polled every millisecond, for 120 s at most)."""
    chain, bag = long_bag
    env = {k: v for k, v in os.environ.items() if k != 'OPENPANO_DEBUG'}
    process = subprocess.Popen([sys.executable, '-m', 'openpano_ros.cli.main', 'replay', str(bag), '--calib',
                                str(chain), '--out', str(tmp_path / 'out'), '--erp-size', '320', '160',
                                '--rate', '20', '--no-progress'], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env=env, start_new_session=True, preexec_fn=answer_sigint)
    deadline = time.monotonic() + 120
    while not when(process.pid) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.001)
    os.killpg(process.pid, signal.SIGINT)
    out, err = process.communicate(timeout=120)
    return subprocess.CompletedProcess(process.args, process.returncode, out, err)


def assert_clean_interrupt(result: subprocess.CompletedProcess) -> None:
    assert result.returncode == 130, result.stderr
    assert 'Traceback' not in result.stderr and 'Fatal Python error' not in result.stderr, result.stderr
    assert len(result.stderr.splitlines()) == 1 and 'interrupted' in result.stderr, result.stderr


def test_ctrl_c_while_a_job_process_starts(long_bag, tmp_path):
    """Issue 33 defect 12: the terminal's SIGINT reached a job process still starting its
    interpreter ('Fatal Python error: init_import_site', a KeyboardInterrupt traceback). A job
    process now has a process group of its own, out of reach of the terminal's SIGINT."""
    groups = []

    def job_process_started(pid: int) -> bool:
        children = job_processes_of(pid)
        for child in children:
            try:
                groups.append((os.getpgid(pid), os.getpgid(child)))
            except ProcessLookupError:  # ended meanwhile
                pass
        return bool(children)
    assert_clean_interrupt(interrupted_replay(long_bag, tmp_path, job_process_started))
    assert groups and all(parent != child for parent, child in groups)


def loaded(library: str):
    def when(pid: int) -> bool:
        try:
            return library in Path(f'/proc/{pid}/maps').read_text()
        except OSError:
            return False
    return when


@pytest.mark.parametrize('library', ['_multiarray_umath', 'cv2'])
def test_ctrl_c_while_the_command_imports(long_bag, tmp_path, library):
    """Issue 33 defect 12: Ctrl-C in the first second (the subcommands importing numpy, OpenCV, ...)
    left a KeyboardInterrupt traceback; now one line and status 130."""
    assert_clean_interrupt(interrupted_replay(long_bag, tmp_path, loaded(library)))
