"""The state jobs' CPU budget (job_cpu_cores): refill and charge, CPU time read from /proc, and the
scheduler holding jobs back so their CPU stays within it, in worker threads and job processes."""
import os
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
import pytest

from openpano_ros.core.formation.protocol import jobs_of
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.job_budget import BURST_S, MAX_WAIT_S, JobBudget, process_cpu_s
from openpano_ros.core.pipeline.job_process import PortableJob
from openpano_ros.core.pipeline.scheduler import ScheduledStitcher

linux_only = pytest.mark.skipif(not os.path.isdir('/proc/self'), reason='needs /proc (Linux)')


def burn(cpu_s: float) -> float:
    """Spin until this thread has used `cpu_s` CPU seconds; returns what it used."""
    start = time.thread_time()
    while time.thread_time() - start < cpu_s:
        pass
    return time.thread_time() - start


@dataclass(frozen=True)
class Burns(PortableJob):
    cpu_s: float

    def __call__(self):
        return ('radius', burn(self.cpu_s))


class BurningFormation:
    """A radius job on every group that burns `cpu_s` of CPU (in a job process when `portable`)."""

    def __init__(self, cpu_s: float, portable: bool) -> None:
        self.cpu_s, self.portable, self.accepted = cpu_s, portable, 0

    def render(self, images):
        return np.zeros((2, 4), np.uint8)

    def warm_up_jobs(self):
        return {}

    def jobs(self, group, kinds):
        return jobs_of({'radius': self.radius_job}, group, kinds)

    def radius_job(self, group):
        if self.portable:
            return Burns(self.cpu_s)
        return lambda: ('radius', burn(self.cpu_s))

    def accept(self, result, group_index):
        self.accepted += 1


def test_the_budget_refills_at_its_rate_up_to_a_burst_and_any_job_may_overdraw_it():
    now = [0.0]
    budget = JobBudget(0.25, clock=lambda: now[0])
    assert budget.available()
    budget.charge(1.0)  # a whole estimate: 0.5 burst - 1.0 = -0.5
    now[0] = 1.9
    assert not budget.available()  # -0.5 + 0.475
    now[0] = 2.1
    assert budget.available()
    now[0] = 1000.0  # idle for long: no more than one burst saved up
    budget.charge(0.25 * BURST_S + 0.01)
    assert not budget.available()
    assert budget.spent_s == pytest.approx(1.0 + 0.25 * BURST_S + 0.01)


def test_one_long_job_holds_the_next_back_at_most_the_longest_wait():
    """A job that compiles kernels for four minutes of CPU: the jobs wait MAX_WAIT_S, not sixteen."""
    now = [0.0]
    budget = JobBudget(0.25, clock=lambda: now[0])
    budget.charge(240.0)
    now[0] = MAX_WAIT_S - 0.1
    assert not budget.available()
    now[0] = MAX_WAIT_S + 0.1
    assert budget.available()


def test_no_budget_never_holds_a_job_back():
    budget = JobBudget(0.0)
    budget.charge(1e6)
    assert budget.available()


@linux_only
def test_process_cpu_is_read_from_proc_and_a_gone_process_has_none():
    child = subprocess.Popen([sys.executable, '-c', 'import time\nt = time.process_time()\n'
                              'while time.process_time() - t < 0.4: pass\ntime.sleep(30)'])
    try:
        deadline = time.monotonic() + 60
        while (process_cpu_s(child.pid) or 0.0) < 0.4 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # sleeping now: its CPU time stays where it is
        used = process_cpu_s(child.pid)
        assert 0.4 <= used < 0.4 + 0.5  # interpreter start-up on top
    finally:
        child.kill()
        child.wait()
    assert process_cpu_s(child.pid) is None


def paced_run(stitcher: ScheduledStitcher, seconds: float, rate: float = 20.0) -> None:
    period, due, k = 1.0 / rate, time.monotonic(), 0
    end = due + seconds
    while time.monotonic() < end:
        stitcher.process(Group(stamp_ns=k, images=[np.zeros((2, 2), np.uint8)]))
        k += 1
        due += period
        time.sleep(max(0.0, due - time.monotonic()))


@pytest.mark.parametrize('runner', ['thread', pytest.param('process', marks=linux_only)])
def test_jobs_over_the_budget_wait_and_their_cpu_stays_within_it(runner):
    """Jobs of 0.1 s CPU due on every group: unlimited they would take most of a core; with 0.1 cores
    for 4 s they get at most 0.1 x (4 s + one burst) + one job, and the groups they waited on are counted."""
    cores, seconds, job_s = 0.1, 4.0, 0.1
    formation = BurningFormation(job_s, portable=runner == 'process')
    stitcher = ScheduledStitcher(formation, radius_every=1, job_runner=runner, inline_first_estimate=False,
                                 job_cpu_cores=cores)
    try:
        started = time.monotonic()
        paced_run(stitcher, seconds)
        elapsed = time.monotonic() - started
        stitcher.wait_for_jobs(timeout=30)
    finally:
        stitcher.close()
    spent, jobs = stitcher.budget.spent_s, stitcher.counters.jobs_submitted
    assert spent <= cores * (elapsed + BURST_S) + 2 * job_s  # a job charged late, at its end
    assert jobs >= 3 and spent >= 0.8 * (jobs - 1) * job_s  # each but the first charged about what it burnt
    assert stitcher.counters.jobs_deferred > 0


@linux_only
def test_a_warm_up_is_not_charged():
    """The job processes' start (imports, geometry, compiled kernels) is not the estimates' cost: the
    first job of a type in a process is not charged (here the warm-up), the next ones are."""
    formation = BurningFormation(0.05, portable=True)
    formation.warm_up_jobs = lambda: {'radius': Burns(0.5)}
    stitcher = ScheduledStitcher(formation, radius_every=1, job_runner='process', job_cpu_cores=0.2)
    try:
        stitcher.process(Group(stamp_ns=0, images=[np.zeros((2, 2), np.uint8)]))  # the first, inline: uncharged
        stitcher.process(Group(stamp_ns=1, images=[np.zeros((2, 2), np.uint8)]))  # queued behind the warm-up
        stitcher.wait_for_jobs(timeout=60)
    finally:
        stitcher.close()
    assert stitcher.counters.jobs_submitted == 1
    assert 0.04 <= stitcher.budget.spent_s < 0.3  # the one 0.05 s job (and receiving it), not the 0.5 s warm-up
