import os
import threading
import time

import numpy as np
import pytest

from openpano_ros.core.formation.protocol import jobs_of
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.scheduler import GroupQueue, ScheduledStitcher
from openpano_ros.evaluation.soak import graph_processes


class ScriptedFormation:
    """Records every event; radius jobs block until released so completion order is controlled."""

    def __init__(self):
        self.events = []
        self.release = threading.Event()
        self.release.set()
        self.depth_release = threading.Event()
        self.depth_release.set()
        self.state = 'initial'

    def render(self, images):
        self.events.append(('render', int(images[0][0, 0]), self.state))
        return np.full((2, 4), int(images[0][0, 0]), np.uint8)

    def jobs(self, group, kinds):
        makers = {'radius': self.radius_job, 'exposure': self.exposure_job, 'depth': self.depth_job,
                  'transport': self.transport_job}
        return jobs_of(makers, group, kinds)

    def radius_job(self, group):
        source = group.index

        def job():
            self.release.wait(5)
            if source == 10:
                raise RuntimeError('features exploded')
            return ('radius', source)
        self.events.append(('submit radius', source))
        return job

    def exposure_job(self, group):
        self.events.append(('submit exposure', group.index))
        return lambda: ('exposure', group.index)

    def depth_job(self, group):
        """Due on the groups in `depth_due` (none by default)."""
        if group.index not in getattr(self, 'depth_due', ()):
            return None
        self.events.append(('submit depth', group.index))
        source = group.index

        def job():
            self.depth_release.wait(5)
            return ('depth', source)
        return job

    def transport_job(self, group):
        """Due on the groups in `transport_due` (none by default)."""
        if group.index not in getattr(self, 'transport_due', ()):
            return None
        self.events.append(('submit transport', group.index))
        return lambda: ('transport', group.index)

    def accept(self, result, group_index):
        self.events.append(('accept', result, group_index))
        self.state = f'{result[0]}@{result[1]}'


def group(value):
    return Group(stamp_ns=value, images=[np.full((2, 2), value, np.uint8)])


def test_queue_drops_oldest():
    queue = GroupQueue(2)
    assert queue.put(group(1)) is None and queue.put(group(2)) is None
    assert queue.put(group(3)).stamp_ns == 1
    assert [queue.get(0).stamp_ns, queue.get(0).stamp_ns] == [2, 3]
    assert queue.get(0.01) is None
    with pytest.raises(ValueError):
        GroupQueue(0)


def test_schedule_of_jobs_and_acceptance():
    formation = ScriptedFormation()
    stitcher = ScheduledStitcher(formation)
    try:
        first = stitcher.process(group(0))
        # the first group is initialized synchronously: both jobs accepted before its render
        assert formation.events == [('submit exposure', 0), ('submit radius', 0),
                                    ('accept', ('exposure', 0), 0), ('accept', ('radius', 0), 0),
                                    ('render', 0, 'radius@0')]
        assert first.group.index == 0 and first.erp[0, 0] == 0
        formation.events.clear()
        formation.release.clear()  # the job of group 5 keeps running
        for k in range(1, 11):
            stitcher.process(group(k))
        submits = [e for e in formation.events if e[0].startswith('submit')]
        assert submits == [('submit radius', 5), ('submit exposure', 10)]  # group 10: radius job still running
        formation.release.set()
        time.sleep(0.2)
        formation.events.clear()
        out = stitcher.process(group(11))
        # results of groups 5 and 10 accepted at group 11, tagged with their source index
        assert ('accept', ('radius', 5), 11) in formation.events
        assert ('accept', ('exposure', 10), 11) in formation.events
        assert out.group.index == 11
        for k in range(12, 16):
            stitcher.process(group(k))
        time.sleep(0.2)
        stitcher.process(group(16))
        assert stitcher.counters.jobs_failed == 0
        assert stitcher.counters.published == stitcher.counters.processed == 17
    finally:
        stitcher.close()
    assert not any(t.name.startswith(('openpano-state', 'openpano-depth')) for t in threading.enumerate())


def test_depth_and_transport_jobs_are_asked_for_on_every_group_and_counted_by_kind():
    formation = ScriptedFormation()
    formation.depth_due, formation.transport_due = {0, 3, 4, 7}, {2, 5}
    stitcher = ScheduledStitcher(formation, radius_every=100, exposure_every=100)
    try:
        stitcher.process(group(0))
        assert ('accept', ('depth', 0), 0) in formation.events  # initialized with the others
        for k in range(1, 9):
            stitcher.process(group(k))
            stitcher.wait_for_jobs()
        assert [e[1] for e in formation.events if e[0] == 'submit depth'] == [0, 3, 4, 7]
        assert [(e[1][1], e[2]) for e in formation.events if e[0] == 'accept' and e[1][0] == 'depth'] == [
            (0, 0), (3, 4), (4, 5), (7, 8)]
        assert [(e[1][1], e[2]) for e in formation.events if e[0] == 'accept' and e[1][0] == 'transport'] == [
            (2, 3), (5, 6)]
        assert stitcher.counters.accepted_by_kind == {'exposure': 1, 'radius': 1, 'depth': 4, 'transport': 2}
    finally:
        stitcher.close()


def test_a_running_depth_job_does_not_hold_back_exposure_and_radius_jobs():
    formation = ScriptedFormation()
    formation.depth_due = {1}
    stitcher = ScheduledStitcher(formation, radius_every=2, exposure_every=2)
    try:
        stitcher.process(group(0))
        formation.depth_release.clear()  # the depth job of group 1 keeps running
        for k in range(1, 8):
            stitcher.process(group(k))
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and not all(  # all but the depth job done
                    future.done() for kind, future in stitcher._pending.items() if kind != 'depth'):
                time.sleep(0.01)
        accepted = stitcher.counters.accepted_by_kind
        assert accepted['depth'] == 0 and accepted['exposure'] == accepted['radius'] == 1 + 3  # groups 0, 2, 4, 6
        formation.depth_release.set()
        stitcher.wait_for_jobs()
        stitcher.process(group(8))
        assert ('accept', ('depth', 1), 8) in formation.events
    finally:
        stitcher.close()


def test_failed_job_keeps_state_and_is_counted():
    formation = ScriptedFormation()
    stitcher = ScheduledStitcher(formation, radius_every=10, exposure_every=1000)
    try:
        for k in range(11):
            stitcher.process(group(k))
        time.sleep(0.1)
        stitcher.process(group(11))
        assert stitcher.counters.jobs_failed == 1
        assert 'features exploded' in stitcher.last_job_error
        assert formation.state == 'radius@0'
    finally:
        stitcher.close()


def test_drop_accounting_with_a_slow_consumer():
    formation = ScriptedFormation()
    stitcher = ScheduledStitcher(formation, queue_size=2)
    try:
        for k in range(10):
            stitcher.submit(group(k))
        outputs = []
        while (out := stitcher.process_next(timeout=0.01)) is not None:
            outputs.append(out)
        # only the two newest groups survive; each output is rendered from its own images
        assert [o.erp[0, 0] for o in outputs] == [8, 9]
        assert [o.group.index for o in outputs] == [0, 1]
        c = stitcher.counters
        assert (c.input, c.dropped, c.published) == (10, 8, 2)
        assert c.drop_rate == pytest.approx(0.8)
    finally:
        stitcher.close()


def test_process_runner_accepts_the_same_state_as_the_thread(half_rig, half_bank):
    from openpano_ros.core.formation.methods import make_formation
    from openpano_ros.sim import SceneConfig, load_or_render_sequence
    groups = load_or_render_sequence(half_rig, SceneConfig(kind='near'), 3)
    radii, erps = {}, {}
    for runner in ('thread', 'process'):
        formation = make_formation('ours', half_bank)
        stitcher = ScheduledStitcher(formation, radius_every=2, exposure_every=2, job_runner=runner)
        try:
            for k in range(7):
                g = groups[k % len(groups)]
                out = stitcher.process(Group(g.stamp_ns + k, g.images))
                stitcher.wait_for_jobs()
            # initial pair, then jobs of groups 2, 4, 6 (those of 6 would be accepted at group 7)
            assert stitcher.counters.jobs_failed == 0 and stitcher.counters.jobs_accepted == 2 + 2 + 2
            radii[runner], erps[runner] = formation.radii, out.erp
        finally:
            stitcher.close()
    assert radii['process'] == radii['thread'] and set(radii['thread'].values()) != {30.0}
    assert np.array_equal(erps['process'], erps['thread'])


def test_unknown_job_runner_is_a_clear_error():
    with pytest.raises(ValueError, match="job_runner must be one of \\('thread', 'process'\\)"):
        ScheduledStitcher(ScriptedFormation(), job_runner='gpu')


def test_process_runner_starts_its_job_process_before_the_first_group(half_bank):
    from openpano_ros.core.formation.methods import make_formation
    stitcher = ScheduledStitcher(make_formation('ours', half_bank), job_runner='process')
    try:
        deadline = time.monotonic() + 10
        while stitcher._lanes['state'].process.pid is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert stitcher._lanes['state'].process.pid is not None and stitcher.counters.processed == 0
        assert stitcher._lanes['depth'].process.pid is None  # 'ours' has no depth jobs
    finally:
        stitcher.close()


def test_depth_jobs_get_a_job_process_of_their_own(half_bank):
    from openpano_ros.core.formation.methods import make_formation
    stitcher = ScheduledStitcher(make_formation('depth', half_bank), job_runner='process')
    lanes = stitcher._lanes
    try:
        deadline = time.monotonic() + 30
        while None in (lanes['state'].process.pid, lanes['depth'].process.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert None not in (lanes['state'].process.pid, lanes['depth'].process.pid)
        assert lanes['state'].process.pid != lanes['depth'].process.pid
        # what bench-nodes' memory sampler finds under each name
        sampled = graph_processes(os.getpid(), os.getpid())
        assert (sampled['job process'](), sampled['depth job process']()) == (
            lanes['state'].process.pid, lanes['depth'].process.pid)
    finally:
        stitcher.close()
