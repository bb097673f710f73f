"""Hostile stamps through the synchronizer (issue 18, classes 1 and 2): future and past stamps on one
camera, a full buffer of them, a whole-rig clock jump, a lone camera, descending stamps."""
from openpano_ros.core.pipeline.group_sync import GroupSynchronizer

MS = 1_000_000
PERIOD_NS = 50 * MS  # 20 Hz groups
BASE_NS = 1_700_000_000 * 1000 * MS  # a wall-clock stamp


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class Rig:
    """Four cameras at 20 Hz on a fake clock; every emitted group is kept with the time it came out."""

    def __init__(self, n=4, **kwargs):
        self.clock = Clock()
        self.sync = GroupSynchronizer(n, clock=self.clock, **kwargs)
        self.n = n
        self.emitted: list[tuple[int, float]] = []  # (stamp, emission time)

    def add(self, cam, stamp):
        self.emitted += [(g.stamp_ns, self.clock.t) for g in self.sync.add(cam, stamp, f'{cam}@{stamp}')]

    def group(self, k, bad=None):
        """Group k on every camera, camera `bad[0]` stamped with offset `bad[1]` instead."""
        self.clock.t = k * PERIOD_NS * 1e-9
        for cam in range(self.n):
            offset = bad[1] if bad is not None and cam == bad[0] else 0
            self.add(cam, BASE_NS + k * PERIOD_NS + offset)
        self.emitted += [(g.stamp_ns, self.clock.t) for g in self.sync.poll()]

    def stamps(self):
        return [stamp for stamp, _ in self.emitted]


def test_future_stamps_on_one_camera_are_rejected_and_output_resumes_at_once():
    rig = Rig()
    for k in range(20):
        rig.group(k)
    assert len(rig.emitted) == 20
    # 15 frames of camera 1 stamped +1000 s, 30 ms apart (they would fill the 10 slots)
    for j in range(15):
        rig.clock.t = 1.0 + j * 0.03
        rig.add(1, BASE_NS + 1000 * 10**9 + j * 30 * MS)
    for k in range(20, 40):  # the other cameras deliver good frames all along; camera 1 again from 30
        rig.group(k, bad=(1, 1000 * 10**9) if k < 30 else None)
    assert rig.sync.counters.implausible == [0, 25, 0, 0]
    assert rig.sync.last_implausible[1] == ('stamp 1700001001.450000 s is +1000.050 s from the newest group '
                                            '(max_future_s 1); rejected')  # group 29 against group 28
    after = [(stamp, t) for stamp, t in rig.emitted if stamp >= BASE_NS + 30 * PERIOD_NS]
    # every good group after the bad frames, each emitted the moment its last image came
    assert [stamp for stamp, _ in after] == [BASE_NS + k * PERIOD_NS for k in range(30, 40)]
    assert all(abs(t - (stamp - BASE_NS) * 1e-9) < 1e-9 for stamp, t in after)
    stamps = rig.stamps()
    assert stamps == sorted(set(stamps)) and max(stamps) < BASE_NS + 1000 * 10**9
    # camera 1 was absent (0.5 s timeout) during its bad frames: degraded groups kept the output going
    degraded = [s for s in stamps if BASE_NS + 20 * PERIOD_NS <= s < BASE_NS + 30 * PERIOD_NS]
    assert len(degraded) >= 1 and rig.sync.counters.degraded == len(degraded)
    assert rig.sync.pending() <= rig.sync.max_pending


def test_future_stamps_before_the_first_group_do_not_block_it():
    rig = Rig()
    for j in range(15):  # camera 0 starts first, +1000 s: nothing to judge it against yet for the first
        rig.add(0, BASE_NS + 1000 * 10**9 + j * 30 * MS)
    assert rig.sync.counters.implausible == [0, 0, 0, 0] and rig.sync.pending() == 10
    for k in range(5):
        rig.group(k)
    # the good slots were not the evicted ones: every good group came out, at once
    assert rig.stamps() == [BASE_NS + k * PERIOD_NS for k in range(5)]
    assert rig.sync.pending() == 0  # the +1000 s slots were dropped beyond the window
    assert rig.sync.counters.incomplete == 15


def test_full_buffer_evicts_the_implausible_slot_not_the_oldest():
    rig = Rig(n=2, camera_timeout_s=0)
    for j in range(10):  # camera 0 alone, far ahead: fills the buffer before any reference exists
        rig.add(0, BASE_NS + 500 * 10**9 + j * PERIOD_NS)
    rig.add(0, BASE_NS)  # a good stamp: the buffer is full, a far slot goes
    assert rig.sync.pending() == 10 and BASE_NS in rig.sync._slots
    rig.add(1, BASE_NS)
    assert rig.stamps() == [BASE_NS]


def test_past_stamps_on_one_camera_are_rejected():
    rig = Rig()
    for k in range(30):
        rig.group(k, bad=(2, -1000 * 10**9) if 10 <= k < 20 else None)
    assert rig.sync.counters.implausible == [0, 0, 10, 0]
    assert rig.sync.counters.late == 0 and rig.sync.counters.reanchored == 0
    assert rig.stamps()[-10:] == [BASE_NS + k * PERIOD_NS for k in range(20, 30)]


def test_whole_rig_clock_jump_is_followed():
    rig = Rig()
    for k in range(10):
        rig.group(k)
    jump = 3600 * 10**9  # every camera jumps by +3600 s (a clock source change)
    for k in range(10, 20):
        rig.clock.t = k * PERIOD_NS * 1e-9
        for cam in range(4):
            rig.add(cam, BASE_NS + jump + k * PERIOD_NS)
    stamps = rig.stamps()
    # the first jumped group is lost while the cameras come to agree, then every group comes out
    assert stamps[10:] == [BASE_NS + jump + k * PERIOD_NS for k in range(11, 20)]
    assert rig.sync.counters.reanchored == 1 and rig.sync.counters.implausible == [1, 1, 0, 0]


def test_lone_camera_rejects_a_glitch_and_follows_a_lasting_jump():
    rig = Rig(n=1)
    for k in range(10):
        rig.group(k)
    for j in range(15):  # 0.42 s of +1000 s stamps: a glitch
        rig.clock.t = 0.5 + j * 0.03
        rig.add(0, BASE_NS + 1000 * 10**9 + j * 30 * MS)
    assert rig.sync.counters.implausible == [15]
    rig.group(20)
    assert rig.stamps()[-1] == BASE_NS + 20 * PERIOD_NS
    for j in range(30):  # 1.5 s of a new clock: followed once no group came for max_future_s (1 s)
        rig.clock.t = 1.07 + j * 0.05
        rig.add(0, BASE_NS + 1000 * 10**9 + j * PERIOD_NS)
    followed = [s for s in rig.stamps() if s > BASE_NS + 1000 * 10**9]
    assert followed == [BASE_NS + 1000 * 10**9 + j * PERIOD_NS for j in range(19, 30)]  # from 1.07 + 0.95 s
    assert rig.sync.counters.reanchored == 1 and rig.sync.counters.implausible == [15 + 19]


def test_descending_stamps_are_counted_not_lost_silently():
    """A bag with descending header stamps: one group comes out, every other one is counted."""
    rig = Rig(camera_timeout_s=0)
    n_groups = 10
    for k in reversed(range(n_groups)):
        for cam in range(4):
            rig.add(cam, BASE_NS + k * PERIOD_NS)
    c = rig.sync.counters
    assert rig.stamps() == [BASE_NS + 9 * PERIOD_NS]
    assert c.late == 4 * 9 and c.late_groups == 9 and c.out_of_order == [9, 9, 9, 9]
    assert c.groups + c.incomplete + c.late_groups == n_groups  # every group accounted for once


def test_a_late_image_of_a_dropped_slot_is_not_counted_twice():
    rig = Rig(n=3, camera_timeout_s=0)
    rig.add(0, BASE_NS)  # never completes
    for cam in range(3):
        rig.add(cam, BASE_NS + PERIOD_NS)
    rig.add(1, BASE_NS)  # late image of the slot already dropped as incomplete
    c = rig.sync.counters
    assert (c.groups, c.incomplete, c.late, c.late_groups) == (1, 1, 1, 0)
    assert c.out_of_order == [0, 1, 0]


def test_max_future_off_keeps_every_stamp_and_bad_values_are_refused():
    rig = Rig(max_future_s=0)
    rig.add(0, BASE_NS + 1000 * 10**9)
    assert rig.sync.counters.implausible == [0, 0, 0, 0] and rig.sync.pending() == 1
    for bad in (-1.0, float('nan'), 1e-3):
        try:
            GroupSynchronizer(2, tolerance_ns=2 * MS, max_future_s=bad)
        except ValueError as exc:
            assert 'max_future_s' in str(exc)
        else:
            raise AssertionError(f'max_future_s={bad} accepted')
