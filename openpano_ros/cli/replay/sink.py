"""Replay output: the ERP bag (and sectors, navigation), PNGs and the dataset export, written in order by one thread."""
from __future__ import annotations

import math
import queue
import threading
from pathlib import Path

import numpy as np

NAV_POSE_TOPIC, NAV_FIX_TOPIC, NAV_FRAME = '/pano/nav/pose', '/pano/nav/fix', 'map'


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
