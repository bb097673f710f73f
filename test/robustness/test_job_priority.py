"""job_priority against a stitcher that falls behind: at 'idle' the job processes stop for every render;
at a nice level they stop only while the stitcher keeps up, so a CPU that other processes keep busy
still gives the state jobs their nice level's share (issue 33, case 18)."""
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from openpano_ros.core.pipeline.cpu_usage import child_pids
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.job_process import LANE_ARGUMENT, PortableJob
from openpano_ros.core.pipeline.scheduler import ScheduledStitcher

pytestmark = pytest.mark.skipif(not Path('/proc/self/stat').exists(), reason='reads process states from /proc')


@dataclass(frozen=True)
class Ready(PortableJob):
    """Run in a job process: leaves `marker` (its process is started and its parent holds it)."""

    marker: str

    def __call__(self) -> None:
        Path(self.marker).touch()


def stopped_or_stopping(pid: int) -> bool:
    """Whether a process is stopped or stopping: a SIGSTOP is pending, or one of its threads is stopped
    ('T' in /proc/<pid>/task/<tid>/stat: the thread that takes the signal stops at once, the others when
    they next run, which a SCHED_IDLE process on a busy CPU may not for a while). In this order, so a
    signal taken between the two reads is seen. No wait, no timing."""
    status = dict(line.split(':\t', 1) for line in Path(f'/proc/{pid}/status').read_text().splitlines()
                  if ':\t' in line)
    if any(int(status[key], 16) >> (signal.SIGSTOP - 1) & 1 for key in ('SigPnd', 'ShdPnd')):
        return True
    for task in Path(f'/proc/{pid}/task').iterdir():
        try:
            stat = (task / 'stat').read_text()
        except FileNotFoundError:  # a thread that ended meanwhile
            continue
        if stat[stat.rindex(')') + 2] == 'T':
            return True
    return False


class StateProbe:
    """A formation without jobs whose render records whether every job process is stopped."""

    stage_times = None
    last_render = None
    events = ()

    def __init__(self, folder: Path) -> None:
        self.stopped: list[list[bool]] = []  # per render, per job process
        self.markers = {kind: folder / kind for kind in ('radius', 'depth')}  # one per lane

    def warm_up_jobs(self) -> dict:
        return {kind: Ready(str(marker)) for kind, marker in self.markers.items()}

    def jobs(self, group, kinds) -> dict:
        return {}

    def accept(self, result, group_index) -> None:
        raise AssertionError('no job was submitted')

    def render(self, images) -> np.ndarray:
        self.stopped.append([stopped_or_stopping(pid) for pid in child_pids(os.getpid(), LANE_ARGUMENT)])
        return np.zeros((2, 4, 3), np.uint8)

    def state(self) -> dict:
        return {}

    def counters(self) -> dict:
        return {}


@pytest.mark.parametrize('priority, stopped_when_behind', [('idle', True), ('10', False)])
def test_job_processes_stop_for_renders_unless_a_nice_level_and_a_group_waits(priority, stopped_when_behind,
                                                                              tmp_path):
    probe = StateProbe(tmp_path)
    stitcher = ScheduledStitcher(probe, job_runner='process', job_priority=priority, inline_first_estimate=False,
                                 queue_size=4)
    try:
        deadline = time.monotonic() + 120
        while not all(marker.exists() for marker in probe.markers.values()):  # both job processes ran a job
            assert time.monotonic() < deadline, 'the job processes did not start'
            time.sleep(0.05)
        images = [np.zeros((2, 2, 3), np.uint8)]
        for _ in range(3):
            stitcher.submit(Group(0, images))
        for _ in range(3):  # two renders with a group waiting, then one with the queue empty
            stitcher.process_next(timeout=5)
    finally:
        stitcher.close()
    behind, keeping_up = probe.stopped[:2], probe.stopped[2]
    assert keeping_up == [True, True]
    assert behind == [[stopped_when_behind] * 2] * 2
