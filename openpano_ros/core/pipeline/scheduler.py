"""Scheduled stitcher (paper Sec. IV-E): bounded input queue, per-group rendering, background state jobs.

Events are separate: a group is taken from the queue and gets the next processed-group index;
every `radius_every` groups a state job is submitted to the worker thread if none is running;
every `exposure_every` groups an exposure job likewise, and on every group a depth job and a transport
job where the formation has one due (method `depth`), while the jobs are within their CPU budget
(`job_cpu_cores`, core.pipeline.job_budget; else they are due again on a later group); a finished job's candidates carry
their source-group index and are offered to the formation on a later group (acceptance happens
here, on the render side); then the group is rendered from its own images with the latest
accepted state. The first group is initialized synchronously (`inline_first_estimate`, the
paper's order, for replay and evaluation, which call `warm_up` before their clock starts), or, in
a live node, its jobs go to the worker and it renders with the default state, so the groups that
arrive during the first estimate are rendered, not dropped.

Jobs run in two lanes, each a worker thread: exposure, radius and transport jobs in one, depth jobs (seconds
live) in the other, so that a depth estimate does not hold the short jobs back. With
`job_runner='process'` each worker thread hands portable jobs to a nice'd job process of its own
(core.pipeline.job_process) and waits for their results, so estimation cannot slow rendering down
through the GIL or shared thread pools; the processes are paused while a group renders, so jobs
take the time between renders. At a nice level (`job_priority` other than 'idle') they are paused only
while the stitcher keeps up: when a group already waits at the start of a render there is no time
between renders, and the jobs take their nice level's share of the busy CPU instead of none. The
schedule and the acceptance are the same (a job still running at its next turn is not resubmitted).
"""
from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from openpano_ros.core.formation.protocol import JOB_KINDS, Job, RoutedFormation
from openpano_ros.core.formation.runtime.layer_builds import wait_for_builds
from openpano_ros.core.formation.runtime.render_threads import start_worker_thread
from openpano_ros.core.navigation.rig_poses import PoseTrack
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.job_budget import JobBudget, process_cpu_s
from openpano_ros.core.pipeline.job_process import JobProcess, PortableJob

JOB_RUNNERS = ('thread', 'process')  # where state jobs compute: the worker threads, or job processes they wait on
# how the state jobs share the CPU: 'idle' (nice 19 and, on Linux, SCHED_IDLE: only CPU time nothing else
# wants) or a nice level at normal scheduling (a share of a CPU that other processes keep busy)
JOB_PRIORITIES = ('idle', *map(str, range(20)))
# a depth estimate takes seconds live: its own lane keeps the short exposure, radius and transport jobs coming
LANE_OF_KIND = {'exposure': 'state', 'radius': 'state', 'depth': 'depth', 'transport': 'state'}


@dataclass
class Output:
    group: Group
    erp: np.ndarray
    completed: float  # time.monotonic() when the ERP was ready
    started: float = float('nan')  # when the group was taken from the queue

    @property
    def latency_s(self) -> float:
        """Group available -> ERP complete (queue wait included)."""
        return self.completed - self.group.arrival

    @property
    def processing_s(self) -> float:
        """Taken from the queue -> ERP complete (acceptance and rendering)."""
        return self.completed - self.started


@dataclass
class Counters:
    input: int = 0
    processed: int = 0
    published: int = 0
    dropped: int = 0
    late: int = 0
    jobs_submitted: int = 0
    jobs_failed: int = 0
    jobs_deferred: int = 0  # groups whose due jobs waited for the CPU budget (job_cpu_cores)
    accepted_by_kind: dict[str, int] = field(default_factory=lambda: dict.fromkeys(JOB_KINDS, 0))

    @property
    def jobs_accepted(self) -> int:
        return sum(self.accepted_by_kind.values())

    @property
    def drop_rate(self) -> float:
        """(N_input - N_published) / N_input, counting groups still queued as not published."""
        return (self.input - self.published) / self.input if self.input else 0.0


class GroupQueue:
    """Bounded FIFO that drops the oldest group when full; thread-safe."""

    def __init__(self, maxsize: int = 2) -> None:
        if maxsize < 1:
            raise ValueError(f'queue size must be >= 1, got {maxsize}')
        self._items: deque[Group] = deque()
        self._maxsize = maxsize
        self._cond = threading.Condition()
        self._closed = False

    def put(self, group: Group) -> Group | None:
        """Enqueue; returns the dropped oldest group, if any."""
        with self._cond:
            dropped = self._items.popleft() if len(self._items) >= self._maxsize else None
            self._items.append(group)
            self._cond.notify()
            return dropped

    def get(self, timeout: float | None = None) -> Group | None:
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._closed, timeout):
                return None
            return self._items.popleft() if self._items else None

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


def job_niceness(priority: str) -> tuple[int, bool]:
    """(nice increment, SCHED_IDLE) of a job priority (JOB_PRIORITIES); ValueError names the choices."""
    if priority not in JOB_PRIORITIES:
        raise ValueError(f"job_priority must be 'idle' or a nice level 0..19, got {priority!r}")
    return (19, True) if priority == 'idle' else (int(priority), False)


class Lane:
    """One worker thread for some job kinds and, with the process runner, the job process it hands
    portable jobs to; one job at a time."""

    def __init__(self, name: str, priority: str, in_process: bool,
                 on_restart: Callable[[str], None] | None = None, budget: JobBudget | None = None) -> None:
        nice, idle = job_niceness(priority)
        # jobs take idle CPU time from rendering instead of stalling it
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f'openpano-{name}',
                                          initializer=start_worker_thread, initargs=(nice,))
        self.process = JobProcess(nice, on_restart, name, idle) if in_process else None
        self.idle = idle
        self.budget = budget or JobBudget(0.0)
        self._ran: set[tuple[int | None, type]] = set()  # (job process or None, job type) run so far

    def submit(self, job: Job) -> Future:
        return self._worker.submit(self._run, job)

    def _run(self, job: Job) -> Any:
        """Worker thread: run the job here, or in the job process when it is portable; charge the
        budget the CPU time it took (the job process's, or this thread's), except for the first job
        of its type in a process: that one imports and compiles (a warm-up, or the first estimate)."""
        if self.process is not None and isinstance(job, PortableJob) and job.portable:
            pid, started = self.process.pid, time.monotonic()
            before = process_cpu_s(pid) if pid is not None else 0.0  # a child started for this job: all of it
            try:
                return self.process.run(job)
            finally:
                now_pid = self.process.pid
                after = process_cpu_s(now_pid) if now_pid is not None and pid in (now_pid, None) else None
                # without /proc (or after a restart) the job's wall time stands in for its CPU time
                self._charge(self.process.pid, job, after - before if after is not None and before is not None
                             else time.monotonic() - started)
        started = time.thread_time()
        try:
            return job()
        finally:
            self._charge(None, job, time.thread_time() - started)

    def _charge(self, pid: int | None, job: Job, cpu_s: float) -> None:
        first = (pid, type(job)) not in self._ran
        self._ran.add((pid, type(job)))
        if not first:
            self.budget.charge(cpu_s)

    @property
    def restarts(self) -> int:
        return self.process.restarts if self.process is not None else 0

    def pause(self, behind: bool = False) -> bool:
        """Stop the job process for a render, unless the stitcher is `behind` (a group waits) and the
        jobs run at a nice level, which then shares the busy CPU. Whether it was paused."""
        if self.process is None or (behind and not self.idle):
            return False
        self.process.pause()
        return True

    def resume(self) -> None:
        if self.process is not None:
            self.process.resume()

    def close(self) -> None:
        if self.process is not None:
            self.process.close()
        self._worker.shutdown(wait=True, cancel_futures=True)


class ScheduledStitcher:
    """Feed groups with `submit` (from any thread); call `process_next` from one render thread. Built
    directly (scripts, tests) the jobs run at normal priority; the node and replay pass the settings'."""

    def __init__(self, formation: RoutedFormation, radius_every: int = 5, exposure_every: int = 10,
                 queue_size: int = 2, late_after_s: float = 0.1, job_priority: str = '0',
                 job_runner: str = 'thread', inline_first_estimate: bool = True,
                 on_job_restart: Callable[[str], None] | None = None, job_cpu_cores: float = 0.0) -> None:
        if job_runner not in JOB_RUNNERS:
            raise ValueError(f'job_runner must be one of {JOB_RUNNERS}, got {job_runner!r}')
        self.formation = formation
        self.radius_every, self.exposure_every = radius_every, exposure_every
        self.job_runner = job_runner
        self.late_after_s = late_after_s
        self.inline_first_estimate = inline_first_estimate
        self.queue = GroupQueue(queue_size)
        self.counters = Counters()
        self.last_submit = -float('inf')  # time.monotonic() of the last submitted group
        self._lock = threading.Lock()
        self.budget = JobBudget(job_cpu_cores)  # shared by the lanes
        self._lanes = {name: Lane(name, job_priority, job_runner == 'process', on_job_restart, self.budget)
                       for name in dict.fromkeys(LANE_OF_KIND.values())}
        if job_runner == 'process':  # start the job processes now, not when the first job waits for them
            for kind, warm_up in formation.warm_up_jobs().items():  # a failure recurs, counted, in a job
                self._lanes[LANE_OF_KIND[kind]].submit(warm_up)
        self._pending: dict[str, Future] = {}
        self.poses = PoseTrack()  # the rig's poses a live source adds; a group without one takes its stamp's
        self.last_job_error = ''
        self._next_index = 0

    def submit(self, group: Group) -> None:
        """Enqueue a group (the callback side: never blocks, drops the oldest when full)."""
        with self._lock:
            self.counters.input += 1
            self.last_submit = time.monotonic()
        if self.queue.put(group) is not None:
            with self._lock:
                self.counters.dropped += 1

    def process_next(self, timeout: float | None = None) -> Output | None:
        group = self.queue.get(timeout)
        if group is None:
            return None
        return self.process(group)

    def process(self, group: Group) -> Output:
        """Take one group through acceptance, job submission and rendering."""
        started = time.monotonic()
        group.index = self._next_index
        self._next_index += 1
        if group.pose is None and group.stamp_ns is not None:
            group.pose = self.poses.at(group.stamp_ns)
        if group.index == 0 and self.inline_first_estimate:
            self._initialize(group)
        else:
            self._collect_finished(group.index)
            self._submit_due(group)
        behind = len(self.queue) > 0
        paused = [lane for lane in self._lanes.values() if lane.pause(behind)]  # their jobs go on between renders
        try:
            erp = self.formation.render(group.images)
        finally:
            for lane in paused:
                lane.resume()
        output = Output(group, erp, time.monotonic(), started)
        with self._lock:
            self.counters.processed += 1
            self.counters.published += 1
            self.counters.late += output.latency_s > self.late_after_s
        return output

    def _initialize(self, group: Group) -> None:
        """Run the first group's jobs and accept their results before rendering it. They run in their
        lanes (the job processes with the process runner, which so pay their first job's imports and
        kernel compilations here, before any clock starts) and are waited for; they are accepted in
        the order asked, as inline."""
        for kind, job in self.formation.jobs(group, ('exposure', 'radius', 'depth')).items():
            self._pending[kind] = self._lanes[LANE_OF_KIND[kind]].submit(job)
        self.wait_for_jobs()
        self._collect_finished(group.index)

    def _submit_due(self, group: Group) -> None:
        """Submit the jobs due on `group` of the kinds none is still running of: radius and exposure
        every `radius_every` and `exposure_every` groups, depth and transport whenever the formation
        has one due; none while the jobs are over their CPU budget."""
        due = {'radius': group.index % self.radius_every == 0, 'exposure': group.index % self.exposure_every == 0,
               'depth': True, 'transport': True}
        kinds = [kind for kind, is_due in due.items() if is_due and kind not in self._pending]
        if kinds and not self.budget.available():  # over the CPU budget: due again on a later group
            self.counters.jobs_deferred += 1
            return
        for kind, job in self.formation.jobs(group, kinds).items():
            self._pending[kind] = self._lanes[LANE_OF_KIND[kind]].submit(job)
            self.counters.jobs_submitted += 1

    def _collect_finished(self, index: int) -> None:
        """Offer finished jobs' candidates (tagged with their source group) to the formation."""
        for kind, future in list(self._pending.items()):
            if not future.done():
                continue
            del self._pending[kind]
            try:
                result = future.result()
            except Exception as exc:  # a failed estimate keeps the cached state
                self.counters.jobs_failed += 1
                self.last_job_error = f'{kind} job: {type(exc).__name__}: {exc}'
                continue
            self.formation.accept(result, index)
            self.counters.accepted_by_kind[kind] += 1

    @property
    def job_restarts(self) -> int:
        """How often a job process was restarted after it died."""
        return sum(lane.restarts for lane in self._lanes.values())

    def warm_up(self, group: Group) -> None:
        """Take `group` as the first group before any clock starts, then zero the counters: the next
        group is the second of the schedule and nothing of the warm-up shows in the statistics.
        Nothing of the start-up is left for the clock: the render kernels are compiled, the job
        processes have run a job of each kind (core.pipeline.job_process), the results are accepted
        (also where the first estimate is not inline) and the layers built from them installed (a
        build in flight, then one of all accepted meanwhile: two renders of the group install them)."""
        self.process(Group(group.stamp_ns, group.images))
        self.wait_for_jobs()
        self._collect_finished(0)
        for _ in range(2):
            wait_for_builds()
            self.formation.render(group.images)
        with self._lock:
            self.counters = Counters()

    def wait_for_jobs(self, timeout: float | None = None) -> None:
        """Block until running jobs finish (their results are accepted at the next group).

        For offline evaluation, where the acceptance group must not depend on timing.
        """
        for future in list(self._pending.values()):
            try:
                future.result(timeout)
            except Exception:  # collected and counted at the next group
                pass

    def close(self) -> None:
        """Stop accepting work, stop the job processes and join the worker threads."""
        self.queue.close()
        for lane in self._lanes.values():
            lane.close()
