"""Replay input and pacing: the bag's synchronized groups read ahead by a thread, and the run that takes them
through the stitcher `--fast` or paced at `--rate` into its drop-oldest queue."""
from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

from openpano_ros.cli.replay.report import ErrorReport, Progress
from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.process_tuning import freeze_startup_objects
from openpano_ros.ros import bag_groups, bag_io
from openpano_ros.ros.bag_io import BagMessageError, ReadCounters

END = object()  # the feed's end marker


class GroupFeed:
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
            reader = bag_io.opened_bag(self.bag)
            try:
                connections = bag_io.resolve_camera_connections(reader, self.topics, self.bag)
                groups = bag_groups.iter_image_groups(
                    reader, self.topics, connections,
                    tolerance_ns=round(float(self.settings['sync_tolerance_s']) * 1e9),
                    max_pending=int(self.settings['sync_buffer']), on_error=self.errors, check=self.check,
                    counters=self.counters, stop=self.stop.is_set, max_future_s=float(self.settings['max_future_s']))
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
            self._put(END)

    def take(self):
        """Next group (None at the end or on stop)."""
        while not self.stop.is_set():
            try:
                item = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            return None if item is END else item
        return None


class ReplayRun:
    """One bag through the scheduled stitcher into the sink, `--fast` or paced at `--rate`."""

    def __init__(self, stitcher, sink, feed: GroupFeed, stop: threading.Event, progress: Progress,
                 errors: ErrorReport, export_images: bool,
                 pose_at: Callable[[int], Pose | None] = lambda stamp_ns: None, poses_rejected: int = 0) -> None:
        self.stitcher, self.sink, self.feed, self.stop = stitcher, sink, feed, stop
        self.pose_at = pose_at  # the rig's pose at a group stamp (navigation log or bag), or None
        self.posed, self.poses_rejected = 0, poses_rejected  # groups given a pose; bag poses left out
        self.progress, self.errors, self.export_images = progress, errors, export_images
        self.latencies: list[float] = []
        self.arrivals: list[float] = []
        self.completions: list[float] = []
        self.drop_times: list[float] = []  # arrival of each group that made the queue drop one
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

    def _group(self, item) -> Group:
        pose = self.pose_at(item.stamp_ns)
        self.posed += pose is not None
        return Group(item.stamp_ns, item.images, pose=pose)

    def fast(self, sync_jobs: bool) -> None:
        """Every group in turn, as fast as possible."""
        while not self.stop.is_set():
            item = self.feed.take()
            if item is None:
                break
            group = self._group(item)
            self.arrivals.append(group.arrival)
            self._render(group)
            if sync_jobs:
                self.stitcher.wait_for_jobs()
            self.progress.update(len(self.arrivals))

    def paced(self, rate: float) -> None:
        """Groups arrive at `rate` into the stitcher's drop-oldest queue (a feeder thread); this
        thread renders what it takes from the queue, as the node's render thread does. Before
        the clock starts, the first group warms the stitcher up (compiled kernels, job process,
        the first estimate; core.pipeline.scheduler.warm_up) and is then fed like every other."""
        feeding_done = threading.Event()
        first = self.feed.take()
        if first is None:
            return
        self.stitcher.warm_up(Group(first.stamp_ns, first.images))
        freeze_startup_objects()  # as the node does once warm

        def feed() -> None:
            try:
                due, item = time.monotonic(), first
                while not self.stop.is_set():
                    item = item or self.feed.take()
                    if item is None:
                        break
                    delay = due - time.monotonic()
                    if delay > 0 and self.stop.wait(delay):
                        break
                    group = self._group(item)
                    self.arrivals.append(group.arrival)
                    dropped = self.stitcher.counters.dropped
                    self.stitcher.submit(group)
                    if self.stitcher.counters.dropped > dropped:
                        self.drop_times.append(group.arrival)
                    item = None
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
