"""Replay output: the ERP bag (and sectors, navigation), PNGs and the dataset export, written in order by one thread."""
from __future__ import annotations

import math
import queue
import signal
import threading
from pathlib import Path

import numpy as np

from openpano_ros.ros import cdr, conversions
from openpano_ros.ros.bag_writer import BagWriter, QosProfile
from openpano_ros.ros.topics import root_name

NAV_POSE_TOPIC, NAV_FIX_TOPIC, NAV_FRAME = '/pano/nav/pose', '/pano/nav/fix', 'map'
NO_FIX, FIX, SBAS_FIX, GBAS_FIX, SERVICE_GPS = -1, 0, 1, 2, 1  # sensor_msgs/NavSatStatus


class OutputSink:
    """Writes outputs (bag, PNGs, dataset, video) in its own thread, in order; closed by `close()`.
    `out` None: no bag. `video`: a video.VideoWriter, closed (metadata written) with the sink."""

    def __init__(self, out: Path | None, storage: str, settings: dict, grid, *, png_dir: Path | None = None,
                 image_format: str = 'png', image_quality: int = 90, exporter=None, video=None) -> None:
        self.settings, self.grid = settings, grid
        self.png_dir, self.image_format, self.image_quality = png_dir, image_format, image_quality
        self.exporter, self.video = exporter, video
        self.writer = None
        if out is not None and out.exists():
            raise ValueError(f'output {out} exists already (rosbag2 writers do not overwrite)')
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
        if png_dir is not None:
            png_dir.mkdir(parents=True, exist_ok=True)
        self.out, self.storage = out, storage
        self.sectors, self.sector_topics = None, []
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
        if self.out is None:
            return
        self.writer = BagWriter(self.out, self.storage)
        settings, topic = self.settings, root_name(self.settings['erp_topic'])  # a bag has no namespace
        erp_qos = QosProfile(depth=int(settings['erp_depth']))  # the stitcher node's publishers
        self.erp_topic = self.writer.add_topic(topic, 'sensor_msgs/msg/Image', erp_qos)
        self.jpeg_topic = (self.writer.add_topic(f'{topic}/compressed', 'sensor_msgs/msg/CompressedImage', erp_qos)
                           if settings['publish_compressed'] else None)
        for k in range(len(self.sectors) if self.sectors is not None else 0):
            self.sector_topics.append((
                self.writer.add_topic(f'/pano/sector{k}/image_raw', 'sensor_msgs/msg/Image', QosProfile(depth=2)),
                self.writer.add_topic(f'/pano/sector{k}/camera_info', 'sensor_msgs/msg/CameraInfo',
                                      QosProfile(depth=2))))

    def _write_output(self, stamp: int, erp: np.ndarray, images) -> None:
        from openpano_ros.cli.export import stamp_name, write_image
        if self.writer is not None:
            self._write_bag(self.writer, stamp, erp)
        if self.png_dir is not None:
            write_image(self.png_dir / stamp_name(stamp, self.image_format), erp, self.image_format,
                        self.image_quality)
        if self.exporter is not None:
            self.exporter.write(stamp, erp, images)
        if self.video is not None:
            self.video.write(stamp, erp)
        self.written += 1
        self.stamps.append(int(stamp))

    def _write_bag(self, writer: BagWriter, stamp: int, erp: np.ndarray) -> None:
        s = self.settings
        writer.write(self.erp_topic, stamp, cdr.serialize_image(erp, stamp, s['erp_frame_id']))
        if self.jpeg_topic is not None:
            writer.write(self.jpeg_topic, stamp, cdr.serialize_compressed(
                erp, stamp, s['erp_frame_id'], int(s['jpeg_quality'])))
        if self.sectors is not None:
            for k, (image_topic, info_topic) in enumerate(self.sector_topics):
                frame = f"{s['sector_frame_prefix']}{k}"
                view = self.sectors.render_one(erp, k)
                writer.write(image_topic, stamp, cdr.serialize_image(view, stamp, frame))
                info = conversions.pinhole_info_fields(view.shape[1], view.shape[0], self.sectors.K)
                writer.write(info_topic, stamp, cdr.serialize_camera_info(info, stamp, frame))
        writer.flush()  # in the file before the other outputs of this group: a kill loses no ERP written

    def _loop(self) -> None:
        # signals go to the main thread, which answers them by stopping; this thread finishes the bag
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM, signal.SIGHUP})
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
                if self.writer is not None:
                    self.writer.close()  # metadata: the bag is readable from here on
            except BaseException as exc:
                self.error = self.error or exc
            try:
                if self.video is not None:
                    self.video.close()  # encoder flushed, spherical metadata written, file in place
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
        if self.writer is None:
            return
        nav_qos = QosProfile(depth=10)  # nav_bridge's publishers
        pose_topic = self.writer.add_topic(NAV_POSE_TOPIC, 'geometry_msgs/msg/PoseStamped', nav_qos)
        fix_topic = self.writer.add_topic(NAV_FIX_TOPIC, 'sensor_msgs/msg/NavSatFix', nav_qos)
        for g in nav:
            if g.status == OK:
                self.writer.write(pose_topic, g.stamp_ns, cdr.serialize_pose_stamped(
                    g.stamp_ns, NAV_FRAME, g.position, g.orientation))
            cov, cov_type = (0.0,) * 9, 0  # NavSatFix COVARIANCE_TYPE_UNKNOWN
            if g.fix_status != OK:
                status, lat = NO_FIX, (math.nan,) * 3
            else:
                ft = int(g.gnss['fix_type'])
                status = GBAS_FIX if ft >= 5 else SBAS_FIX if ft == 4 else FIX
                lat = (g.gnss['lat'], g.gnss['lon'], g.gnss['alt'])
                h, v = g.gnss['h_acc'], g.gnss['v_acc']
                if math.isfinite(h) and math.isfinite(v):
                    cov, cov_type = (h * h, 0, 0, 0, h * h, 0, 0, 0, v * v), 2  # COVARIANCE_TYPE_DIAGONAL_KNOWN
            self.writer.write(fix_topic, g.stamp_ns, cdr.serialize_nav_sat_fix(
                g.stamp_ns, self.settings['erp_frame_id'], status, SERVICE_GPS, lat, cov, cov_type))

    def close(self) -> None:
        """Write what is queued, close the bag (metadata); raises a writing error."""
        if self._thread.is_alive():
            self._queue.put(('end',))
            self._thread.join()
        if self.error is not None:
            error, self.error = self.error, None
            where = self.out if self.out is not None else self.video.options.path if self.video else 'the outputs'
            raise OSError(f'writing {where}: {type(error).__name__}: {error}')
