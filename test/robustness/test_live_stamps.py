"""Live stitcher over rclpy/DDS (issue 18, classes 1 and 11): one camera publishes images of the wrong
size, then of an unsupported encoding, then stamps 1000 s in the future for longer than the
synchronizer's buffer lasts, then good ones. Each failure kind is logged once and counted per camera
and kind; the ERP output comes back within 1 s of the first good group."""
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import Image
from support.graph import Graph, diag_values, overrides, stamp_of

from openpano_ros.ros import conversions
from openpano_ros.ros.nodes.common import qos
from openpano_ros.ros.nodes.stitcher import Stitcher

FUTURE_NS = 1000 * 10**9
RATE_HZ = 20.0
BAD_FRAMES = 30  # 1.5 s of future stamps: three times the 10-slot buffer
FAULTS = {'size': 3, 'image': 4, 'stamp': BAD_FRAMES}  # failure kind -> frames of camera 1, in this order


class Cameras:
    """Four camera topics at RATE_HZ stamped with the wall clock; camera 1 sends FAULTS, in order, after `go`."""

    def __init__(self, graph, small):
        self.node = graph.add(Node('stamp_cameras', context=graph.ctx))
        self.pubs = [self.node.create_publisher(Image, f'/pano/cam{i}/image_raw', qos('reliable', 50))
                     for i in range(4)]
        self.images = small['images']
        self.faults: list[str] = []  # one entry per bad frame still to send
        self.first_good: tuple[int, float] | None = None  # (stamp, monotonic time) after the bad frames
        self.sent_bad = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def go(self) -> None:
        self.faults = [kind for kind, frames in FAULTS.items() for _ in range(frames)]

    def _message(self, k: int, cam: int, stamp: int, fault: str | None) -> Image:
        image = self.images[k % len(self.images)][cam]
        if fault == 'size':
            image = image[:-8]
        msg = conversions.image_to_msg(image, stamp + (FUTURE_NS if fault == 'stamp' else 0), f'pano_cam{cam}')
        if fault == 'image':
            msg.encoding = '16UC1'
        return msg

    def _run(self) -> None:
        k, next_t = 0, time.monotonic()
        while not self._stop.is_set():
            stamp, fault = time.time_ns(), self.faults[0] if self.faults else None
            for i, pub in enumerate(self.pubs):
                pub.publish(self._message(k, i, stamp, fault if i == 1 else None))
            if fault is not None:
                self.faults.pop(0)
                self.sent_bad += 1
            elif self.sent_bad and self.first_good is None:
                self.first_good = (stamp, time.monotonic())
            k += 1
            next_t += 1.0 / RATE_HZ
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)


def test_each_failure_kind_logged_once_and_output_back_within_1s_after_future_stamps(small):
    graph = Graph()
    cams = None
    try:
        probe = graph.add(Node('probe', context=graph.ctx))
        erps, diags = [], []  # (stamp, receive time), diagnostics values
        probe.create_subscription(Image, '/pano/erp', lambda m: erps.append((stamp_of(m), time.monotonic())),
                                  qos('reliable', 100))
        probe.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diags.append(diag_values(m))
                                  if m.status[0].name.startswith('/stitcher:') else None, qos('reliable', 100))
        # camera 1 never times out here: without the plausibility window the output would stop for good
        stitcher = graph.add(Stitcher(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], method='fixed_feather', erp_width=320, erp_height=160, camera_timeout_s=30.0,
            input_reliability='reliable', input_depth=50, diagnostics_period_s=0.25))))
        errors = []
        logger = stitcher.get_logger()
        original = logger.error
        logger.error = lambda text, *a, **k: (errors.append(text), original(text, *a, **k))[1]
        cams = Cameras(graph, small)
        graph.start()
        assert graph.wait_for(lambda: all(pub.get_subscription_count() for pub in cams.pubs)
                              and stitcher.erp_pub.get_subscription_count(), 30)
        cams.start()
        assert graph.wait_for(lambda: len(erps) >= 10, 30)
        cams.go()
        assert graph.wait_for(lambda: cams.first_good is not None, 30)
        good_stamp, good_time = cams.first_good
        assert graph.wait_for(lambda: any(stamp >= good_stamp for stamp, _ in erps), 30)
        back = min(t for stamp, t in erps if stamp >= good_stamp)
        assert back - good_time < 1.0, f'output back {back - good_time:.3f} s after the first good group'
        assert graph.wait_for(lambda: diags and diags[-1]['implausible_stamps'] == f'0,{BAD_FRAMES},0,0', 30)
        last = diags[-1]
        cams.stop()
    finally:
        if cams is not None:
            cams.stop()
        graph.close()
    assert all(stamp < good_stamp + FUTURE_NS / 2 for stamp, _ in erps)  # no future stamp came out
    assert last['rejections'] == f"cam1 image {FAULTS['image']}, size {FAULTS['size']}, stamp {BAD_FRAMES}"
    assert last['rejected_images'] == f'0,{sum(FAULTS.values())},0,0' and last['_level'] == 1
    # one line per kind, in the order they happened, each naming the topic and what was wrong
    assert len(errors) == 3 and all(e.startswith('/pano/cam1/image_raw') for e in errors)
    assert 'calibration resolution' in errors[0] and 'first size failure of camera 1' in errors[0]
    assert '16UC1' in errors[1] and 'first image failure of camera 1' in errors[1]
    assert '+1000' in errors[2] and 'first stamp failure of camera 1' in errors[2]
