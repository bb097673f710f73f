"""Exact-stamp synchronizer: completion, ordering, bounds, tolerance, timeouts, rejection."""
import pytest

from openpano_ros.core.pipeline.group_sync import GroupSynchronizer

MS = 1_000_000


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_emits_when_all_cameras_share_a_stamp_in_any_arrival_order():
    sync = GroupSynchronizer(4, clock=Clock())
    out = []
    for cam in (2, 0, 3):
        out += sync.add(cam, 100, f'c{cam}')
    assert out == []
    out = sync.add(1, 100, 'c1')
    assert len(out) == 1 and out[0].stamp_ns == 100 and out[0].items == ['c0', 'c1', 'c2', 'c3']
    assert out[0].present == (True,) * 4 and not out[0].degraded
    assert sync.pending() == 0 and sync.counters.groups == 1


def test_interleaved_stamps_and_older_incomplete_slot_dropped():
    sync = GroupSynchronizer(3, clock=Clock())
    sync.add(0, 1, 'a')          # stamp 1 never completes (cam 1, 2 lose it)
    sync.add(0, 2, 'a')
    sync.add(1, 2, 'b')
    groups = sync.add(2, 2, 'c')
    assert [g.stamp_ns for g in groups] == [2]
    assert sync.counters.incomplete == 1 and sync.pending() == 0
    # a late image of an emitted stamp is discarded
    assert sync.add(1, 1, 'late') == [] and sync.counters.late == 1 and sync.pending() == 0


def test_pending_slots_are_bounded():
    sync = GroupSynchronizer(2, max_pending=5, camera_timeout_s=0, clock=Clock())
    for stamp in range(100):
        sync.add(0, stamp, stamp)      # camera 1 silent, no timeout: nothing completes
    assert sync.pending() == 5 and sync.counters.incomplete == 95
    groups = sync.add(1, 99, 'x')
    assert [g.stamp_ns for g in groups] == [99] and sync.counters.incomplete == 99


def test_out_of_order_stamps_across_cameras():
    sync = GroupSynchronizer(2, clock=Clock())
    sync.add(0, 20, 'a20')
    sync.add(1, 10, 'b10')
    sync.add(0, 10, 'a10')
    groups = sync.add(1, 20, 'b20')
    # stamp 10 completed first (when a10 arrived)
    assert sync.counters.groups == 2 and [g.stamp_ns for g in groups] == [20]


def test_tolerance_matches_nearby_stamps_and_reports_spread():
    sync = GroupSynchronizer(3, tolerance_ns=2 * MS, clock=Clock())
    sync.add(0, 1000 * MS, 'a')
    sync.add(1, 1001 * MS, 'b')
    groups = sync.add(2, 999 * MS, 'c')
    assert len(groups) == 1 and groups[0].stamp_ns == 1000 * MS  # cam0's stamp
    assert groups[0].stamp_spread_ns == 2 * MS
    exact = GroupSynchronizer(2, clock=Clock())
    exact.add(0, 1000 * MS, 'a')
    assert exact.add(1, 1001 * MS, 'b') == []


def test_camera_timeout_degrades_and_recovers():
    clock = Clock()
    sync = GroupSynchronizer(4, camera_timeout_s=0.5, clock=clock)
    stamp = 0
    emitted = []

    def step(cams):
        nonlocal stamp
        stamp += 50 * MS
        clock.t += 0.05
        for cam in cams:
            emitted.extend(sync.add(cam, stamp, cam))
        emitted.extend(sync.poll())

    for _ in range(5):
        step([0, 1, 2, 3])
    assert len(emitted) == 5 and sync.absent() == []
    for _ in range(20):  # camera 2 silent for 1 s
        step([0, 1, 3])
    degraded = [g for g in emitted if g.degraded]
    assert sync.absent() == [2]
    assert all(g.items[2] is None and g.present == (True, True, False, True) for g in degraded)
    # the groups that waited for camera 2 (<= max_pending) come out degraded at the timeout,
    # the rest at once; none is lost except by the pending bound, none twice
    assert len(degraded) + sync.counters.incomplete == 20 and len(degraded) >= 10
    stamps = [g.stamp_ns for g in emitted]
    assert stamps == sorted(set(stamps))
    before = len(emitted)
    for _ in range(5):  # camera 2 returns
        step([0, 1, 2, 3])
    assert sync.absent() == []
    assert len(emitted) - before == 5 and not any(g.degraded for g in emitted[before:])
    assert sync.pending() <= sync.max_pending


def test_camera_never_seen_times_out_from_start():
    clock = Clock()
    sync = GroupSynchronizer(2, camera_timeout_s=0.5, clock=clock)
    clock.t = 0.3
    assert sync.add(0, 1, 'a') == []
    clock.t = 0.6
    groups = sync.poll()
    assert len(groups) == 1 and groups[0].present == (True, False)


def test_stale_camera_stays_absent():
    """A camera that only delivers old stamps must not block the others."""
    clock = Clock()
    sync = GroupSynchronizer(2, camera_timeout_s=0.5, clock=clock)
    for k in range(1, 30):
        clock.t = k * 0.05
        sync.add(0, k * 100, 'a')
        sync.add(1, max(1, (k - 20)) * 100 if k > 12 else k * 100, 'b')  # falls behind after k=12
        sync.poll()
    assert sync.absent() == [1]
    assert sync.counters.degraded > 0


def test_rejected_stamp_skips_the_group_once():
    sync = GroupSynchronizer(3, clock=Clock())
    sync.add(0, 5, 'a')
    sync.reject(1, 5)
    assert sync.add(2, 5, 'c') == [] and sync.pending() == 0
    assert sync.counters.skipped == 1
    sync.add(0, 6, 'a')
    sync.add(1, 6, 'b')
    assert len(sync.add(2, 6, 'c')) == 1


def test_bad_arguments():
    with pytest.raises(ValueError):
        GroupSynchronizer(0)
    with pytest.raises(IndexError):
        GroupSynchronizer(2).add(2, 0, None)


def test_input_resuming_after_total_silence_waits_for_all_cameras():
    clock = Clock()
    sync = GroupSynchronizer(3, camera_timeout_s=0.5, clock=clock)
    clock.t = 10.0  # nothing for 10 s (e.g. the publisher started late)
    assert sync.absent() == [0, 1, 2]
    assert sync.add(0, 1, 'a') == [] and sync.poll() == []  # no degraded group of camera 0 alone
    clock.t = 10.01
    sync.add(1, 1, 'b')
    groups = sync.add(2, 1, 'c')
    assert len(groups) == 1 and not groups[0].degraded
