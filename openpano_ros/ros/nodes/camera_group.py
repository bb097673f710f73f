"""camera_group: synchronized four-camera groups onto the ROS graph.

Sources (parameter ``source``): ``synthetic`` (default; the built-in synthetic rig, a cached
pre-rendered sequence played in a loop, rendered on first use), ``folder`` (one group per file
set), ``v4l2`` (hardware-triggered V4L2/UVC devices; frames grouped by capture time, groups whose
frames are more than ``max_group_spread_s`` apart are dropped and counted) and ``bag``.

Camera i's image topic follows the one rule of ros.topics, shared with the stitcher: ``image_topics``
when set, else the camchain's ``rostopic`` of camera i, else ``<topic_prefix>/cam{i}/image_raw``;
relative names (the defaults) resolve in the node's namespace, and ``camera_info`` and
``compressed`` are formed from each image topic's resolved name. Per group, with one identical
header stamp (the capture time; synthetic and folder groups are stamped when published):
  * ``<image topic>`` sensor_msgs/Image (``encoding``), frame_id ``<frame_id_prefix>{i}``
  * ``camera_info`` beside it (``/ns/cam0/image_raw`` -> ``/ns/cam0/camera_info``) from the camchain
  * ``<image topic>/compressed`` JPEG (``publish_compressed``)
  * ``fourup_topic``: the four images side by side (``fourup_layout`` 1x4) or 2x2, when set
  * ``group_topic`` std_msgs/Header (stamp = group stamp, frame_id ``group_frame_id``)
  * ``pose_topic`` geometry_msgs/PoseStamped, where the source knows the rig's pose (the synthetic
    rig's true trajectory; a bag's own PoseStamped on ``pose_topic``): the FLU body in frame ``map``
    through the default mounting, as nav_bridge's ``pano/nav/pose``, before the group's images
Publishing runs in its own thread, paced at ``rate_hz`` (0: as fast as possible); with
``use_sim_time`` it starts at the first /clock (nothing is stamped before it).
"""
from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.settings import RELIABILITIES, Setting
from openpano_ros.paths import default_calib
from openpano_ros.ros import cdr, conversions
from openpano_ros.ros.nodes import camera_sources
from openpano_ros.ros.nodes.common import clock_started, diagnostic_array, key_values, now_ns, qos, run_node
from openpano_ros.ros.nodes.managed import ManagedNode
from openpano_ros.ros.topics import DEFAULT_PREFIX, camera_info_topic, camera_topics, root_name

SOURCES = ('synthetic', 'folder', 'v4l2', 'bag')
FOURUP_LAYOUTS = ('1x4', '2x2')

S = Setting
PARAMETERS: tuple[Setting, ...] = (
    S('managed', False, 'a lifecycle node: configure, activate, deactivate and cleanup by lifecycle_msgs '
      'transitions (false: configured and active at start)'),
    S('source', 'synthetic', "image source: 'synthetic' (built-in synthetic rig), 'folder', 'v4l2' or 'bag'",
      choices=SOURCES),
    S('rate_hz', 20.0, 'group rate (Hz); 0 publishes as fast as possible (unpaced)', low=0.0, high=10000.0),
    S('calib', '', 'Kalibr camchain YAML; empty = the installed default rig (calib/openpano_rig.yaml)'),
    S('hardware_id', '', 'hardware_id of the diagnostics; empty = the camchain file name'),
    S('folder', '', "image folder ('folder' source): cam0..cam3 subfolders or <key>_cam<i>.png files"),
    S('devices', ['/dev/video0', '/dev/video1', '/dev/video2', '/dev/video3'],
      "V4L2 devices in camera order ('v4l2' source)", element=str),
    S('v4l2_fourcc', '', "V4L2 pixel format to request, e.g. 'MJPG'; empty = driver default"),
    S('max_group_spread_s', 0.005, "'v4l2': longest capture-time spread of one trigger's frames (s)",
      low=0.0, high=1.0),
    S('bag', '', "bag path ('bag' source)"),
    S('bag_topics', [], "image topics in the bag in camera order; unset = the camchain's rostopic entries "
      '(a relative one as recorded in the root namespace)', element=str),
    S('encoding', 'rgb8', 'published encoding', choices=conversions.OUTPUT_ENCODINGS),
    S('publish_separate', True, 'publish the per-camera image_raw and camera_info topics'),
    S('publish_compressed', False, 'also publish JPEG <image topic>/compressed per camera'),
    S('jpeg_quality', 90, 'JPEG quality of the compressed topics', low=1, high=100),
    S('fourup_layout', '', "also publish the four images as one: '' (off), '1x4' (side by side) or '2x2'",
      choices=('', *FOURUP_LAYOUTS)),
    S('fourup_topic', 'pano/fourup/image_raw', 'topic of the 4-up image'),
    S('synthetic_scene', 'near', "synthetic scene: 'near' (obstacles in the overlaps) or 'far'",
      choices=('near', 'far')),
    S('synthetic_groups', 8, 'length of the cached synthetic sequence (groups, played in a loop)', low=1,
      high=10000),
    S('synthetic_photometric', 'field', "synthetic camera gains/vignetting/noise: 'field' or 'none'",
      choices=('field', 'none')),
    S('synthetic_cache_dir', '', 'cache of rendered synthetic sequences; empty = $OPENPANO_CACHE/synthetic '
      'or ~/.cache/openpano_ros/synthetic'),
    S('loop', True, 'replay folder/bag/synthetic sequences in a loop'),
    S('max_groups', 0, 'stop publishing after this many groups (0 = unlimited)', low=0, high=2**31 - 1),
    S('wait_for_subscribers', 0, 'before the first group, wait up to wait_for_subscribers_s for this many '
      'subscribers on the first image topic', low=0, high=1000),
    S('wait_for_subscribers_s', 10.0, 'the longest wait for wait_for_subscribers (s), then publish anyway',
      low=0.0, high=3600.0),
    S('image_topics', [], 'image topics to publish in camera order; unset = the camchain rostopic entries '
      '(else <topic_prefix>/cam{i}/image_raw); camera_info beside each', element=str),
    S('topic_prefix', DEFAULT_PREFIX, 'image topics are <topic_prefix>/cam{i}/image_raw for cameras without '
      'image_topics or a camchain rostopic (relative: in the node namespace)'),
    S('frame_id_prefix', 'pano_cam', 'camera frame ids are <frame_id_prefix>{i}'),
    S('group_topic', 'pano/group', 'per-group std_msgs/Header topic (empty = off)'),
    S('group_frame_id', 'pano_body', 'frame_id of the per-group header'),
    S('pose_topic', '', "per-group geometry_msgs/PoseStamped of the FLU body where the source knows the rig's "
      "pose (synthetic; 'bag': the bag's own on this topic), as nav_bridge's pano/nav/pose (empty = off)"),
    S('reliability', 'reliable', "publisher reliability: 'reliable' (serves reliable and best-effort "
      "subscribers) or 'best_effort'", choices=RELIABILITIES),
    S('depth', 2, 'publisher history depth', low=1, high=1000),
)
del S


def fourup(images: list[np.ndarray], layout: str) -> np.ndarray:
    """Concatenate camera images: '1x4' = [cam0 | cam1 | cam2 | cam3], '2x2' = [[cam0, cam1], [cam2, cam3]]."""
    if layout == '1x4':
        return np.ascontiguousarray(np.concatenate(images, axis=1))
    if layout == '2x2':
        if len(images) != 4:
            raise ValueError(f"'2x2' needs 4 images, got {len(images)}")
        return np.ascontiguousarray(np.concatenate([np.concatenate(images[:2], axis=1),
                                                    np.concatenate(images[2:], axis=1)], axis=0))
    raise ValueError(f"fourup_layout must be one of {FOURUP_LAYOUTS}, got {layout!r}")


class CameraGroup(ManagedNode):
    """Publishes image groups of the selected source (see module docstring). Managed: configure
    loads the camchain, opens the source and creates the publishers; activate starts publishing
    (where the source left off); deactivate pauses it; cleanup closes the source."""

    def __init__(self, progress: Callable[[str], None] | None = None, **kwargs) -> None:
        self._progress = progress
        self.source = self._thread = self._diag_timer = None
        self.published = self.late_ticks = self._losses_reported = 0
        super().__init__('camera_group', PARAMETERS, **kwargs)

    def setup(self) -> None:
        p = self.p
        self.calib = p['calib'] or default_calib()
        self.rig = load_camchain(self.calib)
        n = len(self.rig)
        self.frame_ids = [f"{p['frame_id_prefix']}{i}" for i in range(n)]
        self.image_topics = [self.resolve_topic_name(t)
                             for t in camera_topics(self.rig, p['image_topics'], p['topic_prefix'], in_root=False)]
        self.infos = [conversions.camera_info_fields(cam) for cam in self.rig.cameras]
        self.source = self._make_source(self._progress or (lambda text: self.get_logger().info(text)))
        self._groups = iter(self.source)
        self.get_logger().info(f'{self.source.description}; {n} cameras from {self.calib} on '
                               f'{", ".join(self.image_topics)}')

        out_qos = qos(p['reliability'], p['depth'])
        self.image_pubs, self.info_pubs, self.jpeg_pubs = [], [], []
        if p['publish_separate']:
            for topic in self.image_topics:  # resolved: camera_info and compressed follow a namespace or remap
                self.image_pubs.append(self.create_publisher(Image, topic, out_qos))
                self.info_pubs.append(self.create_publisher(CameraInfo, camera_info_topic(topic), out_qos))
                if p['publish_compressed']:
                    self.jpeg_pubs.append(self.create_publisher(CompressedImage, f'{topic}/compressed', out_qos))
        self.fourup_pub = (self.create_publisher(Image, p['fourup_topic'], out_qos)
                           if p['fourup_layout'] else None)
        self.group_pub = self.create_publisher(Header, p['group_topic'], qos('reliable', 10)) \
            if p['group_topic'] else None
        self.pose_pub = self.create_publisher(PoseStamped, p['pose_topic'], qos('reliable', 10)) \
            if p['pose_topic'] else None
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', qos('reliable', 10))
        self.published = 0
        self.last_stamp_ns = 0
        self.late_ticks = 0
        self._losses_reported = 0
        self.error = ''
        self.done = threading.Event()

    def start(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish_loop, name='camera_group', daemon=True)
        self._thread.start()
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=5.0)
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)

    def release(self) -> None:
        if self.source is not None:
            self.source.close()
        for pub in [*getattr(self, 'image_pubs', ()), *getattr(self, 'info_pubs', ()), *getattr(self, 'jpeg_pubs', ()),
                    *(getattr(self, name, None) for name in ('fourup_pub', 'group_pub', 'pose_pub', 'diag_pub'))]:
            if pub is not None:
                self.destroy_publisher(pub)
        self.image_pubs, self.info_pubs, self.jpeg_pubs = [], [], []
        self.fourup_pub = self.group_pub = self.pose_pub = self.diag_pub = self.source = None

    def _make_source(self, progress) -> camera_sources.Source:
        p = self.p
        if p['source'] == 'synthetic':
            return camera_sources.SyntheticSource(self.rig, p['synthetic_scene'], int(p['synthetic_groups']),
                                                  bool(p['loop']), p['synthetic_cache_dir'] or None,
                                                  p['synthetic_photometric'], progress=progress)
        if p['source'] == 'folder':
            if not p['folder']:
                raise ValueError("source 'folder' needs the parameter 'folder'")
            return camera_sources.FolderSource(p['folder'], len(self.rig), bool(p['loop']))
        if p['source'] == 'v4l2':
            return camera_sources.V4L2Source(list(p['devices']), self.rig, float(p['max_group_spread_s']),
                                             p['v4l2_fourcc'])
        if not p['bag']:
            raise ValueError("source 'bag' needs the parameter 'bag'")
        topics = list(p['bag_topics']) or [cam.rostopic and root_name(cam.rostopic) for cam in self.rig.cameras]
        if not all(topics):
            raise ValueError('bag_topics unset and the camchain has no rostopic for every camera')
        return camera_sources.BagSource(p['bag'], topics, bool(p['loop']), pose_topic=p['pose_topic'])

    # ------------------------------------------------------------ publishing
    def _wait_for_subscribers(self) -> None:
        wanted = int(self.p['wait_for_subscribers'])
        if wanted <= 0:
            return

        def subscribers() -> int:
            per_camera = [pub.get_subscription_count() + (self.jpeg_pubs[i].get_subscription_count()
                                                          if self.jpeg_pubs else 0)
                          for i, pub in enumerate(self.image_pubs)]
            fourup = self.fourup_pub.get_subscription_count() if self.fourup_pub is not None else 0
            return max(min(per_camera, default=0), fourup)
        waited = float(self.p['wait_for_subscribers_s'])
        deadline = time.monotonic() + waited
        while not self._stop.is_set() and time.monotonic() < deadline:
            if subscribers() >= wanted:
                time.sleep(0.2)  # let discovery of the remaining endpoints settle
                return
            time.sleep(0.02)
        self.get_logger().warning(f'fewer than {wanted} subscribers after {waited:g} s; publishing anyway')

    def _publish_loop(self) -> None:
        try:
            self._wait_for_subscribers()
            while not clock_started(self):  # use_sim_time: nothing is stamped before the first /clock
                if self._stop.wait(0.02):
                    return
            rate = float(self.p['rate_hz'])
            period = 1.0 / rate if rate > 0 else 0.0
            limit = int(self.p['max_groups'])
            next_tick = time.monotonic()
            for group in self._groups:
                if self._stop.is_set():
                    break
                if period:
                    delay = next_tick - time.monotonic()
                    if delay > 0:
                        if self._stop.wait(delay):
                            break
                    elif delay < -period:  # fell behind by more than one period: restart the schedule
                        self.late_ticks += 1
                        next_tick = time.monotonic()
                    next_tick += period
                self.publish_group(group)
                if limit and self.published >= limit:
                    break
        except Exception as exc:  # a source failure must not kill the process silently
            if self._stop.is_set() or not self.context.ok():
                return  # shutting down (Ctrl-C): publishing into a closed context
            self.error = f'{type(exc).__name__}: {exc}'
            self.get_logger().error(f'camera_group source stopped: {self.error}')
        finally:
            self.done.set()

    def publish_group(self, group: Group) -> int:
        p = self.p
        images = group.complete_images()  # a source yields every camera's image
        stamp = group.stamp_ns if group.stamp_ns is not None else now_ns(self)
        stamp = max(stamp, self.last_stamp_ns + 1)  # strictly increasing group stamps
        self.last_stamp_ns = stamp
        if self.pose_pub is not None and group.pose is not None:
            self.pose_pub.publish(cdr.serialize_rig_pose(stamp, group.pose))
        for i, image in enumerate(images[:len(self.image_pubs)]):  # images first: consumers wait for them
            self.image_pubs[i].publish(cdr.serialize_image(image, stamp, self.frame_ids[i], p['encoding']))
        for i, image in enumerate(images[:len(self.image_pubs)]):
            self.info_pubs[i].publish(conversions.camera_info_msg(self.infos[i], stamp, self.frame_ids[i]))
            if self.jpeg_pubs:
                self.jpeg_pubs[i].publish(cdr.serialize_compressed(image, stamp, self.frame_ids[i],
                                                                           int(p['jpeg_quality'])))
        if self.fourup_pub is not None:
            self.fourup_pub.publish(cdr.serialize_image(fourup(list(images), p['fourup_layout']),
                                                                stamp, p['group_frame_id'], p['encoding']))
        if self.group_pub is not None:
            header = Header(frame_id=p['group_frame_id'])
            header.stamp.sec, header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            self.group_pub.publish(header)
        self.published += 1
        return stamp

    def _publish_diagnostics(self) -> None:
        diag_pub = self.diag_pub
        if diag_pub is None:  # not configured
            return
        values = {'source': self.p['source'], 'groups_published': self.published,
                  'late_ticks': self.late_ticks, 'error': self.error}
        if self.source is not None:
            values.update(self.source.counters())
        lost = values['late_ticks'] + values.get('dropped_groups', 0) + values.get('bag_incomplete', 0) + \
            values.get('bag_bad', 0)
        new_losses, self._losses_reported = lost - self._losses_reported, lost
        if self.error:
            level, message = DiagnosticStatus.ERROR, self.error
        elif new_losses:
            level, message = DiagnosticStatus.WARN, f'{new_losses} late ticks or lost groups in the last period'
        else:
            level, message = DiagnosticStatus.OK, f'{self.published} groups'
        status = DiagnosticStatus(name=f'{self.get_fully_qualified_name()}: camera groups',
                                  hardware_id=self.p['hardware_id'] or os.path.basename(self.calib),
                                  level=level, message=message, values=key_values(values))
        diag_pub.publish(diagnostic_array(self, status))

def main(args: list[str] | None = None) -> None:
    """`ros2 run openpano_ros camera_group [--ros-args ...]`."""
    run_node(CameraGroup, args)


if __name__ == '__main__':
    os.environ.setdefault('PYTHONUNBUFFERED', '1')
    main()
