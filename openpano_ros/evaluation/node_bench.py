"""`openpano bench-nodes`: node-level benchmark over real DDS between processes.

For each method: a camera_group process publishes the synthetic rig (4 x 1088x1280 rgb8 by
default) at 20 Hz with its true pose per group on the stitcher's pose_topic (as nav_bridge would;
`--no-poses`: none), a stitcher process renders /pano/erp, and this process subscribes /pano/group
and /pano/erp. After a warm-up, for `--seconds` it measures at the subscriber:
  * output rate: ERPs received per second;
  * drop %: groups published in the window without an ERP (with their stamp) at the subscriber;
  * latency: ERP receive time minus the group stamp (capture clock), median and P95;
  * the stitcher's own render median (its last /diagnostics: the last 600 outputs, 30 s) and its counts
    over the window (input, published, dropped, late, incomplete, skipped), which tell a drop in
    the stitcher's queue from an image or ERP lost on the way;
  * drift (evaluation.soak): RSS of camera_group, stitcher, its job process and this probe at the
    start and end of the window and its growth per minute, drops and latency per `--slice-s`
    slice, and the 30-minute soak's thresholds checked (RSS growth <= 5 %, slices <= 0.1 % drop and
    <= 50 ms median latency);
  * CPU cores of each process over the window (evaluation.soak.CpuSampler: user + system time of all
    its threads from /proc over the window's wall time): camera_group or bag publisher, stitcher, its
    job processes, this probe and the `--load` processes; and the stitcher's by thread
    (ThreadCpuSampler): its render thread and render helpers, the main thread (executor: image
    intake, timers, diagnostics), Fast DDS's threads, the layer builds and the job lanes.
`--load N` starts N busy processes (a Python spin loop each) at normal priority with the graph and
stops them with it, to compete for the CPU as the drone's other software would.
With `--bag`, a publisher process (`python -m openpano_ros.cli.bench_nodes publish-bag`)
replaces camera_group: it reads the bag's first `--groups` complete groups on the camchain's
topics, serializes them once (ros.conversions, the bag's encoding) and publishes them looped at
`--rate`, restamped to the wall clock (only the stamp bytes change), with /pano/group and the
bag's own poses on pose_topic where it records them, costing little CPU like a C++ driver.
Processes use the shipped large-SHM Fast DDS profile unless FASTRTPS_DEFAULT_PROFILES_FILE is set.

Longer than most modules (~430 lines): the benchmark's processes (the bag publisher's code is here, run
as its own process), its measurement and its report.
"""
from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

from openpano_ros.core.pipeline.process_tuning import END_WITH_PARENT_ENV, tune_for_large_frames
from openpano_ros.core.pipeline.settings import SETTINGS
from openpano_ros.core.pipeline.statistics import OutputStatistics
from openpano_ros.evaluation.soak import (
    CPU_COLUMNS,
    CpuSampler,
    RssSampler,
    ThreadCpuSampler,
    cpu_cores,
    drift_lines,
    format_cores,
    format_cpu,
    format_threads,
    graph_processes,
    sampling_period_s,
    window_drift,
)
from openpano_ros.paths import default_calib
from openpano_ros.ros.cdr import parse_image
from openpano_ros.ros.conversions import stamp_ns

# a busy process of `--load`: killed when its parent ends (Linux PR_SET_PDEATHSIG), even by SIGKILL
LOAD_CODE = ('import ctypes, os, signal, sys\n'
             'ctypes.CDLL(None).prctl(1, signal.SIGKILL)\n'
             'if os.getppid() != int(sys.argv[1]):\n'
             '    sys.exit()\n'  # the parent ended before the prctl
             'while True:\n'
             '    pass\n')
STARTUP_S = 120.0  # the longest wait for the stitcher's subscriptions and its first ERP (a cold start
# compiles the numba kernels: 19 s measured in a fresh clone)
LEVEL_NAMES = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}  # diagnostic_msgs/DiagnosticStatus levels
WINDOW_COUNTS = ('input_groups', 'published', 'dropped', 'late', 'incomplete_groups', 'skipped_groups',
                 'poses_received', 'jobs_accepted_depth', 'jobs_accepted_transport')


@dataclass(frozen=True)
class GraphOptions:
    """What `run_graph` starts and measures (the `openpano bench-nodes` flags; `demo` sets some)."""

    rate: float = 20.0  # camera group rate (Hz)
    groups: int = 8  # synthetic sequence length, or bag groups (looped)
    cache_dir: str = ''  # synthetic cache ('': $OPENPANO_CACHE or ~/.cache)
    erp_width: int = 1280
    erp_height: int = 640
    seconds: float = 30.0  # measured seconds
    warmup: float = 3.0  # seconds after the first ERP before measuring
    bag: str = ''  # recorded bag published as the camera input ('': the synthetic scene)
    no_poses: bool = False  # synthetic input: no rig poses on the stitcher's pose_topic
    slice_s: float = 300.0  # drops and median latency also per slice of this many seconds
    load: int = 0  # busy processes competing for the CPU while the graph runs


@dataclass(frozen=True)
class NodeBenchOptions(GraphOptions):
    """What `bench_nodes` runs: the graph of each method."""

    methods: tuple[str, ...] = ('fixed_feather', 'ours', 'depth')
    calib: str = ''  # Kalibr camchain ('': the installed rig)
    stitcher_param: tuple[str, ...] = ()  # extra stitcher parameters NAME:=VALUE


def _ros_args(params: dict) -> list[str]:
    args = ['--ros-args', '--log-level', 'warn']
    for key, value in params.items():
        if value == '':
            continue  # rcl cannot parse an empty override; '' is every string parameter's default
        if isinstance(value, bool):
            value = 'true' if value else 'false'
        args += ['-p', f'{key}:={value}']
    return args


def _spawn(module: str, params: dict, extra: Sequence[str] = ()) -> subprocess.Popen:
    cmd = [sys.executable, '-m', module, *_ros_args(params)]
    for item in extra:
        cmd += ['-p', item]
    return subprocess.Popen(cmd, env=_child_env(), start_new_session=True)


def _child_env() -> dict[str, str]:
    """A graph process's environment: unbuffered, and ended (SIGINT) with this process, even when this
    one is killed (`process_tuning.end_with_parent`)."""
    return dict(os.environ, PYTHONUNBUFFERED='1', **{END_WITH_PARENT_ENV: str(os.getpid())})


def _stop(proc: subprocess.Popen) -> None:
    """Ctrl-C, then wait; a process that does not exit within 10 s is killed."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _spawn_load() -> subprocess.Popen:
    """One busy process of `--load` at this process's priority, in a session of its own (a terminal's
    Ctrl-C reaches only bench-nodes, which kills it)."""
    return subprocess.Popen([sys.executable, '-c', LOAD_CODE, str(os.getpid())], stdin=subprocess.DEVNULL,
                            start_new_session=True)


def prepare_synthetic(calib: str, groups: int, cache_dir: str, log=print) -> None:
    """Render (first run) or check the cached synthetic sequence, in this process, before any node runs."""
    from openpano_ros.core.geometry.rig import load_camchain
    from openpano_ros.ros.nodes.camera_sources import SyntheticSource
    SyntheticSource(load_camchain(calib), 'near', groups, cache_dir=cache_dir or None, progress=log)


class ExecutorThread:
    """`executor` spun in a daemon thread until `stop()` or until `context` is shut down (an error
    raised by that shutdown ends it). Stop it before destroying the executor's nodes: a node
    destroyed while the thread builds its wait set raises there."""

    def __init__(self, executor, context, timeout_sec: float = 0.05) -> None:
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._spin, args=(executor, context, timeout_sec), daemon=True)
        self._thread.start()

    def _spin(self, executor, context, timeout_sec: float) -> None:
        while context.ok() and not self._stopping.is_set():
            try:
                executor.spin_once(timeout_sec=timeout_sec)
            except Exception:
                if not context.ok():
                    return
                raise

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stopping.set()
        self._thread.join(timeout=timeout_s)


class Probe:
    """Subscriber of /pano/group and /pano/erp in its own context and executor thread."""

    def __init__(self, on_erp=None, on_coverage=None) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from sensor_msgs.msg import Image
        from std_msgs.msg import Header

        from openpano_ros.ros.nodes.common import qos
        self.ctx = Context()
        self.ctx.init()
        self.node = Node('openpano_bench_probe', context=self.ctx)
        self.groups: list[tuple[float, int]] = []  # (receive monotonic, stamp)
        self.erps: list[tuple[float, int, int]] = []  # (receive monotonic, stamp, receive wall ns)
        self.diagnostics: dict = {}
        self.depth_updates: list[tuple[float, int]] = []  # (receive monotonic, depth updates of all overlaps)
        self.levels: list[tuple[float, str, str]] = []  # (receive monotonic, level name, message) of the stitcher's
        self.node.create_subscription(Header, '/pano/group', self._on_group, qos('reliable', 50))
        self.node.create_subscription(Image, '/pano/erp', self._on_erp, qos('reliable', 5), raw=True)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, qos('reliable', 10))
        self.on_erp = on_erp
        if on_coverage is not None:
            self.node.create_subscription(Image, '/pano/erp/coverage', on_coverage,
                                          qos('reliable', 1, transient_local=True))
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._spinning = ExecutorThread(self.executor, self.ctx)

    def _on_group(self, msg) -> None:
        self.groups.append((time.monotonic(), stamp_ns(msg)))

    def _on_erp(self, raw: bytes) -> None:
        fields = parse_image(raw)
        self.erps.append((time.monotonic(), fields.stamp, time.time_ns()))
        if self.on_erp is not None:
            self.on_erp(fields, len(self.erps) - 1)

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith('/stitcher:'):
                self.diagnostics = values = {kv.key: kv.value for kv in status.values}
                updates = [int(v) for k, v in values.items() if k.startswith('depth_updates_overlap')]
                if updates:  # a method with depth maps
                    self.depth_updates.append((time.monotonic(), sum(updates)))
                self.levels.append((time.monotonic(), LEVEL_NAMES.get(status.level[0], '?'), status.message))

    def reset(self) -> None:
        self.groups.clear()
        self.erps.clear()
        self.diagnostics = {}
        self.depth_updates.clear()
        self.levels.clear()

    def close(self) -> None:
        self._spinning.stop()
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.ctx.try_shutdown()
        self.executor.shutdown()


def spawn_bag_publisher(bag: str, calib: str, rate: float, groups: int) -> subprocess.Popen:
    """The bag publisher process of `--bag` (cli.bench_nodes publish-bag: `publish_bag`), in a session of its own."""
    cmd = [sys.executable, '-m', 'openpano_ros.cli.bench_nodes', 'publish-bag', bag, '--calib', calib,
           '--rate', str(rate), '--groups', str(groups)]
    return subprocess.Popen(cmd, env=_child_env(), start_new_session=True)


def restamped(raw: bytes, stamp: int) -> bytes:
    """A serialized message that starts with a header (Image, CompressedImage, PoseStamped) with
    another header stamp (bytes 4..12 after the CDR header)."""
    return b''.join((raw[:4], struct.pack('<iI', *divmod(stamp, 1_000_000_000)), memoryview(raw)[12:]))


def publish_bag(bag: str, calib: str, rate: float = 20.0, groups: int = 8) -> int:
    """The `publish-bag` process: the first `groups` groups of `bag` on the camchain's topics,
    pre-serialized, published looped at `rate` Hz."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.node import Node
    from rclpy.utilities import ok, try_shutdown
    from sensor_msgs.msg import CompressedImage, Image
    from std_msgs.msg import Header

    from openpano_ros.core.geometry.rig import load_camchain
    from openpano_ros.core.navigation.rig_poses import Mounting
    from openpano_ros.evaluation.bench import bag_groups, serialized
    from openpano_ros.ros.bag_io import read_pose_track
    from openpano_ros.ros.cdr import serialize_rig_pose
    from openpano_ros.ros.nodes.common import qos
    from openpano_ros.ros.topics import camera_topics
    tune_for_large_frames()  # bench-nodes, its parent, has printed the warnings
    rig = load_camchain(calib)
    bag_input, encoding, compressed = bag_groups(bag, rig, groups)
    messages = serialized(bag_input, encoding, compressed)
    topics = [t + ('/compressed' if compressed else '') for t in camera_topics(rig)]
    track, _ = read_pose_track(bag, SETTINGS['pose_topic'].default, Mounting())
    pose_messages = [None if (pose := track.at(g.stamp_ns)) is None else serialize_rig_pose(0, pose)
                     for g in bag_input]  # the bag's own poses, republished
    rclpy.init()
    node = Node('openpano_bench_bag_publisher')
    try:
        pubs = [node.create_publisher(CompressedImage if compressed else Image, t, qos('reliable', 2)) for t in topics]
        group_pub = node.create_publisher(Header, '/pano/group', qos('reliable', 10))
        pose_pub = node.create_publisher(PoseStamped, SETTINGS['pose_topic'].default, qos('reliable', 10))
        deadline = time.monotonic() + STARTUP_S
        while ok() and min(p.get_subscription_count() for p in pubs) < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.2)  # the remaining endpoints' discovery
        print(f'publish-bag: {len(bag_input)} groups of {bag} ({"JPEG" if compressed else encoding}) on '
              f'{", ".join(topics)} at {rate:g} Hz', flush=True)
        period, due, k = 1.0 / rate, time.monotonic(), 0
        while ok():
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            stamp = time.time_ns()
            if (pose := pose_messages[k % len(pose_messages)]) is not None:
                pose_pub.publish(restamped(pose, stamp))
            for pub, raw in zip(pubs, messages[k % len(messages)]):
                pub.publish(restamped(raw, stamp))
            header = Header(frame_id='pano_body')
            header.stamp.sec, header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            group_pub.publish(header)
            k += 1
            due = max(due + period, time.monotonic() - period)
    except KeyboardInterrupt:
        pass
    except RuntimeError:  # rclpy's RCLError when Ctrl-C shut the context down mid-publish
        if ok():
            raise
    finally:
        node.destroy_node()
        try_shutdown()
    return 0


def run_graph(probe: Probe, options: GraphOptions, calib: str, method: str,
              stitcher_params: Sequence[str] = ()) -> dict:
    """Start the stitcher and camera_group (synthetic) or bag publisher (`options.bag`) processes,
    `measure` at `probe`, stop them; the `load` busy processes run from before the stitcher starts
    until it has stopped."""
    camera = stitcher = None
    bag = options.bag
    load: list[subprocess.Popen] = []
    try:
        for _ in range(options.load):
            load.append(_spawn_load())
        stitcher = _spawn('openpano_ros.ros.nodes.stitcher', {
            'calib': calib, 'method': method, 'erp_width': options.erp_width, 'erp_height': options.erp_height},
            stitcher_params)
        if bag:
            camera = spawn_bag_publisher(bag, calib, float(options.rate), options.groups)
        else:
            camera = _spawn('openpano_ros.ros.nodes.camera_group', {
                'calib': calib, 'rate_hz': float(options.rate), 'synthetic_groups': options.groups,
                'synthetic_cache_dir': options.cache_dir, 'wait_for_subscribers': 1,
                'wait_for_subscribers_s': STARTUP_S,
                'pose_topic': '' if options.no_poses else SETTINGS['pose_topic'].default})
        processes = graph_processes(stitcher.pid, camera.pid, 'bag publisher' if bag else 'camera_group')
        processes.update({f'load {k + 1}': lambda pid=proc.pid: pid for k, proc in enumerate(load)})
        return measure(probe, options.seconds, options.warmup,
                       alive=lambda: stitcher.poll() is None and camera.poll() is None,
                       processes=processes, slice_s=options.slice_s)
    finally:
        try:
            for proc in (stitcher, camera):  # the stitcher first: it would warn about absent cameras
                if proc is not None:
                    _stop(proc)
        finally:  # a second Ctrl-C while the nodes stop leaves no busy process behind
            for proc in load:
                proc.kill()
                proc.wait()


def measure(probe: Probe, seconds: float, warmup: float, timeout: float = STARTUP_S,
            alive=lambda: True, processes=None, slice_s: float = 300.0) -> dict:
    """Wait for the first ERP, warm up, measure a window of `seconds`; with `processes` (name -> pid
    callable, soak.graph_processes) their RSS and CPU over the window too, and drops and latency per
    `slice_s`."""
    deadline = time.monotonic() + timeout
    while not probe.erps:
        if time.monotonic() > deadline or not alive():
            raise RuntimeError('no ERP arrived (stitcher or camera_group failed to start?)')
        time.sleep(0.1)
    time.sleep(warmup)
    t0 = time.monotonic()
    period = sampling_period_s(seconds)
    processes = processes or {}
    sampler, cpu = RssSampler(processes, period), CpuSampler(processes, period)
    threads = ThreadCpuSampler(processes.get('stitcher', lambda: None), period)
    for each in (sampler, cpu, threads):
        each.start()
    before = dict(probe.diagnostics)
    time.sleep(seconds)
    t1 = time.monotonic()
    for each in (threads, cpu, sampler):
        each.stop()
    time.sleep(1.0)  # ERPs of the window's last groups still in flight
    after = dict(probe.diagnostics)
    groups = [s for t, s in list(probe.groups) if t0 <= t < t1]
    wanted = set(groups)
    erps = list(probe.erps)
    matched = [(t, s, wall) for t, s, wall in erps if s in wanted]
    in_window = [t for t, _, _ in erps if t0 <= t < t1]
    window = OutputStatistics(len(groups), len(matched), [(wall - s) * 1e-9 for _, s, wall in matched])
    latency_median_ms, latency_p95_ms = window.latency_ms()
    return {
        'groups': len(groups),
        'erps': len(matched),
        'input_rate_hz': len(groups) / (t1 - t0),
        'output_rate_hz': len(in_window) / (t1 - t0),
        'drop_percent': window.drop_percent,
        'latency_median_ms': latency_median_ms,
        'latency_p95_ms': latency_p95_ms,
        'stitcher_diagnostics': after,
        # the stitcher's own counts over the window (its diagnostics come once a second)
        'stitcher_window': {key: int(after[key]) - int(before[key]) for key in WINDOW_COUNTS
                            if key in after and key in before},
        'levels': window_levels(probe.levels, t0, t1),
        'drift': window_drift(sampler.samples, list(probe.groups), erps, t0, t1, slice_s, list(probe.depth_updates)),
        'cpu': {name: asdict(share) if share is not None else None for name, share in cpu.shares().items()},
        'cpu_period_s': period,
        'stitcher_threads': threads.cores(),
    }


def window_levels(levels: list[tuple[float, str, str]], t0: float, t1: float) -> dict:
    """The stitcher's diagnostics levels in [t0, t1): count per level, and the first message of each
    level other than OK with its second in the window."""
    counts: dict[str, int] = {}
    first: dict[str, tuple[float, str]] = {}
    for t, level, message in levels:
        if t0 <= t < t1:
            counts[level] = counts.get(level, 0) + 1
            if level != 'OK':
                first.setdefault(level, (round(t - t0, 1), message))
    return {'counts': counts, 'first': first}


def levels_line(levels: dict) -> str:
    """'diagnostics over the window: OK 20, WARN 9 (first at 12.3 s: ...)'."""
    parts = [f'{level} {n}' + (f' (first at {levels["first"][level][0]} s: {levels["first"][level][1]})'
                               if level in levels['first'] else '') for level, n in levels['counts'].items()]
    return 'stitcher diagnostics over the window: ' + (', '.join(parts) or 'none received')


def bench_nodes(options: NodeBenchOptions) -> dict:
    """Each method's graph measured (`run_graph`), printed as it goes and as a table; returns the
    results per method."""
    from openpano_ros.core.formation.methods import METHODS
    missing = [m for m in options.methods if m not in METHODS]
    if missing:
        print(f'bench-nodes: skipping unknown methods {missing} (known: {", ".join(METHODS)})', file=sys.stderr)
    methods = [m for m in options.methods if m in METHODS]
    if not methods:
        raise ValueError(f'no known method in {list(options.methods)}')
    for warning in tune_for_large_frames():
        print(f'bench-nodes: warning: {warning}', file=sys.stderr, flush=True)
    calib = options.calib or default_calib()
    if options.bag:
        from openpano_ros.core.geometry.rig import load_camchain
        from openpano_ros.evaluation.bench import bag_groups
        groups, encoding, compressed = bag_groups(options.bag, load_camchain(calib), options.groups)  # fails early
        stitcher_params = [*options.stitcher_param, *(['compressed_input:=true'] if compressed else [])]
        source = f'bag {options.bag}, {len(groups)} groups {"JPEG" if compressed else encoding}'
        del groups
    else:
        stitcher_params = list(options.stitcher_param)
        prepare_synthetic(calib, options.groups, options.cache_dir)
        source = 'synthetic'
    import rclpy  # noqa: F401  (after the profile variable is set)
    results = {}
    for method in methods:
        print(f'== {method}: {"bag publisher" if options.bag else "camera_group"} ({source}, {options.rate:g} Hz) -> '
              f'stitcher -> subscriber, {options.seconds:g} s', flush=True)
        probe = Probe()
        try:
            results[method] = run_graph(probe, options, calib, method, stitcher_params)
        finally:
            probe.close()
        r = results[method]
        print(f'   output {r["output_rate_hz"]:.2f} Hz (input {r["input_rate_hz"]:.2f} Hz), '
              f'drop {r["drop_percent"]:.2f} % ({r["groups"] - r["erps"]}/{r["groups"]}), latency median '
              f'{r["latency_median_ms"]:.1f} ms, P95 {r["latency_p95_ms"]:.1f} ms', flush=True)
        if r['stitcher_window']:
            print('   stitcher over the window: ' + ', '.join(f'{k} {v}' for k, v in r['stitcher_window'].items()),
                  flush=True)
        print(f'   {format_cpu(r["cpu"], r["cpu_period_s"])}', flush=True)
        print(f'   {format_threads(r["stitcher_threads"])}', flush=True)
        print(f'   {levels_line(r["levels"])}', flush=True)
        for line in drift_lines(r['drift']):
            print(f'   {line}', flush=True)
    print()
    print('| method | input Hz | output Hz | drop % | median latency ms | P95 latency ms | render median ms | '
          'render P95 ms | over deadline | stitcher cores | job cores | load cores |')
    print('|---|---|---|---|---|---|---|---|---|---|---|---|')
    for method, r in results.items():
        diag, cpu = r['stitcher_diagnostics'], r['cpu']
        print(f'| {method} | {r["input_rate_hz"]:.2f} | {r["output_rate_hz"]:.2f} | {r["drop_percent"]:.2f} | '
              f'{r["latency_median_ms"]:.1f} | {r["latency_p95_ms"]:.1f} | {diag.get("render_median_ms", "n/a")} | '
              f'{diag.get("render_p95_ms", "n/a")} | {diag.get("over_deadline", "n/a")} | '
              f'{" | ".join(format_cores(cpu_cores(cpu, column)) for column in CPU_COLUMNS)} |')
    for method, r in results.items():  # the stitcher's stage breakdown (runtime.stage_times), from its diagnostics
        stages = {k[len('stage_'):]: v for k, v in r['stitcher_diagnostics'].items() if k.startswith('stage_')}
        if stages:
            print(f'\n{method} stages in the stitcher (median / P95 ms): '
                  + ', '.join(f'{k} {v}' for k, v in stages.items()))
    return results
