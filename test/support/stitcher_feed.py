"""A stitcher node on the small rig fed by fake cameras, and a probe of what it publishes (the stitcher and
diagnostics tests)."""
from __future__ import annotations

import sys
import threading
import time
from contextlib import contextmanager

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.ros import conversions
from openpano_ros.ros.nodes.common import qos
from openpano_ros.ros.nodes.stitcher import Stitcher
from support.graph import Graph, diag_values, overrides

GRID = ErpGrid(320, 160)
SMALL_ERP = dict(erp_width=GRID.width, erp_height=GRID.height)
# The node tests that wait for job results run the jobs at nice 10, not at the default 'idle': beside busy
# processes (a loaded CI machine) SCHED_IDLE job processes get almost no CPU. 'idle' has tests of its own.
WAITED_JOBS = dict(job_priority='10')
# how long a camera_group waits for a stitcher's subscriptions (wait_for_subscribers_s): a stitcher's
# start compiles the numba kernels in a fresh clone (19 s seen), longer than camera_group's default 10 s
STITCHER_READY_S = 90.0


def probe_outputs(graph):
    """A node subscribed to the stitcher's outputs: (the node, what it received by kind)."""
    node = graph.add(Node('probe', context=graph.ctx))
    got = {'erp': [], 'group': [], 'diag': [], 'jpeg': [], 'coverage': []}
    q = qos('reliable', 200)
    node.create_subscription(Image, '/pano/erp', got['erp'].append, q)
    node.create_subscription(Header, '/pano/group', got['group'].append, q)
    node.create_subscription(CompressedImage, '/pano/erp/compressed', got['jpeg'].append, q)
    node.create_subscription(DiagnosticArray, '/diagnostics',
                              lambda m: got['diag'].append(m) if m.status[0].name.startswith('/stitcher:') else None, q)
    return node, got


class FakeCameras:
    """Publishes the cached groups at `rate_hz` on the four camera topics; `skip` / `bad` per camera."""

    def __init__(self, graph, small, rate_hz=20.0):
        self.node = graph.add(Node('fake_cameras', context=graph.ctx))
        self.pubs = [self.node.create_publisher(Image, f'/pano/cam{i}/image_raw', qos('reliable', 5))
                     for i in range(4)]
        self.small, self.period = small, 1.0 / rate_hz
        self.skip: set[int] = set()
        self.bad: dict[int, str] = {}
        self.stamps: list[tuple[int, frozenset]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self):
        self._thread.start()

    def _run(self):
        k, next_t = 0, time.monotonic()
        while not self._stop.is_set():
            stamp = time.time_ns()
            images = self.small['images'][k % self.small['n_groups']]
            for i, pub in enumerate(self.pubs):
                if i in self.skip:
                    continue
                image = images[i]
                if self.bad.get(i) == 'size':
                    image = image[:-8]
                msg = conversions.image_to_msg(image, stamp, f'pano_cam{i}')
                if self.bad.get(i) == 'encoding':
                    msg.encoding = '16UC1'
                pub.publish(msg)
            self.stamps.append((stamp, frozenset(self.skip), k % self.small['n_groups']))
            k += 1
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=5)


def wait_diag(graph, got, predicate, timeout):
    """Wait for a diagnostics message that satisfies `predicate`; on a timeout, print the last one."""
    if graph.wait_for(lambda: got['diag'] and predicate(diag_values(got['diag'][-1])), timeout):
        return True
    last = diag_values(got['diag'][-1]) if got['diag'] else {}
    print('last diagnostics:', {k: last.get(k) for k in ('_level', '_message', 'absent_cameras')}, file=sys.stderr)
    return False


@contextmanager
def fed_stitcher(small, rate_hz=20.0, **params):
    """A started stitcher (`params` over the small rig's) fed by FakeCameras once it subscribes:
    yields the graph, the stitcher, the cameras and what the probe received."""
    graph = Graph()
    cams = None
    try:
        _, got = probe_outputs(graph)
        stitcher = graph.add(Stitcher(context=graph.ctx, parameter_overrides=overrides(
            dict(calib=small['calib']) | WAITED_JOBS | params | SMALL_ERP)))
        cams = FakeCameras(graph, small, rate_hz)
        graph.start()
        # generous deadlines (conditions, not sleeps): a busy machine only makes this slower
        assert graph.wait_for(lambda: cams.pubs[0].get_subscription_count(), 30)
        cams.start()
        yield graph, stitcher, cams, got
    finally:
        if cams is not None:
            cams.stop()
        graph.close()
