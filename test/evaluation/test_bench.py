"""`openpano bench --bag` and the bench-nodes bag publisher's message handling, on a small bag of
the scaled synthetic rig with its own topics (bgr8, as drivers publish), and bench-nodes' --load
processes."""
import contextlib
import io
import json
import signal
import subprocess
import sys

import numpy as np
import pytest
from support import replay_bags as rb
from support.waiting import wait_until

from openpano_ros.cli.main import main
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.evaluation.bench import bag_groups, convert, serialized
from openpano_ros.evaluation.node_bench import restamped, spawn_bag_publisher
from openpano_ros.ros import cdr, conversions

TOPICS = [f'/rig/cam{i}/image' for i in range(4)]


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp('bench')
    chain = rb.scaled_camchain(root / 'chain.yaml', TOPICS)
    images = rb.synthetic_images(2)
    bag = rb.write_records(root / 'bag', rb.camera_records(TOPICS, rb.stamps(3), images, encodings=['bgr8'] * 4))
    params = root / 'params.yaml'
    params.write_text('stitcher:\n  ros__parameters:\n    erp_width: 320\n    erp_height: 160\n')
    return {'chain': chain, 'bag': bag, 'images': images, 'params': params}


def test_bag_groups_come_from_the_camchain_topics_with_the_bag_encoding(recorded):
    rig = load_camchain(recorded['chain'])
    groups, encoding, compressed = bag_groups(recorded['bag'], rig, 2)
    assert (encoding, compressed, len(groups)) == ('bgr8', False, 2)
    assert all(np.array_equal(a, b) for g, want in zip(groups, recorded['images']) for a, b in zip(g.images, want))
    raw = serialized(groups, encoding, compressed)
    assert all(np.array_equal(a, b) for a, b in zip(convert(raw[1], False), recorded['images'][1]))
    with pytest.raises(ValueError, match='/other/cam0'):
        bag_groups(recorded['bag'], rig, 2, ['/other/cam0', *TOPICS[1:]])


def test_restamping_changes_only_the_stamp():
    image = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    raw = cdr.serialize_image(image, 5, 'cam0', 'bgr8')
    fields = cdr.parse_image(restamped(raw, 1_700_000_000_123_456_789))
    assert fields.stamp == 1_700_000_000_123_456_789 and fields.frame_id == 'cam0' and fields.encoding == 'bgr8'
    assert np.array_equal(conversions.msg_to_image(fields), image)


@pytest.fixture(scope='module')
def benched(recorded, tmp_path_factory):
    """`openpano bench --bag ... --json FILE`: its exit code, printed report and figures."""
    figures = tmp_path_factory.mktemp('bench_json') / 'bench.json'
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(['bench', '--bag', str(recorded['bag']), '--calib', str(recorded['chain']), '--config',
                     str(recorded['params']), '--methods', 'fixed_feather', 'ours', '--groups', '2', '--renders', '6',
                     '--feather-renders', '0', '--baselines', '--sizes', '160x80', '320x160', '--size-renders', '3',
                     '--paced', '--job-runners', 'thread', '--json', str(figures)])
    return code, out.getvalue(), json.loads(figures.read_text()) if figures.exists() else None


def test_bench_on_a_bag_prints_the_breakdown_and_the_budget(recorded, benched):
    code, out, _ = benched
    assert code == 0, out
    assert f'2 groups of bag {recorded["bag"]} (bgr8) of 4 x 320x272 RGB' in out
    assert str(recorded['chain']) in out and '320x160' in out
    lines = {line.split()[0]: line.split()[1:] for line in out.splitlines() if line.startswith('    ')}
    for stage in ('input', 'warp', 'seams', 'seams.wide_try', 'seams.narrow_try', 'margin_strips', 'low_band',
                  'fusion', 'total', 'publish', 'job.exposure', 'gains', 'blend'):
        assert stage in lines, stage
    assert float(lines['input'][0]) > 0  # bgr8 -> RGB on every group
    # wall median, wall P95 and, for a top-level stage, its CPU median (ms)
    assert 'wall median ms' in out and 'CPU median ms' in out
    assert float(lines['input'][2]) > 0 and float(lines['warp'][2]) > 0 and float(lines['total'][2]) > 0
    assert len(lines['seams.wide_try']) == 2 and len(lines['job.exposure']) == 2  # a detail, a job: no CPU column
    assert 'render budget: degrade_level' in out


def test_bench_json_holds_the_printed_figures(benched):
    """--json: the bank build time, per method the latency median / P95 and every stage's wall (and
    top-level CPU) medians, per ERP size the bank build and median latency, as printed."""
    code, out, figures = benched
    assert code == 0 and figures is not None, out
    bank = figures['bank']
    assert (bank['width'], bank['height'], bank['cameras']) == (320, 160, 4)
    assert f'built in {bank["build_s"]:.2f} s' in out and bank['build_s'] > 0
    assert list(figures['methods']) == ['fixed_feather', 'ours']
    for name, method in figures['methods'].items():
        assert 0 < method['latency_median_ms'] <= method['latency_p95_ms']
        assert (f'  {name:14s} median {method["latency_median_ms"]:6.1f} ms  p95 {method["latency_p95_ms"]:6.1f} ms'
                in out)
        printed = out.split(f'  {name} breakdown, unpaced:\n', 1)[1].split('\n\n', 1)[0]
        rows = {line.split()[0]: line.split()[1:] for line in printed.splitlines()[2:] if line.startswith('    ')
                and not line.strip().startswith('render budget')}
        assert set(rows) == set(method['stages']) and {'input', 'warp', 'total', 'publish'} <= set(rows)
        for stage, cells in rows.items():
            got = method['stages'][stage]
            assert cells[:2] == [f'{got["wall_median_ms"]:.2f}', f'{got["wall_p95_ms"]:.2f}'], stage
            assert ('cpu_median_ms' in got) == (len(cells) == 3), stage
            if len(cells) == 3:
                assert cells[2] == ('n/a' if got['cpu_median_ms'] is None else f'{got["cpu_median_ms"]:.2f}'), stage
        assert method['stages']['total']['cpu_median_ms'] > 0
    assert set(figures['methods']['ours']['render_budget']) >= {'degrade_level', 'over_deadline'}
    assert list(figures['sizes']) == ['160x80', '320x160']
    first = figures['sizes']['160x80']['latency_median_ms']
    for size, row in figures['sizes'].items():
        width, height = size.split('x')
        cells = '  '.join(f'{name} {median:7.1f} ms (x{median / first[name]:.2f})'
                          for name, median in row['latency_median_ms'].items())
        assert f'  {int(width):5d}x{int(height):<5d} bank {row["bank_build_s"]:5.1f} s  {cells}' in out
        assert list(row['latency_median_ms']) == ['fixed_feather', 'ours']
        assert min(row['latency_median_ms'].values()) > 0
    assert figures['sizes']['320x160']['bank_build_s'] < 0.01  # the bench's own bank, not built again
    assert figures['paced'] == [] and figures['baselines'] == {} and 'feather' not in figures


def test_the_bag_publisher_republishes_the_bags_poses_with_its_groups(recorded, tmp_path):
    """bench-nodes --bag: a bag recorded beside nav_bridge keeps its poses, restamped with the groups."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.node import Node
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header
    from support.graph import Graph, stamp_of

    from openpano_ros.ros.nodes.common import qos
    stamps = rb.stamps(3)
    poses = [('/pano/nav/pose', 'geometry_msgs/msg/PoseStamped', s + 10,
              cdr.serialize_pose_stamped(s, 'map', [float(k), 0.0, 2.0], [0, 0, 0, 1]))
             for k, s in enumerate(stamps)]
    bag = rb.write_records(tmp_path / 'bag', rb.camera_records(TOPICS, stamps, recorded['images'],
                                                                encodings=['bgr8'] * 4) + poses)
    graph = Graph()
    got = {'pose': [], 'group': []}
    probe = graph.add(Node('probe', context=graph.ctx))
    probe.create_subscription(PoseStamped, '/pano/nav/pose', got['pose'].append, qos('reliable', 100))
    probe.create_subscription(Header, '/pano/group', got['group'].append, qos('reliable', 100))
    for topic in TOPICS:  # the publisher starts when every camera topic has a subscriber
        probe.create_subscription(Image, topic, lambda m: None, qos('reliable', 2))
    graph.start()
    proc = spawn_bag_publisher(str(bag), str(recorded['chain']), 20.0, 3)  # as bench-nodes --bag starts it
    try:
        assert graph.wait_for(lambda: len(got['pose']) >= 8 and len(got['group']) >= 8, 60)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
        graph.close()
    group_stamps = {stamp_of(h) for h in got['group']}
    assert all(stamp_of(m) in group_stamps for m in got['pose'] if stamp_of(m) <= max(group_stamps))
    xs = [m.pose.position.x for m in got['pose']]
    assert set(xs) == {0.0, 1.0, 2.0} and all(b == (a + 1) % 3 for a, b in zip(xs, xs[1:]))


def _running(pid: int) -> bool:
    """Whether `pid` is a live process (not a zombie)."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except OSError:
        return False


def test_load_processes_burn_cpu_and_are_never_left_behind(monkeypatch):
    """bench-nodes --load: busy processes that use a core each, killed when the graph fails to start,
    and killed by the kernel when bench-nodes itself is killed."""
    import time

    from openpano_ros.core.pipeline.job_budget import process_cpu_s
    from openpano_ros.evaluation import node_bench
    started = []
    spawn_load = node_bench._spawn_load
    monkeypatch.setattr(node_bench, '_spawn_load', lambda: started.append(spawn_load()) or started[-1])

    def no_stitcher(*args, **kwargs):
        time.sleep(0.5)
        raise OSError('no stitcher')
    monkeypatch.setattr(node_bench, '_spawn', no_stitcher)
    with pytest.raises(OSError, match='no stitcher'):
        node_bench.run_graph(None, node_bench.GraphOptions(load=2, erp_width=64, erp_height=32), 'calib.yaml',
                             'ours')
    assert len(started) == 2 and all(p.returncode is not None for p in started)  # killed and reaped
    assert not any(_running(p.pid) for p in started)
    # bench-nodes killed (SIGKILL, no finally): its load processes die with it
    parent = subprocess.Popen([sys.executable, '-c', 'import time\nfrom openpano_ros.evaluation.node_bench import '
                               '_spawn_load\nprint(_spawn_load().pid, flush=True)\ntime.sleep(60)'],
                              stdout=subprocess.PIPE, text=True)
    try:
        load = int(parent.stdout.readline())
        cpu_before = process_cpu_s(load)
        wait_until(lambda: process_cpu_s(load) - cpu_before >= 0.1)  # busy
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 5
    while _running(load) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(load)


def test_the_command_lines_default_to_the_options_defaults():
    """`openpano bench` / `bench-nodes` with no flags run the options' defaults (one source of them)."""
    from openpano_ros.cli.main import build_parser
    from openpano_ros.cli.typed import options_from
    from openpano_ros.evaluation.bench import BenchOptions
    from openpano_ros.evaluation.node_bench import GraphOptions, NodeBenchOptions
    parser = build_parser()
    assert options_from(BenchOptions, parser.parse_args(['bench'])) == BenchOptions()
    assert options_from(NodeBenchOptions, parser.parse_args(['bench-nodes'])) == NodeBenchOptions()
    demo = options_from(GraphOptions, parser.parse_args(['demo', '--rate', '10']))
    assert (demo.seconds, demo.groups, demo.rate, demo.load, demo.bag) == (10.0, 6, 10.0, 0, '')  # demo's own defaults
    flags = options_from(BenchOptions, parser.parse_args(['bench', '--methods', 'ours', '--paced', '--sizes', '64x32']))
    assert (flags.methods, flags.paced, flags.sizes, flags.renders) == (('ours',), (), ('64x32',), 60)


def test_the_stitchers_levels_over_the_window_count_each_and_keep_the_first_warning():
    from openpano_ros.evaluation.node_bench import levels_line, window_levels
    levels = [(9.0, 'WARN', 'before the window'), (10.0, 'OK', '20.00 Hz'), (12.5, 'WARN', 'state jobs starved'),
              (13.0, 'WARN', 'later'), (14.0, 'OK', '20.00 Hz'), (20.0, 'ERROR', 'after the window')]
    summary = window_levels(levels, 10.0, 20.0)
    assert summary == {'counts': {'OK': 2, 'WARN': 2}, 'first': {'WARN': (2.5, 'state jobs starved')}}
    assert levels_line(summary) == ('stitcher diagnostics over the window: OK 2, WARN 2 (first at 2.5 s: '
                                    'state jobs starved)')
    assert levels_line(window_levels([], 0.0, 1.0)).endswith('none received')


def test_the_probe_stops_spinning_before_its_node_is_destroyed():
    """A node destroyed while the executor thread builds its wait set raises in that thread
    (InvalidHandle, seen once in a loaded suite): close stops the thread first."""
    import time

    from openpano_ros.evaluation.node_bench import Probe
    probe = Probe()
    spins, destroyed = [], []
    spin_once, destroy_node = probe.executor.spin_once, probe.node.destroy_node
    probe.executor.spin_once = lambda **kw: (spins.append(time.monotonic()), spin_once(**kw))
    probe.node.destroy_node = lambda: (destroyed.append(time.monotonic()), time.sleep(0.2), destroy_node())
    wait_until(lambda: spins)
    probe.close()
    assert spins and destroyed and all(t < destroyed[0] for t in spins)
