"""stitcher: four synchronized fisheye streams in, the ERP panorama out.

Inputs (``input_mode``): ``separate`` subscribes the camera topics of ros.topics.camera_topics, the
rule camera_group publishes by (``image_topics``, else the camchain's ``rostopic`` entries, else
``pano/cam{i}/image_raw``) and matches them by
exact header stamp (core.pipeline.group_sync; ``sync_tolerance_s`` > 0 for approximate matching);
``fourup`` subscribes one image with the four views side by side (``fourup_layout`` 1x4) or 2x2.
``compressed_input`` subscribes ``<topic>/compressed`` (sensor_msgs/CompressedImage, JPEG/PNG)
instead. Encodings rgb8, bgr8, rgba8, bgra8, mono8, bayer_*8.

The subscription callbacks only convert and enqueue. They take the serialized messages (rclpy raw
subscriptions; the pixels are parsed in place by cdr.parse_image, no message objects) and
put synchronized groups into the core's bounded drop-oldest queue (core.pipeline.scheduler); one render
thread takes groups, renders them with the method's formation and publishes (serialized, one copy
of the pixels; default names are relative, in the node's namespace, and the derived ones are formed
from the resolved name of their base, so they follow a namespace or a remap):
  * ``pano/erp`` sensor_msgs/Image rgb8, stamp = the group's source stamp, frame_id ``erp_frame_id``
  * ``<erp>/compressed`` JPEG (``publish_compressed``)
  * ``pano/sector{k}/image_raw`` + ``camera_info``: ``sectors`` perspective views at 360/K degree yaw
    steps (``sector_fov_deg``, ``sector_size``)
  * ``<erp>/coverage`` (``coverage_topic``) mono8, once, transient-local: number of cameras seeing each ERP pixel
  * ``/tf_static`` once (transient-local, reliable, like tf2_ros' static broadcaster): ``erp_frame_id`` ->
    ``pano_cam{i}`` and ``-> <sector_frame_prefix>{k}`` (core.geometry.frames) whenever tf2_msgs imports
    (it ships with every ROS 2 install, not with the PyPI wheels; otherwise TF is off and logged once)
  * ``/diagnostics`` once per ``diagnostics_period_s``: output rate, drop %, latency from group stamp
    to publish (median, P95), render time (median, P95), accepted radius per overlap, exposure
    gains and lens fall-off (``vignetting_edge_cam<i>``: brightness at the edge of the view), input stamp
    and arrival spread, absent cameras, arriving and rejected images per camera,
    the CPU cores this process (``cpu_cores``: all its threads) and its job processes (``cpu_cores_jobs``)
    used over the last period (core.pipeline.cpu_usage),
    the age of each state job kind's last update (core.pipeline.health: ERROR with its reason when
    images arrive and no ERP is published, WARN when the state jobs are starved).
With ``use_sim_time`` nothing is stamped (coverage, /tf_static, /diagnostics) before the first /clock.
With no image on any input topic for INPUT_WAIT_S after start, the topics waited on and the image
topics that have publishers are logged once.
A camera silent for ``camera_timeout_s`` is reported absent and the ERP is rendered from the
cameras present (renormalized feathering, core.formation.methods.routing) until it returns. A rejected image
(unparseable message, undecodable pixels, wrong size, implausible stamp: core.pipeline.group_sync ``max_future_s``) is
counted per camera and kind and the first of each kind on each camera is logged; a bad image's group is skipped.
``method`` can be changed at runtime (validated against core.formation.methods.METHODS); the new formation
is built in the background and swapped in between groups.

Longer than most modules (~590 lines): the node's input checks, diagnostics, parameter handling and
its four lifecycle steps; everything it renders with is assembled by core.pipeline.assembly.
"""
from __future__ import annotations

import os
import threading
import time
from collections import deque

import cv2
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, TransformStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.timer import Timer
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from openpano_ros.core.formation.protocol import Formation
from openpano_ros.core.geometry.frames import CAMERA_FRAME_PREFIX, StaticFrame, rig_frames
from openpano_ros.core.navigation.rig_poses import mounting_from_setting, usable_nav_pose
from openpano_ros.core.pipeline.assembly import Pipeline, assemble, load_rig
from openpano_ros.core.pipeline.cpu_usage import CpuRates
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.group_sync import GroupSynchronizer, SyncedGroup
from openpano_ros.core.pipeline.health import ERROR, HealthThresholds, HealthWindow, JobAges, Since, judge
from openpano_ros.core.pipeline.job_process import LANE_ARGUMENT
from openpano_ros.core.pipeline.memory_model import check_memory
from openpano_ros.core.pipeline.process_tuning import freeze_startup_objects, name_native_thread, release_freed_memory
from openpano_ros.core.pipeline.settings import FOURUP_LAYOUTS, RUNTIME_SETTINGS, SETTINGS, STITCHER_SETTINGS
from openpano_ros.core.pipeline.statistics import percentile, rate_hz
from openpano_ros.ros import cdr, conversions
from openpano_ros.ros.nodes.common import clock_started, diagnostic_array, key_values, now_ns, qos, run_node
from openpano_ros.ros.nodes.managed import ManagedNode
from openpano_ros.ros.topics import camera_info_topic, camera_topics, waiting_for_images

WINDOW = 600  # outputs kept for the rate, latency and render statistics (30 s at 20 Hz)
FREEZE_AFTER = 20  # outputs after which the objects alive are frozen out of the garbage collector
INPUT_WAIT_S = 5.0  # no image on any input topic this long after start: log what is waited on, once


def split_fourup(image: np.ndarray, layout: str, n: int = 4) -> list[np.ndarray]:
    """Inverse of camera_group.fourup: views (no copies) of the n camera images."""
    h, w = image.shape[:2]
    if layout == '1x4':
        if w % n:
            raise ValueError(f'4-up image width {w} is not a multiple of {n}')
        cw = w // n
        return [image[:, k * cw:(k + 1) * cw] for k in range(n)]
    if layout == '2x2':
        if n != 4 or h % 2 or w % 2:
            raise ValueError(f"'2x2' 4-up image {w}x{h} cannot be split into 4 views")
        return [image[r * h // 2:(r + 1) * h // 2, c * w // 2:(c + 1) * w // 2] for r in (0, 1) for c in (0, 1)]
    raise ValueError(f'fourup_layout must be one of {FOURUP_LAYOUTS}, got {layout!r}')


def transform_msgs(frames: list[StaticFrame], stamp) -> list[TransformStamped]:
    """geometry_msgs/TransformStamped of static frames (parent = header.frame_id, child = child_frame_id)."""
    msgs = []
    for frame in frames:
        msg = TransformStamped(child_frame_id=frame.child)
        msg.header.stamp, msg.header.frame_id = stamp, frame.parent
        t, q = msg.transform.translation, msg.transform.rotation
        t.x, t.y, t.z = (float(v) for v in frame.translation)
        q.x, q.y, q.z, q.w = (float(v) for v in frame.quaternion_xyzw)
        msgs.append(msg)
    return msgs


class Stitcher(ManagedNode):
    """ERP formation node (see module docstring). Managed: configure loads and checks the camchain
    and builds the bank, the formation and the publishers; activate subscribes and starts the
    render thread; deactivate stops both and keeps the bank; cleanup frees it."""

    def __init__(self, **kwargs) -> None:
        self.pipeline = self._thread = None
        self._inputs: list = []  # subscriptions and timers of the active state
        self._pending_formation: tuple[str, Formation] | None = None
        self._requested = 0
        super().__init__('stitcher', STITCHER_SETTINGS, **kwargs)
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def setup(self) -> None:
        p = self.p
        start = time.monotonic()
        _, rig = load_rig(p)
        self.get_logger().info(check_memory(p, rig))  # refused (ValueError) before anything is allocated
        # a live node renders the groups that arrive during the first estimate (default state)
        self.pipeline = assemble(p, rig=rig, inline_first_estimate=False, on_job_restart=self._log_job_restart)
        self.pipeline.warm_render()  # the first group renders as fast as the next ones, losing none behind it
        self.calib, self.rig, self.grid = self.pipeline.calib, self.pipeline.rig, self.pipeline.grid
        self.bank, self.routing, self.scheduler = self.pipeline.bank, self.pipeline.routing, self.pipeline.scheduler
        self.sectors = self.pipeline.sectors
        self.n = len(self.rig)
        self.method = p['method']
        self.sync = GroupSynchronizer(self.n, int(p['sync_buffer']), round(float(p['sync_tolerance_s']) * 1e9),
                                      p['camera_timeout_s'], max_future_s=p['max_future_s'])
        self.get_logger().info(f'{self.n} cameras from {self.calib}, ERP {self.grid.width}x{self.grid.height}, '
                               f'method {self.method}; bank and formation ready in {time.monotonic() - start:.1f} s')

        # statistics (bounded)
        self._lock = threading.Lock()
        self.publish_times: deque[float] = deque(maxlen=WINDOW)
        self.latencies_s: deque[float] = deque(maxlen=WINDOW)  # group stamp -> ERP publish
        self.processing_s: deque[float] = deque(maxlen=WINDOW)  # group complete -> ERP ready
        self.render_s: deque[float] = deque(maxlen=WINDOW)  # taken from the queue -> ERP ready
        self.stamp_spreads_ns: deque[int] = deque(maxlen=WINDOW)
        self.arrival_spreads_s: deque[float] = deque(maxlen=WINDOW)
        self.arrived = [0] * self.n  # images (messages) arriving per camera
        self.last_image = -float('inf')  # time.monotonic() of the last arriving image
        self.last_accepted = [-float('inf')] * self.n  # ... of each camera's last accepted image
        self.bad_input = [0] * self.n
        self.failures: list[dict[str, int]] = [{} for _ in range(self.n)]  # per camera: failure kind -> count
        self.render_errors = 0
        self.last_error = ''
        self.published = 0
        self.degraded_published = 0
        self.last_absent: list[int] = []
        self._dropped_at_release = 0
        self.memory_releases = 0  # heap trims after a backlog
        self.cpu_rates = CpuRates(LANE_ARGUMENT)  # this process's and its job processes' CPU per diagnostics period

        # publishers; derived names from the resolved ERP topic (they follow a namespace or a remap)
        self.erp_pub = self.create_publisher(Image, p['erp_topic'], qos('reliable', p['erp_depth']))
        erp_topic = self.erp_pub.topic_name
        self.erp_jpeg_pub = self.create_publisher(CompressedImage, f'{erp_topic}/compressed',
                                                  qos('reliable', p['erp_depth']))
        self.sector_pubs = []
        if self.sectors is not None:
            for k in range(len(self.sectors)):
                image_pub = self.create_publisher(Image, f'pano/sector{k}/image_raw', qos('reliable', 2))
                self.sector_pubs.append((image_pub, self.create_publisher(
                    CameraInfo, camera_info_topic(image_pub.topic_name), qos('reliable', 2))))
        self.coverage_pub = self.create_publisher(Image, p['coverage_topic'] or f'{erp_topic}/coverage',
                                                  qos('reliable', 1, transient_local=True))
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', qos('reliable', 10))
        self.tf_static_pub = None
        self._latched = False  # coverage and /tf_static, published once the clock runs

        suffix = '/compressed' if p['compressed_input'] else ''
        if p['input_mode'] == 'separate':
            topics = camera_topics(self.rig, p['image_topics'], in_root=False)
        else:
            topics = [p['fourup_topic']]
        self.input_topics = [self.resolve_topic_name(t) + suffix for t in topics]
        self.mounting = mounting_from_setting(p['rig_mounting'], 'rig_mounting')
        self.poses_received = self.poses_rejected = 0
        self.hardware_id = p['hardware_id'] or os.path.basename(self.calib)
        self.health = HealthWindow()
        self.job_ages = JobAges(time.monotonic())
        self.warned_off_calibration: set[int] = set()  # overlaps whose calibration check failed, logged once

    def _log_job_restart(self, text: str) -> None:
        self.get_logger().warning(text)

    def _configured(self) -> Pipeline:
        """The pipeline (bank, formation, scheduler); the callbacks that read it run only while configured."""
        if self.pipeline is None:
            raise RuntimeError('the stitcher is not configured')
        return self.pipeline

    def start(self) -> None:
        p = self.p
        # best_effort + keep-last 5 + volatile = rclpy's qos_profile_sensor_data
        in_qos = qos(p['input_reliability'], p['input_depth'])
        msg_type = CompressedImage if p['compressed_input'] else Image
        if p['input_mode'] == 'separate':
            self._inputs = [self.create_subscription(
                msg_type, topic,
                lambda raw, i=i: self._on_image(i, raw),  # pyright: ignore[reportArgumentType]  # raw=True: bytes
                in_qos, raw=True) for i, topic in enumerate(self.input_topics)]
            self._inputs.append(self.create_timer(0.1, self._poll_sync))  # camera timeouts (camera_timeout_s)
        else:
            self._inputs = [self.create_subscription(msg_type, self.input_topics[0], self._on_fourup, in_qos,
                                                     raw=True)]
        if p['pose_topic']:
            self._inputs.append(self.create_subscription(PoseStamped, p['pose_topic'], self._on_pose,
                                                         qos('reliable', 10)))
        self._inputs.append(self.create_timer(float(p['diagnostics_period_s']), self._publish_diagnostics))
        self._last_health = self._active_since = time.monotonic()  # a judgement overdue by more than a period:
        # the node stalled; no ERP is counted from activation (start-up, a re-activation), not from never
        self._input_wait_timer = self.create_timer(INPUT_WAIT_S, self._report_missing_input)
        self._inputs.append(self._input_wait_timer)
        if not self._latched:
            self._latch_timer = self.create_timer(0.05, self._publish_latched)
            self._inputs.append(self._latch_timer)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._render_loop, name='stitcher-render', daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=5.0)
        for entity in self._inputs:
            if isinstance(entity, Timer):
                self.destroy_timer(entity)
            else:
                self.destroy_subscription(entity)
        self._inputs = []

    def release(self) -> None:
        if self.pipeline is not None:
            self.pipeline.close()
        for name in ('erp_pub', 'erp_jpeg_pub', 'coverage_pub', 'diag_pub', 'tf_static_pub'):
            if getattr(self, name, None) is not None:
                self.destroy_publisher(getattr(self, name))
                setattr(self, name, None)
        for pubs in getattr(self, 'sector_pubs', ()):
            for pub in pubs:
                self.destroy_publisher(pub)
        self.sector_pubs = []
        self.pipeline = self.bank = self.routing = self.scheduler = self.sectors = None

    def _publish_latched(self) -> None:
        """Coverage and /tf_static once, when the clock runs (use_sim_time: after the first /clock)."""
        if not clock_started(self):
            return
        self._latched = True
        self._latch_timer.cancel()
        self.coverage_pub.publish(cdr.serialize_image(self._configured().bank.coverage(), now_ns(self),
                                                              self.p['erp_frame_id'], 'mono8'))
        self._publish_static_tf()

    # ------------------------------------------------------------ input (executor thread)
    def _parse(self, raw: bytes):
        """Serialized message -> ImageFields / CompressedFields (no pixel copy)."""
        return (cdr.parse_compressed if self.p['compressed_input'] else cdr.parse_image)(raw)

    def _image(self, fields, max_size: tuple[int, int] | None) -> np.ndarray:
        """Decoded RGB image; a JPEG/PNG larger than `max_size` (width, height) is refused before decoding."""
        if isinstance(fields, cdr.CompressedFields):
            image = conversions.decode_compressed(fields.format, fields.data, max_size)
        else:
            image = conversions.msg_to_image(fields)
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else image

    def _reject(self, cam: int, topic: str, problem: object, kind: str = 'image') -> None:
        """Count a rejected image of camera `cam` by failure kind ('message', 'image', 'size', 'stamp');
        log the first of each kind on each camera."""
        with self._lock:
            self.bad_input[cam] += 1
            counts = self.failures[cam]
            first = kind not in counts
            counts[kind] = counts.get(kind, 0) + 1
        if first:
            effect = 'image ignored' if kind == 'stamp' else 'skipping its groups'
            self.get_logger().error(f'{topic}: {problem}; {effect} (first {kind} failure of camera {cam}: logged '
                                    f'once per camera and kind, counted in /diagnostics rejections)')

    def _arrived(self, cams: range | list[int]) -> float:
        now = time.monotonic()
        with self._lock:
            for cam in cams:
                self.arrived[cam] += 1
            self.last_image = now
        return now

    def _on_image(self, cam: int, raw: bytes) -> None:
        topic = self.input_topics[cam]
        started = time.perf_counter()
        arrived = self._arrived([cam])
        try:
            fields = self._parse(raw)
        except ValueError as exc:
            self._reject(cam, topic, exc, 'message')
            return
        kind = 'image'
        try:
            camera = self.rig.cameras[cam]
            image = self._image(fields, (camera.width, camera.height))
            kind = 'size'
            self.rig.cameras[cam].check_image_shape(image.shape, topic)
        except ValueError as exc:
            self._reject(cam, topic, exc, kind)
            self.sync.reject(cam, fields.stamp)
            return
        self._configured().routing.stage_times.add('input', time.perf_counter() - started)
        implausible = self.sync.counters.implausible[cam]
        groups = self.sync.add(cam, fields.stamp, image)
        if self.sync.counters.implausible[cam] != implausible:
            self._reject(cam, topic, self.sync.last_implausible[cam], 'stamp')
        else:
            self.last_accepted[cam] = arrived
        for group in groups:
            self._submit(group)

    def _on_pose(self, msg: PoseStamped) -> None:
        """A navigation pose of the FLU body, kept as the rig's at its stamp; a non-finite or
        non-unit orientation is counted and the first one logged."""
        position, quaternion = cdr.pose_fields(msg)
        if not usable_nav_pose(position, quaternion):
            self.poses_rejected += 1
            if self.poses_rejected == 1:
                topic = self.resolve_topic_name(self.p['pose_topic'])
                self.get_logger().warning(f'{topic}: pose rejected (position {position.tolist()}, orientation '
                                          f'{quaternion.tolist()}: not finite or not a unit quaternion)')
            return
        self.poses_received += 1
        self._configured().scheduler.poses.add(conversions.stamp_ns(msg), self.mounting.rig_pose(quaternion, position))

    def _on_fourup(self, raw: bytes) -> None:
        arrived = self._arrived(range(self.n))  # one 4-up image carries an image of every camera
        try:
            fields = self._parse(raw)
            images = split_fourup(self._image(fields, None), self.p['fourup_layout'], self.n)
            for cam, image in zip(self.rig.cameras, images):
                cam.check_image_shape(image.shape, self.input_topics[0])
        except ValueError as exc:
            self._reject(0, self.input_topics[0], exc)
            return
        self.last_accepted = [arrived] * self.n
        self._configured().scheduler.submit(Group(fields.stamp, images))

    def _poll_sync(self) -> None:
        for group in self.sync.poll():
            self._submit(group)
        absent = self.sync.absent()
        if absent != self.last_absent:
            if len(absent) == self.n:
                self.get_logger().warning(f'no images from any camera for {self.sync.camera_timeout_s} s')
            elif absent:
                self.get_logger().warning(f'no images from cameras {absent} for {self.sync.camera_timeout_s} s: '
                                          f'rendering from the cameras present')
            else:
                self.get_logger().info('all cameras present again')
            self.last_absent = absent

    def _submit(self, group: SyncedGroup) -> None:
        with self._lock:
            self.stamp_spreads_ns.append(group.stamp_spread_ns)
            self.arrival_spreads_s.append(group.arrival_spread_s)
        self._configured().scheduler.submit(Group(group.stamp_ns, group.items, arrival=group.completed))

    # ------------------------------------------------------------ render thread
    def _render_loop(self) -> None:
        name_native_thread()
        pipeline = self._configured()  # the render thread runs while active
        while not self._stop.is_set():
            pending, self._pending_formation = self._pending_formation, None
            if pending is not None:
                self.method = pending[0]
                pipeline.routing.swap(pending[1])
                self.get_logger().info(f'method is now {self.method}')
            try:
                out = pipeline.scheduler.process_next(timeout=0.1)
                if out is not None:
                    self._publish(out)
                    if self.published == FREEZE_AFTER:  # warm: the JIT code and first jobs exist now
                        freeze_startup_objects()
                    self._release_after_backlog()
            except Exception as exc:  # keep rendering later groups
                if self._stop.is_set() or not self.context.ok():
                    return  # shutting down (Ctrl-C): publishing into a closed context
                self.render_errors += 1
                text = f'{type(exc).__name__}: {exc}'
                if text != self.last_error:
                    self.get_logger().error(f'rendering failed: {text}')
                self.last_error = text

    def _release_after_backlog(self) -> None:
        """Once a backlog has cleared (groups were dropped, the queue is empty again), hand the
        heap's freed frame memory back (process_tuning.release_freed_memory), so the stitcher's
        RSS does not keep each stall's high-water mark."""
        scheduler = self._configured().scheduler
        dropped = scheduler.counters.dropped
        if dropped != self._dropped_at_release and len(scheduler.queue) == 0:
            self._dropped_at_release = dropped
            self.memory_releases += release_freed_memory()

    def _publish(self, out) -> None:
        p, stamp = self.p, out.group.stamp_ns
        started = time.perf_counter()
        self.erp_pub.publish(cdr.serialize_image(out.erp, stamp, p['erp_frame_id']))
        self._configured().routing.stage_times.add_to_last('publish', time.perf_counter() - started)
        published_ns = now_ns(self)
        if p['publish_compressed']:
            self.erp_jpeg_pub.publish(cdr.serialize_compressed(out.erp, stamp, p['erp_frame_id'],
                                                                       int(p['jpeg_quality'])))
        if self.sectors is not None:
            for k, (image_pub, info_pub) in enumerate(self.sector_pubs):
                frame = f"{p['sector_frame_prefix']}{k}"
                view = self.sectors.render_one(out.erp, k)
                image_pub.publish(cdr.serialize_image(view, stamp, frame))
                info_pub.publish(conversions.pinhole_info_msg(view.shape[1], view.shape[0], self.sectors.K,
                                                              stamp, frame))
        with self._lock:
            self.published += 1
            self.degraded_published += any(im is None for im in out.group.images)
            self.publish_times.append(time.monotonic())
            self.latencies_s.append((published_ns - stamp) * 1e-9)
            self.processing_s.append(out.latency_s)
            self.render_s.append(out.processing_s)

    # ------------------------------------------------------------ parameters
    def _on_set_parameters(self, params) -> SetParametersResult:
        for param in params:
            if param.name not in RUNTIME_SETTINGS:
                return SetParametersResult(successful=False,
                                           reason=f'{param.name} cannot change at runtime (restart the node); '
                                                  f'runtime parameters: {", ".join(RUNTIME_SETTINGS)}')
            try:
                SETTINGS[param.name].check(param.value, 'parameter')
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        for param in params:
            self.p[param.name] = param.value
            if param.name == 'method' and self.pipeline is not None:  # unconfigured: configure builds it
                self._requested += 1
                threading.Thread(target=self._build_formation, args=(param.value, self._requested),
                                 name='stitcher-method', daemon=True).start()
        return SetParametersResult(successful=True)

    def _build_formation(self, name: str, request: int) -> None:
        try:
            formation = self._configured().make_formation(name)
        except Exception as exc:
            self.last_error = f'building method {name}: {type(exc).__name__}: {exc}'
            self.get_logger().error(self.last_error)
            return
        if request == self._requested:  # a later request supersedes this one
            self._pending_formation = (name, formation)

    # ------------------------------------------------------------ TF and graph
    def _publish_static_tf(self) -> None:
        """The rig's static frames once on /tf_static; without tf2_msgs, say once that TF is off."""
        try:
            from tf2_msgs.msg import TFMessage  # pyright: ignore[reportMissingImports]  # ROS 2 installs only
        except ImportError as exc:
            self.tf_static_pub = None
            self.get_logger().info(f'TF off: no /tf_static ({exc}; tf2_msgs comes with every ROS 2 install, '
                                   f'not with the PyPI wheels)')
            return
        views = self.sectors.views if self.sectors is not None else ()
        frames = rig_frames(self.rig, self.p['erp_frame_id'], CAMERA_FRAME_PREFIX, views, self.p['sector_frame_prefix'])
        self.tf_static_pub = self.create_publisher(TFMessage, '/tf_static', qos('reliable', 1, transient_local=True))
        self.tf_static_pub.publish(TFMessage(transforms=transform_msgs(frames, self.get_clock().now().to_msg())))

    def _report_missing_input(self) -> str | None:
        """Once, INPUT_WAIT_S after start: with no image yet on any input topic, log (and return) the
        topics waited on and the image topics that have publishers on the graph."""
        self._input_wait_timer.cancel()
        if sum(self.arrived):
            return None
        graph = [(topic, msg_type, self.count_publishers(topic))
                 for topic, types in self.get_topic_names_and_types() for msg_type in types]
        text = waiting_for_images(self.input_topics, graph, INPUT_WAIT_S)
        self.get_logger().warning(text)
        return text

    # ------------------------------------------------------------ diagnostics
    def statistics(self) -> dict:
        with self._lock:
            times = list(self.publish_times)
            latencies = list(self.latencies_s)
            processing = list(self.processing_s)
            render = list(self.render_s)
            spreads = list(self.stamp_spreads_ns)
            arrivals = list(self.arrival_spreads_s)
        now = time.monotonic()
        recent = [t for t in times if now - t <= 5.0]
        rate = rate_hz(recent, default=0.0)
        pipeline = self._configured()
        c, s = pipeline.scheduler.counters, self.sync.counters
        return {
            'method': self.method,
            'output_rate_hz': round(rate, 3),
            'input_groups': c.input,
            'published': self.published,
            'dropped': c.dropped,
            'drop_percent': round(100.0 * c.drop_rate, 3),
            'late': c.late,
            'latency_median_ms': round(1e3 * percentile(latencies, 50), 2),
            'latency_p95_ms': round(1e3 * percentile(latencies, 95), 2),
            'processing_median_ms': round(1e3 * percentile(processing, 50), 2),
            'render_median_ms': round(1e3 * percentile(render, 50), 2),
            'render_p95_ms': round(1e3 * percentile(render, 95), 2),
            'stamp_spread_max_ms': round(1e-6 * max(spreads, default=0), 3),
            'arrival_spread_median_ms': round(1e3 * percentile(arrivals, 50), 2) if arrivals else 0.0,
            'absent_cameras': ','.join(str(i) for i in self.sync.absent()),
            'degraded_published': self.degraded_published,
            'incomplete_groups': s.incomplete,
            'late_images': s.late,
            'skipped_groups': s.skipped,
            'arrived_images': ','.join(str(a) for a in self.arrived),
            'rejected_images': ','.join(str(b) for b in self.bad_input),
            'rejections': self._rejections(),
            'implausible_stamps': ','.join(str(k) for k in s.implausible),
            'out_of_order_stamps': ','.join(str(k) for k in s.out_of_order),
            'late_groups': s.late_groups,
            'stamp_jumps_followed': s.reanchored,
            'render_errors': self.render_errors,
            'jobs_failed': c.jobs_failed,
            'jobs_deferred': c.jobs_deferred,  # groups whose due jobs waited for the CPU budget (job_cpu_cores)
            **{f'jobs_accepted_{kind}': n for kind, n in c.accepted_by_kind.items()},
            'job_restarts': pipeline.scheduler.job_restarts,
            'poses_received': self.poses_received,
            'poses_rejected': self.poses_rejected,
            'memory_releases': self.memory_releases,
            # per render stage (core.formation.runtime.stage_times) 'median/p95' ms, and the render budget's counters
            **{f'stage_{name}': f'{median:.2f}/{p95:.2f}'
               for name, (median, p95) in pipeline.routing.stage_times.summary().items()},
            **pipeline.routing.counters(),
        }

    def _rejections(self) -> str:
        """Rejected images per camera and failure kind, e.g. 'cam1 size 12, stamp 3'."""
        with self._lock:
            return '; '.join(f'cam{cam} ' + ', '.join(f'{kind} {n}' for kind, n in sorted(counts.items()))
                             for cam, counts in enumerate(self.failures) if counts)

    def _publish_diagnostics(self) -> None:
        if not clock_started(self):  # use_sim_time before the first /clock: nothing to stamp it with
            return
        values = self.statistics()
        values['cpu_cores'], values['cpu_cores_jobs'] = (round(cores, 3) for cores in self.cpu_rates.update())
        try:
            state = self._configured().routing.state()
            for k, radius in sorted(state.get('radii', {}).items()):
                values[f'radius_overlap{k}_m'] = round(float(radius), 3)
            for i, gain in enumerate(state.get('gains', [])):
                values[f'gain_cam{i}'] = ','.join(f'{float(g):.3f}' for g in np.atleast_1d(gain))
            for i, edge in enumerate(state.get('vignetting_edge', [])):  # lens brightness at the edge of its view
                values[f'vignetting_edge_cam{i}'] = round(float(edge), 3)
            for k, updates in sorted(state.get('depth_updates', {}).items()):
                values[f'depth_updates_overlap{k}'] = int(updates)
            for k, carried in sorted(state.get('depth_transports', {}).items()):
                values[f'depth_transports_overlap{k}'] = int(carried)
            for k, off in sorted(state.get('depth_off_calibration', {}).items()):
                values[f'depth_off_calibration_overlap{k}'] = int(off)
                if off and k not in self.warned_off_calibration:
                    self.warned_off_calibration.add(k)
                    self.get_logger().warning(
                        f'overlap {k}: the depth matches leave the epipolar lines of {self.calib} (its extrinsics '
                        f'look off by more than {self._configured().formation_params.depth.calibration_tolerance_deg} '
                        'deg): the overlap keeps its radius band')
        except Exception as exc:  # diagnostics must not fail on a formation's state
            values['state_error'] = f'{type(exc).__name__}: {exc}'
        if self.last_error:
            values['last_error'] = self.last_error
        level, message = self._health(values)
        status = DiagnosticStatus(name=f'{self.get_fully_qualified_name()}: ERP output', hardware_id=self.hardware_id,
                                  level=bytes([level]), message=message, values=key_values(values))
        self.diag_pub.publish(diagnostic_array(self, status))

    def _health(self, values: dict) -> tuple[int, str]:
        """Level and message by core.pipeline.health over the last few seconds; rejected images and
        render errors are reported in the message (their counts are in the values)."""
        scheduler = self._configured().scheduler
        p, now, c = self.p, time.monotonic(), scheduler.counters
        self.health.add(now, c.input, c.dropped, self.published, sum(self.bad_input))
        input_hz, output_hz, drop_percent, rejected = self.health.rates()
        with self._lock:
            latencies = list(self.latencies_s)[-max(1, round(5 * input_hz)):]
            last_output = max(self.publish_times[-1] if self.publish_times else -float('inf'), self._active_since)
        thresholds = HealthThresholds(p['warn_rate_fraction'], p['warn_drop_percent'], p['late_after_s'],
                                      p['error_no_output_s'], p['state_stale_s'])
        absent = self.sync.absent() if p['input_mode'] == 'separate' else []
        paused, self._last_health = max(0.0, now - self._last_health - float(p['diagnostics_period_s'])), now
        since = Since(now - last_output, now - self.last_image, now - max(self.last_accepted),
                      now - scheduler.last_submit, paused)
        silent = [cam for cam, t in enumerate(self.last_accepted) if now - t >= thresholds.stall_s]
        self.job_ages.update(now, c.accepted_by_kind, c.jobs_failed)
        for kind, age in self.job_ages.ages(now).items():
            values[f'state_age_{kind}_s'] = round(age, 2) if age < float('inf') else 'never'
        stale = self.job_ages.stale(now, c.jobs_submitted > c.jobs_accepted + c.jobs_failed, p['state_stale_s'])
        level, problems = judge(input_hz, output_hz, drop_percent, percentile(latencies, 50), absent, rejected,
                                since, thresholds, silent, stale)
        if len(absent) == self.n and level != ERROR:  # an outage of every camera, not a stall of this node
            problems = ['no input images']
        if self.render_errors:
            problems.append(f'{self.render_errors} render errors')
        return level, '; '.join(problems) or f'{output_hz:.2f} Hz, method {self.method}'

def main(args: list[str] | None = None) -> None:
    """`ros2 run openpano_ros stitcher [--ros-args ...]`."""
    run_node(Stitcher, args)


if __name__ == '__main__':
    os.environ.setdefault('PYTHONUNBUFFERED', '1')
    main()
