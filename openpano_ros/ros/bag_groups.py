"""Replay groups from a bag in stamp order, whatever the storage order (ROS-free, rosbags).

A first pass reads only the header stamps (nothing decoded) and plans the read: how many messages a
buffer must hold to pass them on in stamp order (none for an ordinary bag, at most REORDER_MAX_BYTES),
and the epochs: a jump of the whole rig starts a new one, a stretch held by too few cameras or groups
is left out and counted implausible. The second pass decodes and groups the messages by stamp.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from openpano_ros.core.pipeline.group import Group
from openpano_ros.ros.bag_io import BagMessageError, BagReader, ReadCounters, corrupt_message, lost_span, peek_stamp
from openpano_ros.ros.conversions import compressed_size, stamp_ns


def decode_image_msg(msg, msgtype: str) -> np.ndarray:
    """sensor_msgs Image / CompressedImage (rosbags object) -> uint8 RGB (H, W, 3)."""
    import cv2

    from openpano_ros.ros import conversions
    if msgtype.endswith('CompressedImage'):
        image = conversions.decode_compressed(msg.format, msg.data)
    else:
        image = conversions.image_from_fields(msg.encoding, msg.height, msg.width, msg.step, msg.data)
    if image.ndim == 2:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_GRAY2RGB)
    return image


def estimate_groups(reader: BagReader, connections: list[list]) -> int:
    """Upper bound on the number of groups: the fewest messages of one camera topic."""
    return min(sum(c.msgcount for c in conns) for conns in connections) if connections else 0


REORDER_MAX_BYTES = 512 << 20  # messages held to restore stamp order; beyond this the oldest goes on (may be late)
MIN_EPOCH_GROUPS = 3  # a stretch of stamps is an epoch when most cameras have this many messages in it


@dataclass(frozen=True)
class StampPlan:
    """A first pass over the stamps: the messages (storage index) whose stamps lie in no epoch, how many
    messages a buffer must hold to pass the rest on in stamp order, and the jumps between epochs."""

    stamps: list[int | None]
    implausible: frozenset[int]
    depth: int
    jumps: int


def reorder_depth(stamps: list[int]) -> int:
    """The most messages stored before one that have later stamps than it (a Fenwick tree over stamp ranks)."""
    if all(a <= b for a, b in zip(stamps, stamps[1:])):
        return 0
    ranks = {s: r for r, s in enumerate(sorted(set(stamps)), 1)}
    tree = [0] * (len(ranks) + 1)
    depth = 0
    for n, stamp in enumerate(stamps):
        i = rank = ranks[stamp]
        not_later = 0
        while i:
            not_later, i = not_later + tree[i], i & (i - 1)
        depth = max(depth, n - not_later)
        while rank < len(tree):
            tree[rank], rank = tree[rank] + 1, rank + (rank & -rank)
    return depth


def plan_stamps(stamps: list[int | None], cameras: list[int], n_cameras: int, window_ns: int) -> StampPlan:
    """Epochs are the stretches of the sorted stamps split where they jump by more than `window_ns` (or
    four frame periods, the median step of a camera's stamps, where that is longer; 0: no split): the
    longest stretch, and every one where most cameras have MIN_EPOCH_GROUPS messages or more. The
    messages of the other stretches are implausible."""
    known = sorted((s, cameras[i], i) for i, s in enumerate(stamps) if s is not None)
    steps = []
    for camera in range(n_cameras):
        own = [s for s, cam, _ in known if cam == camera]
        steps += [b - a for a, b in zip(own, own[1:]) if b > a]
    gap = max(window_ns, 4 * int(np.median(steps))) if window_ns > 0 and steps else None
    cuts = [k for k in range(1, len(known)) if gap is not None and known[k][0] - known[k - 1][0] > gap]
    stretches = [known[a:b] for a, b in zip([0, *cuts], [*cuts, len(known)])]
    longest = max(stretches, key=len, default=[])
    implausible: set[int] = set()
    epochs = 0
    for stretch in stretches:
        per_camera = np.bincount([cam for _, cam, _ in stretch], minlength=n_cameras)
        if stretch is longest or 2 * int(np.sum(per_camera >= MIN_EPOCH_GROUPS)) > n_cameras:
            epochs += 1
        else:
            implausible.update(i for _, _, i in stretch)
    kept = [s for i, s in enumerate(stamps) if s is not None and i not in implausible]
    return StampPlan(stamps, frozenset(implausible), reorder_depth(kept), max(epochs - 1, 0))


def iter_image_groups(reader: BagReader, topics: list[str], connections: list[list], *,
                      tolerance_ns: int = 0, max_pending: int = 10, on_error=None,
                      check=None, counters: ReadCounters | None = None, stop=None, max_future_s: float = 1.0):
    """Yield complete :class:`Group` s (header stamp of camera 0, RGB images) in stamp order from an
    opened reader, memory bounded by ``max_pending`` and REORDER_MAX_BYTES.

    A first pass reads the header stamps (no decoding; :func:`plan_stamps`): stamps in no epoch (beyond
    ``max_future_s`` of the rest, on too few cameras to be a jump of the rig) are left out and counted
    implausible, and the messages are passed on in stamp order through a buffer just deep enough for
    the bag's storage order. Messages are kept serialized until passed on, then parsed (not decoded)
    until their group is complete; older incomplete slots are evicted (counted). ``on_error(BagMessageError)``
    is called for a message that does not deserialize or decode (its group is skipped);
    ``check(camera, shape, topic)`` may raise ValueError for images that do not fit the rig: it sees the
    (height, width) an Image or the PNG/JPEG header declares before anything is decoded, then the decoded
    shape. ``stop()`` -> True ends the reading early.
    """
    import heapq

    from openpano_ros.core.pipeline.group_sync import GroupSynchronizer

    counters = counters if counters is not None else ReadCounters()
    if counters.errors_by_topic is None:
        counters.errors_by_topic = {}
    errors_by_topic = counters.errors_by_topic
    camera_of = {conn.id: i for i, conns in enumerate(connections) for conn in conns}
    all_conns = [conn for conns in connections for conn in conns]
    sync = GroupSynchronizer(len(topics), max_pending, int(tolerance_ns), camera_timeout_s=0.0, max_future_s=0.0)

    def fail(err: BagMessageError, camera: int | None = None) -> None:
        counters.errors += 1
        errors_by_topic[err.topic] = errors_by_topic.get(err.topic, 0) + 1
        if camera is not None and err.stamp_ns is not None and not err.recorded:
            sync.reject(camera, err.stamp_ns)
        if on_error is not None:
            on_error(err)

    def deliver(conn, log_ns: int, raw):
        cam = camera_of[conn.id]
        try:
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = stamp_ns(msg)
        except Exception as exc:  # corrupt or truncated serialization
            fail(corrupt_message(reader, conn, log_ns, raw, exc), cam)
            return
        for synced in sync.add(cam, stamp, (conn.topic, conn.msgtype, msg)):
            images = []
            for k, (topic, msgtype, item) in enumerate(synced.items):
                try:
                    if check is not None:  # the declared size, before decoding allocates it
                        compressed = msgtype.endswith('CompressedImage')
                        width, height = compressed_size(item.data) if compressed else (item.width, item.height)
                        check(k, (int(height), int(width)), topic)
                    image = decode_image_msg(item, msgtype)
                    if check is not None:
                        check(k, image.shape, topic)
                except ValueError as exc:
                    fail(BagMessageError(topic, synced.stamps_ns[k], str(exc)))
                    counters.skipped += 1
                    break
                images.append(image)
            else:
                counters.groups += 1
                stamps = [int(s) for s in synced.stamps_ns if s is not None]  # all there: every camera decoded
                yield Group(synced.stamp_ns, images, stamps_ns=stamps)

    stamps, cameras = [], []
    for conn, _, raw in reader.messages(all_conns):
        if stop is not None and stop():
            return
        stamps.append(peek_stamp(raw, reader.is2))
        cameras.append(camera_of[conn.id])
    plan = plan_stamps(stamps, cameras, len(topics), round(max_future_s * 1e9))
    counters.reorder_depth, counters.jumps = plan.depth, plan.jumps
    counters.lost, counters.lost_span_ns = sum(n or 0 for n, _, _ in reader.lost), lost_span(reader.lost)
    held: list[tuple[int, int, Any, int, bytes]] = []  # (stamp, storage index, connection, log time, raw)
    held_bytes, finished, implausible = 0, False, 0
    try:
        for index, (conn, log_ns, raw) in enumerate(reader.messages(all_conns)):
            if stop is not None and stop():
                break
            counters.messages += 1
            stamp = plan.stamps[index] if index < len(plan.stamps) else None
            if index in plan.implausible:
                implausible += 1
                continue
            if stamp is None:  # no readable header stamp: passed on as it comes (it will not deserialize)
                yield from deliver(conn, log_ns, raw)
                continue
            heapq.heappush(held, (stamp, index, conn, log_ns, raw))
            held_bytes += len(raw)
            while len(held) > plan.depth or held_bytes > REORDER_MAX_BYTES:
                _, _, conn, log_ns, raw = heapq.heappop(held)
                held_bytes -= len(raw)
                yield from deliver(conn, log_ns, raw)
        else:
            while held:
                _, _, conn, log_ns, raw = heapq.heappop(held)
                yield from deliver(conn, log_ns, raw)
            finished = True
    finally:  # also when the caller stops early (slots still pending then are not counted)
        counters.incomplete = sync.counters.incomplete + (sync.pending() if finished else 0)
        counters.skipped += sync.counters.skipped
        counters.late = sync.counters.late_groups
        counters.implausible = implausible
