"""`openpano replay`: recorded camera groups in, panoramas out (rosbags; no ROS installation needed).

  openpano replay INPUT_BAG --calib CAMCHAIN --out OUTPUT_BAG [--config YAML] [--method NAME]
                  [--rate HZ | --fast] [--png-dir DIR] [--stats FILE.json] [--mavlink LOG]
                  [--export DIR] ...
  (also ``ros2 run openpano_ros replay ...``)

Input: a rosbag2 folder (sqlite3 or MCAP) or a ROS 1 ``.bag`` file. Camera topics are the
camchain's ``rostopic`` entries (``<topic>/compressed`` when the bag only has that), or
``--topics``; sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8, bayer_*8) and
sensor_msgs/CompressedImage (JPEG / PNG). Other topics are ignored. A group is the set of images
with one header stamp on every camera topic (``--sync-tolerance`` for recorders that stamp each
camera separately); incomplete groups are counted and reported. A corrupt message or an
undecodable image is reported with its topic and stamp and its group skipped.

Modes:
  --fast (default)  every group, as fast as possible, no drops (dataset export)
  --rate HZ         the paper's controlled replay: groups arrive at HZ into the node's bounded
                    drop-oldest queue and one render thread works as live; drops, late outputs
                    and latency (group available -> ERP complete) as the node would see them

Output: a rosbag2 (``--storage mcap`` default, or sqlite3) with ``/pano/erp`` (sensor_msgs/Image
rgb8, the source group stamp as header stamp and bag time), ``/pano/erp/compressed``
(``--compressed``), ``/pano/sector{k}/image_raw`` + ``camera_info`` (``--sectors K``) and, with
``--mavlink``, ``/pano/nav/pose`` (PoseStamped, ENU) and ``/pano/nav/fix`` (NavSatFix) at the
group stamps. ``--png-dir`` writes ``<stamp_ns>.png`` (``--image-format jpg``); ``--export DIR``
writes the dataset layout (see openpano_ros.cli.export); ``--stats`` the statistics JSON.

INPUT_BAG may be a folder of bags: each is replayed in its own process (``--jobs``), outputs go
to ``OUTPUT_BAG/<bag name>`` (the statistics next to them as ``<bag name>.stats.json``).
Ctrl-C stops cleanly: the output bag is closed (readable) with everything written so far.
"""
from __future__ import annotations

import argparse
import copy
import math
import multiprocessing
import os
import queue
import resource
import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import yaml

from openpano_ros.ros import bag_io
from openpano_ros.ros.bag_io import BagMessageError, ReadCounters
from openpano_ros.core.formation.methods import METHODS

# stitcher node parameters that the replay uses (names and defaults as in config/stitcher.yaml)
DEFAULTS: dict = {
    'calib': '', 'method': 'ours', 'erp_width': 1280, 'erp_height': 640, 'vertical_span_deg': 180.0,
    'body_frame': 'auto', 'body_rpy_deg': [0.0, 0.0, 0.0], 'image_topics': [],
    'sync_tolerance_s': 0.0, 'sync_buffer': 10, 'erp_topic': '/pano/erp', 'erp_frame_id': 'pano_body',
    'publish_compressed': False, 'jpeg_quality': 80, 'sectors': 0, 'sector_fov_deg': 90.0,
    'sector_size': [640, 480], 'sector_frame_prefix': 'pano_sector', 'queue_size': 2,
    'radius_every': 5, 'exposure_every': 10, 'late_after_s': 0.1, 'bank_cache_dir': '',
}
NAV_POSE_TOPIC, NAV_FIX_TOPIC, NAV_FRAME = '/pano/nav/pose', '/pano/nav/fix', 'map'
MAX_ERRORS_SHOWN = 5  # per topic; the rest are counted
_END = object()


def register(subparsers: argparse._SubParsersAction) -> None:
    from openpano_ros.core.navigation.clock_map import CLOCK_MODES
    from openpano_ros.cli.export import IMAGE_FORMATS
    p = subparsers.add_parser('replay', help='replay a bag of camera groups into panoramas (bag, PNGs, dataset)',
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('input', metavar='INPUT_BAG', help='rosbag2 folder, ROS 1 .bag, or a folder of bags')
    p.add_argument('--calib', help='Kalibr camchain YAML (default: the config\'s calib, else the installed rig)')
    p.add_argument('--out', required=True, metavar='OUTPUT_BAG', help='output rosbag2 folder (must not exist)')
    p.add_argument('--config', help='stitcher params file (stitcher: ros__parameters: ...)')
    p.add_argument('--method', choices=list(METHODS), help='formation method (default: config, else ours)')
    mode = p.add_mutually_exclusive_group()
    mode.add_argument('--rate', type=float, metavar='HZ', help='controlled replay at HZ (drops measured)')
    mode.add_argument('--fast', action='store_true', help='every group, as fast as possible (default)')
    p.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap', help='output bag storage')
    p.add_argument('--topics', nargs='+', metavar='TOPIC', help='camera image topics in camera order')
    p.add_argument('--sync-tolerance', type=float, metavar='S', help='group stamp tolerance (s; default exact)')
    p.add_argument('--sync-buffer', type=int, metavar='N', help='pending stamps kept while grouping')
    p.add_argument('--erp-size', type=int, nargs=2, metavar=('W', 'H'), help='ERP size (px)')
    p.add_argument('--compressed', action='store_true', help='also write <erp topic>/compressed (JPEG)')
    p.add_argument('--sectors', type=int, metavar='K', help='also write K perspective sectors')
    p.add_argument('--png-dir', metavar='DIR', help='also write each ERP as DIR/<stamp_ns>.png')
    p.add_argument('--image-format', choices=IMAGE_FORMATS, default='png', help='format of --png-dir/--export images')
    p.add_argument('--image-quality', type=int, default=90, help='JPEG quality of --image-format jpg')
    p.add_argument('--export', metavar='DIR',
                   help='dataset layout: DIR/<sequence>/{erp,raw,calib,nav.csv,manifest.json}')
    p.add_argument('--export-raw', action='store_true', help='with --export: also the decoded camera views')
    p.add_argument('--stats', metavar='FILE', help='write the statistics JSON')
    p.add_argument('--max-groups', type=int, default=0, metavar='N', help='stop after N groups (0 = all)')
    p.add_argument('--sync-jobs', action='store_true',
                   help='--fast: wait for each state job (output independent of timing, slower)')
    p.add_argument('--progress', action='store_true', help='progress bar even when stderr is not a terminal')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.add_argument('--jobs', type=int, default=0, metavar='N',
                   help='folder of bags: parallel processes (default: CPUs)')
    p.add_argument('--power-sysfs', metavar='DIR',
                   help=f'INA3221 sysfs folder (default: {"/sys/bus/i2c/drivers/ina3221"} when present)')
    p.add_argument('--power-label', default='VDD_IN', help='INA3221 channel label to sample')
    nav = p.add_argument_group('navigation (--mavlink, see openpano associate)')
    nav.add_argument('--mavlink', metavar='LOG',
                     help='MAVLink .tlog / ArduPilot .bin (for a folder of bags: a folder of <bag name>.tlog/.bin)')
    nav.add_argument('--clock', choices=CLOCK_MODES, default='direct', help='navigation -> image clock')
    nav.add_argument('--clock-a', type=float, default=1.0, help='drift a for --clock fixed')
    nav.add_argument('--clock-b', type=float, default=0.0, help='offset b (s) for --clock fixed')
    nav.add_argument('--imu-topic', help='sensor_msgs/Imu topic on the image clock (--clock fit)')
    nav.add_argument('--time-source', choices=('boot', 'host'), default='boot', help='navigation stamps')
    nav.add_argument('--max-gap', type=float, default=0.2, help='max navigation gap (s)')
    nav.add_argument('--gnss-max-gap', type=float, default=1.0, help='max GNSS gap (s)')
    p.set_defaults(func=run, quiet=False)


# ---------------------------------------------------------------- settings

def load_config(path: str | Path) -> dict:
    """The stitcher's parameters from a ROS 2 params file (``stitcher:`` or ``/**:`` node key)."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except OSError as exc:
        raise ValueError(f'config {path}: cannot read ({exc.strerror})') from None
    except yaml.YAMLError as exc:
        raise ValueError(f'config {path}: not valid YAML ({exc})') from None
    if not isinstance(data, dict):
        raise ValueError(f'config {path}: expected a mapping')
    for node in ('stitcher', '/stitcher', '/**'):
        if isinstance(data.get(node), dict):
            data = data[node]
            break
    params = data.get('ros__parameters', data)
    if not isinstance(params, dict):
        raise ValueError(f'config {path}: ros__parameters must be a mapping')
    return params


def resolve_settings(args: argparse.Namespace) -> dict:
    """Defaults <- config file <- command-line options."""
    settings = copy.deepcopy(DEFAULTS)
    if args.config:
        params = load_config(args.config)
        for key, value in params.items():
            if key in settings:
                settings[key] = value
    overrides = {'calib': args.calib, 'method': args.method, 'image_topics': args.topics,
                 'sync_tolerance_s': args.sync_tolerance, 'sync_buffer': args.sync_buffer,
                 'sectors': args.sectors}
    if args.erp_size:
        overrides['erp_width'], overrides['erp_height'] = args.erp_size
    if args.compressed:
        overrides['publish_compressed'] = True
    settings.update({k: v for k, v in overrides.items() if v is not None})
    if settings['method'] not in METHODS:
        raise ValueError(f"unknown method {settings['method']!r} (known: {', '.join(METHODS)})")
    for key in ('queue_size', 'radius_every', 'exposure_every', 'sync_buffer'):
        if int(settings[key]) < 1:
            raise ValueError(f'{key} must be >= 1, got {settings[key]}')
    if not settings['calib']:
        from openpano_ros.paths import default_calib
        settings['calib'] = default_calib()
    return settings


# ---------------------------------------------------------------- reporting

class Progress:
    """One stderr line, redrawn with \\r: groups done / total, rate, ETA."""

    def __init__(self, label: str, total: int, enabled: bool, stream=None) -> None:
        self.label, self.total, self.enabled = label, total, enabled
        self.stream = stream or sys.stderr
        self.start = time.monotonic()
        self._last_draw = 0.0
        self._shown = False
        self.lock = threading.Lock()

    def update(self, done: int, extra: str = '', force: bool = False) -> None:
        if not self.enabled:
            return
        self._extra = extra = extra or getattr(self, '_extra', '')
        now = time.monotonic()
        if not force and now - self._last_draw < 0.2:
            return
        self._last_draw = now
        elapsed = now - self.start
        rate = done / elapsed if elapsed > 0 else 0.0
        if self.total:
            frac = min(done / self.total, 1.0)
            filled = int(24 * frac)
            eta = (self.total - done) / rate if rate > 0 else float('nan')
            eta_text = _duration(eta) if math.isfinite(eta) else '--:--'
            line = (f'{self.label} [{"#" * filled}{"." * (24 - filled)}] {done}/{self.total} groups '
                    f'{rate:5.1f} Hz ETA {eta_text}')
        else:
            line = f'{self.label} {done} groups {rate:5.1f} Hz'
        with self.lock:
            self.stream.write(f'\r{line}{extra}\x1b[K')
            self.stream.flush()
            self._shown = True

    def clear(self) -> None:
        if self.enabled and self._shown:
            self.stream.write('\r\x1b[K')
            self.stream.flush()

    def finish(self, done: int) -> None:
        if self.enabled and self._shown:
            self.update(done, force=True)
            with self.lock:
                self.stream.write('\n')
                self.stream.flush()
            self._shown = False


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f'{h}:{m:02d}:{s:02d}' if h else f'{m:02d}:{s:02d}'


class ErrorReport:
    """Prints the first few errors per topic (clearing the progress line), counts them all."""

    def __init__(self, progress: Progress, prefix: str = 'openpano replay') -> None:
        self.progress, self.prefix = progress, prefix
        self.by_topic: Counter = Counter()
        self.first: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, err: Exception) -> None:
        topic = getattr(err, 'topic', '') or '-'
        with self._lock:
            self.by_topic[topic] += 1
            count = self.by_topic[topic]
            if len(self.first) < 20:
                self.first.append(str(err))
            if count > MAX_ERRORS_SHOWN:
                return
            self.progress.clear()
            more = (f' (further errors on {topic} are counted, not shown)' if count == MAX_ERRORS_SHOWN else '')
            print(f'{self.prefix}: error: {err}; skipping the group{more}', file=sys.stderr, flush=True)

    def warn(self, text: str) -> None:
        with self._lock:
            self.progress.clear()
            print(f'{self.prefix}: warning: {text}', file=sys.stderr, flush=True)


def _percentiles_ms(values: list[float]) -> dict:
    if not values:
        return {'median': None, 'p95': None, 'mean': None, 'max': None}
    arr = np.asarray(values) * 1e3
    return {'median': float(np.median(arr)), 'p95': float(np.percentile(arr, 95)),
            'mean': float(arr.mean()), 'max': float(arr.max())}


def _rate(times: list[float]) -> float | None:
    """Events per second over the span of `times` ((n - 1) intervals)."""
    if len(times) < 2 or times[-1] <= times[0]:
        return None
    return (len(times) - 1) / (times[-1] - times[0])


def peak_rss_mb() -> float:
    """Peak resident memory of this process (MB; ru_maxrss is KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024 * 1024) if sys.platform == 'darwin' else rss / 1024


# ---------------------------------------------------------------- output

class OutputSink:
    """Writes outputs (bag, PNGs, dataset) in its own thread, in order; closed by `close()`."""

    def __init__(self, out: Path, storage: str, settings: dict, grid, *, png_dir: Path | None = None,
                 image_format: str = 'png', image_quality: int = 90, exporter=None) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.types = self.ts.types
        self.settings, self.grid = settings, grid
        self.png_dir, self.image_format, self.image_quality = png_dir, image_format, image_quality
        self.exporter = exporter
        if out.exists():
            raise ValueError(f'output {out} exists already (rosbag2 writers do not overwrite)')
        out.parent.mkdir(parents=True, exist_ok=True)
        if png_dir is not None:
            png_dir.mkdir(parents=True, exist_ok=True)
        self.out, self.storage = out, storage
        self.sectors, self.sector_conns = None, []
        if int(settings['sectors']) > 0:
            from openpano_ros.core.geometry.sectors import SectorSampler
            size = [int(v) for v in settings['sector_size']]
            self.sectors = SectorSampler(grid, int(settings['sectors']), float(settings['sector_fov_deg']),
                                         (size[0], size[1]))
        self.written = 0
        self.stamps: list[int] = []
        self.error: BaseException | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=4)
        self._ready = threading.Event()
        # the writer lives in its own thread (sqlite3 objects are bound to the thread that made them)
        self._thread = threading.Thread(target=self._loop, name='openpano-replay-writer', daemon=True)
        self._thread.start()
        self._ready.wait()
        if self.error is not None:
            self._thread.join()
            raise self.error

    def _open(self) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if self.storage == 'mcap' else StoragePlugin.SQLITE3
        self.writer = Writer(self.out, version=9, storage_plugin=plugin)
        self.writer.open()
        settings, topic = self.settings, self.settings['erp_topic']
        self.erp_conn = self.writer.add_connection(topic, 'sensor_msgs/msg/Image', typestore=self.ts)
        self.jpeg_conn = (self.writer.add_connection(f'{topic}/compressed', 'sensor_msgs/msg/CompressedImage',
                                                     typestore=self.ts)
                          if settings['publish_compressed'] else None)
        for k in range(len(self.sectors) if self.sectors is not None else 0):
            self.sector_conns.append((
                self.writer.add_connection(f'/pano/sector{k}/image_raw', 'sensor_msgs/msg/Image',
                                           typestore=self.ts),
                self.writer.add_connection(f'/pano/sector{k}/camera_info', 'sensor_msgs/msg/CameraInfo',
                                           typestore=self.ts)))

    # -- messages
    def _header(self, stamp_ns: int, frame_id: str):
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return self.types['std_msgs/msg/Header'](
            stamp=self.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec), frame_id=frame_id)

    def _image(self, image: np.ndarray, stamp_ns: int, frame_id: str):
        image = np.ascontiguousarray(image)
        return self.types['sensor_msgs/msg/Image'](
            header=self._header(stamp_ns, frame_id), height=image.shape[0], width=image.shape[1],
            encoding='rgb8', is_bigendian=0, step=image.shape[1] * 3, data=image.reshape(-1))

    def _write(self, conn, stamp_ns: int, msg) -> None:
        self.writer.write(conn, int(stamp_ns), self.ts.serialize_cdr(msg, conn.msgtype))

    def _write_output(self, stamp: int, erp: np.ndarray, images) -> None:
        from openpano_ros.ros import conversions
        from openpano_ros.cli.export import stamp_name, write_image
        s = self.settings
        self._write(self.erp_conn, stamp, self._image(erp, stamp, s['erp_frame_id']))
        if self.jpeg_conn is not None:
            data = np.frombuffer(conversions.encode_jpeg(erp, int(s['jpeg_quality'])), np.uint8)
            self._write(self.jpeg_conn, stamp, self.types['sensor_msgs/msg/CompressedImage'](
                header=self._header(stamp, s['erp_frame_id']), format='rgb8; jpeg compressed bgr8', data=data))
        if self.sectors is not None:
            for k, (image_conn, info_conn) in enumerate(self.sector_conns):
                frame = f"{s['sector_frame_prefix']}{k}"
                view = self.sectors.render_one(erp, k)
                self._write(image_conn, stamp, self._image(view, stamp, frame))
                self._write(info_conn, stamp, self._pinhole_info(view.shape[1], view.shape[0], stamp, frame))
        if self.png_dir is not None:
            write_image(self.png_dir / stamp_name(stamp, self.image_format), erp, self.image_format,
                        self.image_quality)
        if self.exporter is not None:
            self.exporter.write(stamp, erp, images)
        self.written += 1
        self.stamps.append(int(stamp))

    def _pinhole_info(self, width: int, height: int, stamp: int, frame: str):
        k = [float(v) for v in self.sectors.K.ravel()]
        t = self.types
        return t['sensor_msgs/msg/CameraInfo'](
            header=self._header(stamp, frame), height=height, width=width, distortion_model='plumb_bob',
            d=np.zeros(5), k=np.array(k), r=np.eye(3).ravel(),
            p=np.array([k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0]),
            binning_x=0, binning_y=0,
            roi=t['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))

    def _loop(self) -> None:
        try:
            self._open()
        except BaseException as exc:
            self.error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            while True:
                kind, *payload = self._queue.get()
                if kind == 'end':
                    return
                if kind == 'flush':
                    payload[0].set()
                    continue
                if self.error is not None:
                    continue  # drain without writing
                try:
                    if kind == 'nav':
                        self._write_nav(payload[0])
                    else:
                        self._write_output(*payload)
                except BaseException as exc:  # reported by put() / close()
                    self.error = exc
        finally:
            try:
                self.writer.close()  # metadata: the bag is readable from here on
            except BaseException as exc:
                self.error = self.error or exc

    def put(self, stamp: int, erp: np.ndarray, images=None) -> None:
        """Queue one output (blocks while the writer is behind, like a slow publisher)."""
        if self.error is not None:
            raise self.error
        self._queue.put(('out', int(stamp), erp.copy(), images))

    def flush(self) -> None:
        """Wait until everything queued so far is written."""
        if self._thread.is_alive():
            done = threading.Event()
            self._queue.put(('flush', done))
            while not done.wait(0.5):
                if not self._thread.is_alive():
                    break

    def write_nav(self, nav) -> None:
        self._queue.put(('nav', nav))

    # -- navigation and close
    def _write_nav(self, nav) -> None:
        from openpano_ros.core.navigation.pose_association import OK
        t = self.types
        pose_conn = self.writer.add_connection(NAV_POSE_TOPIC, 'geometry_msgs/msg/PoseStamped', typestore=self.ts)
        fix_conn = self.writer.add_connection(NAV_FIX_TOPIC, 'sensor_msgs/msg/NavSatFix', typestore=self.ts)
        status_t = t['sensor_msgs/msg/NavSatStatus']
        for g in nav:
            if g.status == OK:
                p, q = g.position, g.orientation
                self._write(pose_conn, g.stamp_ns, t['geometry_msgs/msg/PoseStamped'](
                    header=self._header(g.stamp_ns, NAV_FRAME),
                    pose=t['geometry_msgs/msg/Pose'](
                        position=t['geometry_msgs/msg/Point'](x=p[0], y=p[1], z=p[2]),
                        orientation=t['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]))))
            cov, cov_type = np.zeros(9), 0
            if g.fix_status != OK:
                status, lat = status_t.STATUS_NO_FIX, (math.nan,) * 3
            else:
                ft = int(g.gnss['fix_type'])
                status = (status_t.STATUS_GBAS_FIX if ft >= 5 else status_t.STATUS_SBAS_FIX if ft == 4
                          else status_t.STATUS_FIX)
                lat = (g.gnss['lat'], g.gnss['lon'], g.gnss['alt'])
                h, v = g.gnss['h_acc'], g.gnss['v_acc']
                if math.isfinite(h) and math.isfinite(v):
                    cov, cov_type = np.array([h * h, 0, 0, 0, h * h, 0, 0, 0, v * v], float), 2
            self._write(fix_conn, g.stamp_ns, t['sensor_msgs/msg/NavSatFix'](
                header=self._header(g.stamp_ns, self.settings['erp_frame_id']),
                status=status_t(status=status, service=status_t.SERVICE_GPS),
                latitude=float(lat[0]), longitude=float(lat[1]), altitude=float(lat[2]),
                position_covariance=cov, position_covariance_type=cov_type))

    def close(self) -> None:
        """Write what is queued, close the bag (metadata); raises a writing error."""
        if self._thread.is_alive():
            self._queue.put(('end',))
            self._thread.join()
        if self.error is not None:
            error, self.error = self.error, None
            raise OSError(f'writing {self.out}: {type(error).__name__}: {error}')


# ---------------------------------------------------------------- one bag

class _Stop:
    """Stop request from SIGINT / SIGTERM (the first one; a second aborts)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None
        self._previous: dict[int, object] = {}

    def _handler(self, signum, frame) -> None:
        if self.event.is_set():  # second signal: give up on a clean stop
            signal.signal(signum, self._previous.get(signum, signal.SIG_DFL))
            raise KeyboardInterrupt
        self.signal = signum
        self.event.set()

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread
                pass

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def _navigation(args: argparse.Namespace, settings: dict):
    """(records, clock) of --mavlink, or None."""
    if not args.mavlink:
        return None
    from openpano_ros.cli.associate import _clock
    from openpano_ros.core.navigation.mavlink_records import read_log
    records = read_log(args.mavlink, args.time_source)
    nav_args = argparse.Namespace(**vars(args))
    nav_args.bag = args.input
    return records, _clock(nav_args, records)


def _switch_stats(formation, state: dict) -> dict:
    overlaps = sorted(state.get('radii', {}))
    events = list(getattr(formation, 'events', []) or [])
    per = Counter(e.overlap for e in events)
    keys = overlaps if not any(e.overlap == -1 for e in events) else [-1]
    return {'per_overlap': {str(o): int(per.get(o, 0)) for o in sorted({*keys, *per})},
            'total': len(events),
            'by_kind': {str(k): int(v) for k, v in Counter(str(e.kind) for e in events).items()}}


def _power_channel(args: argparse.Namespace):
    """The INA3221 channel to sample: --power-sysfs (must exist), else the Jetson's if present."""
    from openpano_ros.cli.power import DEFAULT_SYSFS, find_channel
    if args.power_sysfs:
        channel = find_channel(args.power_sysfs, args.power_label)
        if channel is None:
            raise ValueError(f'--power-sysfs {args.power_sysfs}: no INA3221 channel labelled '
                             f'{args.power_label!r} (in*_label with in*_input and curr*_input)')
        return channel
    return find_channel(DEFAULT_SYSFS, args.power_label) if Path(DEFAULT_SYSFS).is_dir() else None


def _check_outputs(args: argparse.Namespace, bag: Path, out: Path) -> None:
    if out.exists():
        raise ValueError(f'output {out} exists already (rosbag2 writers do not overwrite)')
    if args.export:
        seq_dir = Path(args.export) / (bag.stem if bag.is_file() else bag.name)
        if (seq_dir / 'manifest.json').exists():
            raise ValueError(f'{seq_dir} holds an export already (manifest.json); remove it first')
    if args.rate is not None and not args.rate > 0:
        raise ValueError(f'--rate must be > 0, got {args.rate}')


def _open_reader(bag: Path):
    reader = bag_io.open_bag(bag)
    try:
        reader.open()
    except Exception as exc:
        raise ValueError(f'cannot read bag {bag}: {exc}') from None
    return reader


class _GroupFeed:
    """The bag's synchronized groups, read ahead by a thread into a small queue. The thread opens
    the bag itself (sqlite3 objects are bound to their thread); a read failure ends the feed and
    is kept in `fatal`, with everything before it delivered."""

    def __init__(self, bag: Path, topics: list[str], settings: dict, check, errors, counters: ReadCounters,
                 stop: threading.Event, max_groups: int) -> None:
        self.bag, self.topics, self.settings, self.check, self.errors = bag, topics, settings, check, errors
        self.counters, self.stop, self.max_groups = counters, stop, max_groups
        self.fatal: list[str] = []
        self._queue: queue.Queue = queue.Queue(maxsize=4)
        self.thread = threading.Thread(target=self._read, name='openpano-replay-read', daemon=True)

    def _put(self, item) -> bool:
        while not self.stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _read(self) -> None:
        try:
            reader = _open_reader(self.bag)
            try:
                connections = bag_io.resolve_camera_connections(reader, self.topics, self.bag)
                groups = bag_io.iter_image_groups(
                    reader, self.topics, connections,
                    tolerance_ns=round(float(self.settings['sync_tolerance_s']) * 1e9),
                    max_pending=int(self.settings['sync_buffer']), on_error=self.errors, check=self.check,
                    counters=self.counters, stop=self.stop.is_set)
                for n, group in enumerate(groups, 1):
                    self._put(group)
                    if self.stop.is_set() or (self.max_groups and n >= self.max_groups):
                        break
            finally:
                reader.close()
        except Exception as exc:  # a broken bag: stop here, keep what was written
            self.fatal.append(f'bag {self.bag}: reading stopped after {self.counters.groups} groups: '
                              f'{type(exc).__name__}: {exc}')
        finally:
            self._put(_END)

    def take(self):
        """Next group (None at the end or on stop)."""
        while not self.stop.is_set():
            try:
                item = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            return None if item is _END else item
        return None


class _ReplayRun:
    """One bag through the scheduled stitcher into the sink, `--fast` or paced at `--rate`."""

    def __init__(self, stitcher, sink, feed: _GroupFeed, stop: threading.Event, progress: Progress,
                 errors: ErrorReport, export_images: bool) -> None:
        self.stitcher, self.sink, self.feed, self.stop = stitcher, sink, feed, stop
        self.progress, self.errors, self.export_images = progress, errors, export_images
        self.latencies: list[float] = []
        self.arrivals: list[float] = []
        self.completions: list[float] = []
        self.render_errors = 0
        self.threads: list[threading.Thread] = [feed.thread]

    def _render(self, group) -> None:
        try:
            output = self.stitcher.process(group)
        except Exception as exc:
            self.render_errors += 1
            self.errors(BagMessageError('render', group.stamp_ns, f'rendering failed: {type(exc).__name__}: {exc}'))
            return
        self.latencies.append(output.latency_s)
        self.completions.append(output.completed)
        self.sink.put(output.group.stamp_ns, output.erp, output.group.images if self.export_images else None)

    def fast(self, sync_jobs: bool) -> None:
        """Every group in turn, as fast as possible."""
        from openpano_ros.core.pipeline.scheduler import Group
        while not self.stop.is_set():
            item = self.feed.take()
            if item is None:
                break
            group = Group(item.stamp_ns, item.images)
            self.arrivals.append(group.arrival)
            self._render(group)
            if sync_jobs:
                self.stitcher.wait_for_jobs()
            self.progress.update(len(self.arrivals))

    def paced(self, rate: float) -> None:
        """Groups arrive at `rate` into the stitcher's drop-oldest queue (a feeder thread); this
        thread renders what it takes from the queue, as the node's render thread does."""
        from openpano_ros.core.pipeline.scheduler import Group
        feeding_done = threading.Event()

        def feed() -> None:
            try:
                due = time.monotonic()
                while not self.stop.is_set():
                    item = self.feed.take()
                    if item is None:
                        break
                    delay = due - time.monotonic()
                    if delay > 0 and self.stop.wait(delay):
                        break
                    group = Group(item.stamp_ns, item.images)
                    self.arrivals.append(group.arrival)
                    self.stitcher.submit(group)
                    due = max(due + 1.0 / rate, time.monotonic())  # after a stall: on time again, no burst
            finally:
                feeding_done.set()

        feeder = threading.Thread(target=feed, name='openpano-replay-feed', daemon=True)
        feeder.start()
        self.threads.append(feeder)
        while not self.stop.is_set():
            group = self.stitcher.queue.get(timeout=0.05)
            if group is None:
                if feeding_done.is_set() and len(self.stitcher.queue) == 0:
                    break
                continue
            self._render(group)
            c = self.stitcher.counters
            self.progress.update(c.input, f'  drop {100 * c.dropped / max(c.input, 1):.1f} %')


def replay_bag(args: argparse.Namespace) -> int:
    """Replay one bag; returns the exit code (130 when interrupted)."""
    from openpano_ros.core.geometry.erp import ErpGrid
    from openpano_ros.core.formation.methods import make_formation
    from openpano_ros.core.geometry.projection_bank import RADIUS_BANK_M, ProjectionBank
    from openpano_ros.core.geometry.rig import load_camchain
    from openpano_ros.core.pipeline.scheduler import ScheduledStitcher
    from openpano_ros.cli.export import DatasetExporter, _dump_json
    from openpano_ros.cli.power import PowerSampler

    bag, out = Path(args.input), Path(args.out)
    name = f'openpano replay {bag.name}' if args.quiet else 'openpano replay'
    settings = resolve_settings(args)
    rig = load_camchain(settings['calib'], settings['body_frame'], tuple(float(v) for v in settings['body_rpy_deg']))
    topics = list(settings['image_topics']) or [cam.rostopic or f'/pano/cam{i}/image_raw'
                                                for i, cam in enumerate(rig.cameras)]
    if len(topics) != len(rig):
        raise ValueError(f'{len(topics)} camera topics for a rig of {len(rig)} cameras ({settings["calib"]})')
    _check_outputs(args, bag, out)
    channel = _power_channel(args)
    navigation = _navigation(args, settings)
    reader = _open_reader(bag)
    try:
        connections = bag_io.resolve_camera_connections(reader, topics, bag)
        total = bag_io.estimate_groups(reader, connections)
    finally:
        reader.close()
    if args.max_groups:
        total = min(total, args.max_groups)
    sink = exporter = stitcher = sampler = run = nav = None
    stop = _Stop()
    counters = ReadCounters()
    progress = Progress(name, 0, False)
    errors = ErrorReport(progress, name)
    start = time.monotonic()
    try:
        grid = ErpGrid(int(settings['erp_width']), int(settings['erp_height']),
                       np.radians(float(settings['vertical_span_deg'])))
        bank = ProjectionBank(rig, grid, RADIUS_BANK_M, settings['bank_cache_dir'] or None)
        formation = make_formation(settings['method'], bank)
        stitcher = ScheduledStitcher(formation, int(settings['radius_every']), int(settings['exposure_every']),
                                     int(settings['queue_size']), float(settings['late_after_s']))
        if args.export:
            exporter = DatasetExporter(args.export, bag.stem if bag.is_file() else bag.name, settings['calib'],
                                       raw=args.export_raw, fmt=args.image_format, quality=args.image_quality)
        sink = OutputSink(out, args.storage, settings, grid, png_dir=Path(args.png_dir) if args.png_dir else None,
                          image_format=args.image_format, image_quality=args.image_quality, exporter=exporter)
        progress.total = total
        progress.enabled = not args.no_progress and (args.progress or sys.stderr.isatty()) and not args.quiet
        stop.install()
        if channel is not None:
            sampler = PowerSampler(channel).start()
        start = progress.start = time.monotonic()

        def check(camera: int, image: np.ndarray, topic: str) -> None:
            rig.cameras[camera].check_image_shape(image.shape, topic)

        feed = _GroupFeed(bag, topics, settings, check, errors, counters, stop.event, args.max_groups)
        run = _ReplayRun(stitcher, sink, feed, stop.event, progress, errors, exporter is not None)
        feed.thread.start()
        if args.rate is None:  # --fast
            run.fast(args.sync_jobs)
        else:
            run.paced(args.rate)
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the handler was installed
        stop.event.set()
        stop.signal = stop.signal or signal.SIGINT
    finally:
        stop.event.set()
        for thread in run.threads if run is not None else ():
            if thread.is_alive():
                thread.join(timeout=10)
        progress.finish(len(run.arrivals) if run is not None else 0)
        try:
            if sink is not None:
                sink.flush()
                if navigation is not None and sink.stamps:
                    from openpano_ros.core.navigation.pose_association import associate_groups
                    records, clock = navigation
                    nav = associate_groups(sorted(sink.stamps), records, clock, args.max_gap, args.gnss_max_gap)
                    sink.write_nav(nav)
        finally:
            if sink is not None:
                sink.close()
            if stitcher is not None:
                stitcher.close()
            if sampler is not None:
                sampler.stop()
            stop.restore()
    elapsed = time.monotonic() - start
    if run is None:  # interrupted before the output was opened
        print(f'{name}: interrupted before the first group', file=sys.stderr)
        return 130
    interrupted = stop.signal is not None
    stats = _replay_stats(args, settings, bag, out, run, formation, connections, grid, counters, errors,
                          sampler, nav, elapsed, interrupted)
    if args.stats:
        Path(args.stats).parent.mkdir(parents=True, exist_ok=True)
        _dump_json(Path(args.stats), stats)
    if exporter is not None:
        _finish_export(exporter, args, settings, bag, counters, stats, nav, interrupted)
    written = sink.written
    if not args.quiet:
        _print_summary(bag, out, stats, counters)
    args._stats = stats
    if interrupted:
        print(f'{name}: interrupted: {written} ERPs written, {out} closed', file=sys.stderr)
        return 130
    if run.feed.fatal:
        raise ValueError(f'{run.feed.fatal[0]} ({written} ERPs written to {out})')
    return 0


def _replay_stats(args, settings: dict, bag: Path, out: Path, run: _ReplayRun, formation, connections, grid,
                  counters: ReadCounters, errors: ErrorReport, sampler, nav, elapsed: float,
                  interrupted: bool) -> dict:
    """The statistics JSON of one replay."""
    c = run.stitcher.counters
    fast = args.rate is None
    n_input = len(run.arrivals)
    dropped = 0 if fast else c.dropped
    state = formation.state()
    written = run.sink.written
    return {
        'input_bag': str(bag), 'output_bag': str(out), 'storage': args.storage,
        'method': settings['method'], 'mode': 'fast' if fast else 'rate', 'rate_hz': args.rate,
        'camera_topics': [c_.topic for conns in connections for c_ in conns[:1]],
        'erp_size': [grid.width, grid.height],
        'groups': {**counters.as_dict(), 'input': n_input, 'processed': c.processed,
                   'written': written, 'render_errors': run.render_errors},
        'input_rate_hz': _rate(run.arrivals),
        'output_rate_hz': _rate(run.completions),
        'drop_percent': 100.0 * dropped / n_input if n_input else 0.0,
        'dropped': dropped,
        'late': int(c.late), 'late_after_s': float(settings['late_after_s']),
        'latency_ms': _percentiles_ms(run.latencies),
        'radius_switches': _switch_stats(formation, state),
        'radii': {str(k): float(v) for k, v in state.get('radii', {}).items()},
        'jobs': {'submitted': c.jobs_submitted, 'accepted': c.jobs_accepted, 'failed': c.jobs_failed},
        'elapsed_s': elapsed,
        'peak_rss_mb': peak_rss_mb(),
        'power': sampler.summary(written) if sampler is not None else None,
        'navigation': (dict(Counter(g.status for g in nav)) if nav is not None else None),
        'errors': {'count': sum(errors.by_topic.values()), 'by_topic': dict(errors.by_topic),
                   'first': errors.first},
        'interrupted': interrupted,
        'fatal': run.feed.fatal[0] if run.feed.fatal else None,
    }


def _finish_export(exporter, args, settings: dict, bag: Path, counters: ReadCounters, stats: dict, nav,
                   interrupted: bool) -> None:
    nav_rows = None
    if nav is not None:
        from openpano_ros.cli.associate import write_nav_csv
        write_nav_csv(str(exporter.nav_path), nav)
        nav_rows = len(nav)
    counts = {'groups': counters.groups, 'incomplete': counters.incomplete, 'skipped': counters.skipped,
              'errors': counters.errors, 'dropped': stats['dropped'], 'erp': stats['groups']['written']}
    params = {**settings, 'mode': stats['mode'], 'rate_hz': args.rate, 'sync_jobs': args.sync_jobs,
              'storage': args.storage}
    exporter.finish(bag=bag, method=settings['method'], parameters=params, counts=counts, stats=stats,
                    nav_rows=nav_rows, interrupted=interrupted)


def _print_summary(bag: Path, out: Path, stats: dict, counters: ReadCounters) -> None:
    lat = stats['latency_ms']
    print(f'replay {bag}: {stats["groups"]["written"]} ERPs from {counters.groups} groups ({counters.incomplete} '
          f'incomplete, {counters.skipped} skipped, {stats["errors"]["count"]} errors) -> {out}')
    if lat['median'] is not None:
        rates = ', '.join(f'{k} {v:.2f} Hz' for k, v in (('input', stats['input_rate_hz']),
                                                          ('output', stats['output_rate_hz'])) if v)
        print(f'  {rates}; drop {stats["drop_percent"]:.2f} %, late {stats["late"]}, latency median '
              f'{lat["median"]:.1f} ms p95 {lat["p95"]:.1f} ms; peak RSS {stats["peak_rss_mb"]:.0f} MB'
              + (f'; {stats["power"]["mean_w"]:.2f} W' if stats['power'] and stats['power']['mean_w'] else ''))


# ---------------------------------------------------------------- many bags

def _child(args: argparse.Namespace, results) -> None:
    """One bag in its own process; reports (bag, rc, message, stats)."""
    try:
        os.setpgrp()  # a terminal's Ctrl-C reaches the parent only, which forwards one SIGINT
    except OSError:
        pass
    try:
        rc, message = replay_bag(args), ''
    except Exception as exc:
        rc = 2
        message = str(exc) if isinstance(exc, (ValueError, OSError, KeyError)) else f'{type(exc).__name__}: {exc}'
    except KeyboardInterrupt:
        rc, message = 130, 'interrupted'
    results.put((args.input, rc, message, getattr(args, '_stats', None)))


def _per_bag_args(args: argparse.Namespace, bag: Path) -> argparse.Namespace:
    name = bag.stem if bag.is_file() else bag.name
    sub = argparse.Namespace(**vars(args))
    sub.input, sub.out, sub.quiet, sub.no_progress = str(bag), str(Path(args.out) / name), True, True
    sub.stats = str(Path(args.out) / f'{name}.stats.json')
    if args.png_dir:
        sub.png_dir = str(Path(args.png_dir) / name)
    if args.mavlink:
        logs = [p for p in (Path(args.mavlink) / f'{name}{ext}' for ext in ('.tlog', '.bin', '.BIN')) if p.is_file()]
        sub.mavlink = str(logs[0]) if logs else None
    return sub


def replay_folder(args: argparse.Namespace, bags: list[Path]) -> int:
    """Replay every bag of a folder, one process per bag, at most --jobs at a time."""
    if args.mavlink and not Path(args.mavlink).is_dir():
        raise ValueError('for a folder of bags, --mavlink must be a folder of <bag name>.tlog / .bin logs')
    Path(args.out).mkdir(parents=True, exist_ok=True)
    jobs = args.jobs or os.cpu_count() or 1
    ctx = multiprocessing.get_context('spawn')
    results = ctx.Queue()
    pending = [_per_bag_args(args, bag) for bag in bags]
    for sub in pending:
        if args.mavlink and sub.mavlink is None:
            print(f'openpano replay: warning: no MAVLink log for {sub.input} in {args.mavlink}', file=sys.stderr)
    running: dict[str, multiprocessing.Process] = {}
    done: list[tuple] = []
    stop = _Stop()
    stop.install()
    forwarded = False
    print(f'replay {len(bags)} bags from {args.input} with {min(jobs, len(bags))} processes -> {args.out}')
    try:
        while pending or running:
            if stop.event.is_set() and not forwarded:  # Ctrl-C: every running replay closes its bag
                forwarded = True
                for proc in running.values():
                    if proc.is_alive() and proc.pid:
                        os.kill(proc.pid, signal.SIGINT)
            while pending and len(running) < jobs and not stop.event.is_set():
                sub = pending.pop(0)
                proc = ctx.Process(target=_child, args=(sub, results), name=f'replay-{Path(sub.input).name}')
                proc.start()
                running[sub.input] = proc
            if not running:
                break
            try:
                bag, rc, message, stats = results.get(timeout=0.2)
            except queue.Empty:
                for bag, proc in list(running.items()):  # a child that died without reporting
                    if proc.exitcode is not None:
                        proc.join()
                        del running[bag]
                        done.append((bag, 2, f'process exited with code {proc.exitcode}', None))
                        print(f'[{len(done)}/{len(bags)}] {bag}: error: process exited with code {proc.exitcode}')
                continue
            proc = running.pop(bag, None)
            if proc is not None:
                proc.join()
            done.append((bag, rc, message, stats))
            text = (f'{stats["groups"]["written"]} ERPs, {stats["groups"]["incomplete"]} incomplete, '
                    f'{stats["errors"]["count"]} errors, drop {stats["drop_percent"]:.1f} %'
                    if stats else '')
            status = 'ok' if rc == 0 else 'interrupted' if rc == 130 else f'error: {message}'
            print(f'[{len(done)}/{len(bags)}] {Path(bag).name}: {status}' + (f' ({text})' if text else ''), flush=True)
    finally:
        stop.restore()
        for proc in running.values():  # only after a second Ctrl-C
            if proc.is_alive() and proc.pid:
                os.kill(proc.pid, signal.SIGINT)
            proc.join()
    interrupted = stop.event.is_set()
    summary = {'input': args.input, 'output': args.out, 'bags': [
        {'bag': bag, 'rc': rc, 'error': message or None, 'stats': stats} for bag, rc, message, stats in done]}
    if args.stats:
        from openpano_ros.cli.export import _dump_json
        _dump_json(Path(args.stats), summary)
    if interrupted:
        print(f'openpano replay: interrupted after {len(done)} of {len(bags)} bags', file=sys.stderr)
        return 130
    failed = [d for d in done if d[1] != 0]
    if failed:
        print(f'openpano replay: {len(failed)} of {len(bags)} bags failed', file=sys.stderr)
        return 2
    return 0


def run(args: argparse.Namespace) -> int:
    path = Path(args.input)
    if not path.exists():
        raise FileNotFoundError(f'bag not found: {path}')
    if path.is_dir() and not bag_io.is_bag(path):
        bags = bag_io.find_bags(path)
        if not bags:
            raise ValueError(f'{path} is neither a bag (metadata.yaml / .bag) nor a folder of bags')
        return replay_folder(args, bags)
    return replay_bag(args)
