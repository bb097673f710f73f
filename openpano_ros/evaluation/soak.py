"""Long-run drift of a node graph (issue 18, soak) and its CPU use: resident memory and CPU time of
processes, sampled by pid from /proc (Linux), and drops and latency per time slice of a measured window
(`openpano bench-nodes`).

A drift shows as RSS that keeps growing after the warm-up (a leak, not the allocator's retention:
process_tuning keeps up to 512 MB of freed heap mapped, which levels off) or as slices whose drop
rate or median latency rise over the run. The CPU cores of a process over the window are its CPU
time (user + system, all threads, not its children) over the window's wall time.
"""
from __future__ import annotations

import os
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from openpano_ros.core.pipeline.cpu_usage import PROC, child_pids
from openpano_ros.core.pipeline.job_budget import process_cpu_s, stat_cpu_s
from openpano_ros.core.pipeline.job_process import LANE_ARGUMENT
from openpano_ros.core.pipeline.statistics import OutputStatistics

# the done-when for a 30-minute soak
MAX_RSS_GROWTH_PERCENT = 5.0
MAX_SLICE_DROP_PERCENT = 0.1
MAX_SLICE_MEDIAN_LATENCY_MS = 50.0
PROBE = 'probe'  # bench-nodes' own process: reported, not judged (it keeps every stamp it receives)


def rss_mb(pid: int, proc: Path = PROC) -> float | None:
    """Resident set size of process `pid` in MiB (VmRSS of /proc/<pid>/status); None when it is gone,
    unreadable or a kernel thread (no VmRSS)."""
    try:
        text = (proc / str(pid) / 'status').read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0  # kB
    return None


def child_pid(parent: int, marker: str, proc: Path = PROC) -> int | None:
    """A child of `parent` whose command line contains `marker`, or None."""
    return next(iter(child_pids(parent, marker, proc)), None)


class ProcessSampler:
    """Named processes sampled every `period_s` on a daemon thread, from `start` to `stop` (both take a
    sample). `processes` maps a name to a callable giving its pid now (None: not running), so a
    restarted job process is followed; subclasses `record` what they sample of one process."""

    def __init__(self, processes: Mapping[str, Callable[[], int | None]], period_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if period_s <= 0:
            raise ValueError(f'sampling period must be > 0 s, got {period_s}')
        self.processes = dict(processes)
        self.period_s = period_s
        self.clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def record(self, name: str, pid: int) -> None:
        raise NotImplementedError

    def sample(self) -> None:
        for name, pid_of in self.processes.items():
            pid = pid_of()
            if pid is not None:
                self.record(name, pid)

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sample()

    def start(self) -> None:
        self.sample()
        self._thread = threading.Thread(target=self._loop, name=f'openpano-{type(self).__name__}', daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.sample()


class RssSampler(ProcessSampler):
    """RSS of named processes (ProcessSampler); `samples[name]` is [(clock s, MiB)]."""

    def __init__(self, processes: Mapping[str, Callable[[], int | None]], period_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(processes, period_s, clock)
        self.samples: dict[str, list[tuple[float, float]]] = {name: [] for name in self.processes}

    def record(self, name: str, pid: int) -> None:
        value = rss_mb(pid)
        if value is not None:
            self.samples[name].append((self.clock(), value))


@dataclass(frozen=True)
class CpuShare:
    """A named process's CPU over a window: `cpu_s` over `wall_s` = `cores`. `pids` are the processes
    seen under the name (more than one: restarted); `complete` is False when one of them ended in the
    window, whose CPU after its last sample (up to one sampling period) is then missing."""

    cores: float
    cpu_s: float
    wall_s: float
    pids: tuple[int, ...]
    complete: bool


class CpuSampler(ProcessSampler):
    """CPU time of named processes (ProcessSampler) over the window from `start` to `stop`. A process
    first seen after the first sample started in the window and counts from its start; one that
    ended counts up to its last sample."""

    def __init__(self, processes: Mapping[str, Callable[[], int | None]], period_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(processes, period_s, clock)
        self._readings: dict[str, dict[int, list[float]]] = {name: {} for name in self.processes}  # pid: [from, last]
        self._span: tuple[float, float] | None = None  # the clock at the first and the last sample
        self._seen: dict[str, set[int]] = {}  # the pids the last sample found
        self._first = True

    def sample(self) -> None:
        now = self.clock()
        self._first = self._span is None
        self._span = (now if self._span is None else self._span[0], now)
        self._seen = {name: set() for name in self.processes}
        super().sample()

    def record(self, name: str, pid: int) -> None:
        cpu = process_cpu_s(pid)
        if cpu is not None:
            self._readings[name].setdefault(pid, [cpu if self._first else 0.0, cpu])[1] = cpu
            self._seen[name].add(pid)

    def shares(self) -> dict[str, CpuShare | None]:
        """Per name its CpuShare over the window (None: never seen); call after `stop`."""
        wall = self._span[1] - self._span[0] if self._span is not None else 0.0
        out: dict[str, CpuShare | None] = {}
        for name, readings in self._readings.items():
            if not readings:
                out[name] = None
                continue
            cpu = sum(last - first for first, last in readings.values())
            out[name] = CpuShare(cpu / wall if wall > 0 else float('nan'), cpu, wall, tuple(readings),
                                 set(readings) <= self._seen[name])
        return out


def thread_role(name: str, tid: int, pid: int) -> str:
    """What bench-nodes reports a thread as: `main` for the process's first thread, else its kernel
    name less a trailing number (a pool's `openpano-depth_0`, Fast DDS's `dds.shm.7413`)."""
    return 'main' if tid == pid else re.sub(r'[._-]*\d*$', '', name) or name


def thread_cpu_s(pid: int, proc: Path = PROC) -> dict[int, tuple[str, float]]:
    """Per thread of process `pid` its kernel name and user + system CPU seconds ({} when gone)."""
    out = {}
    try:
        tids = [int(t) for t in os.listdir(proc / str(pid) / 'task')]
    except OSError:
        return out
    for tid in tids:
        task = proc / str(pid) / 'task' / str(tid)
        try:
            out[tid] = ((task / 'comm').read_text().strip(), stat_cpu_s((task / 'stat').read_text()))
        except (OSError, ValueError):
            continue  # ended between the listing and the read
    return out


class ThreadCpuSampler(ProcessSampler):
    """CPU time of one process's threads over the window (ProcessSampler, one name), by role
    (`thread_role`): a thread first seen after the first sample started in the window and counts
    from its start; one that ended counts up to its last sample."""

    def __init__(self, pid_of: Callable[[], int | None], period_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__({'threads': pid_of}, period_s, clock)
        self._readings: dict[int, list] = {}  # tid: [role, CPU s at its first sample, at its last]
        self._span: tuple[float, float] | None = None

    def record(self, name: str, pid: int) -> None:
        now, first = self.clock(), self._span is None
        self._span = (now if self._span is None else self._span[0], now)
        for tid, (thread, cpu) in thread_cpu_s(pid).items():
            self._readings.setdefault(tid, [thread_role(thread, tid, pid), cpu if first else 0.0, cpu])[2] = cpu

    @property
    def wall_s(self) -> float:
        """Seconds from the first sample to the last."""
        return self._span[1] - self._span[0] if self._span is not None else 0.0

    def cores(self) -> dict[str, float]:
        """Per role its CPU cores over the window, busiest first ({} before two samples)."""
        wall = self.wall_s
        if wall <= 0:
            return {}
        totals: dict[str, float] = {}
        for role, first, last in self._readings.values():
            totals[role] = totals.get(role, 0.0) + (last - first) / wall
        return dict(sorted(totals.items(), key=lambda item: -item[1]))


def format_threads(cores: Mapping[str, float], least: float = 0.005) -> str:
    """One line: the stitcher's threads by role and their cores (those under `least` left out)."""
    shown = [f'{role} {value:.2f}' for role, value in cores.items() if value >= least]
    return 'stitcher threads, cores over the window: ' + (', '.join(shown) if shown else 'n/a')


def format_cpu(shares: Mapping[str, Mapping | None], period_s: float) -> str:
    """One line: each process's CPU cores over the window (`CpuSampler.shares` as dicts; n/a: not
    running), and what a restart left out."""
    parts = []
    for name, share in shares.items():
        if share is None:
            parts.append(f'{name} n/a')
            continue
        pids = share['pids']
        notes = [f'restarted in the window, pids {", ".join(map(str, pids))}'] if len(pids) > 1 else []
        if not share['complete']:
            notes.append(f'counted while running: an ended process\'s last <= {period_s:g} s of CPU missing')
        parts.append(f'{name} {format_cores(share["cores"])}' + (f' ({"; ".join(notes)})' if notes else ''))
    return 'CPU cores over the window (user + system time from /proc): ' + ', '.join(parts)


# bench-nodes' table: the stitcher, its job processes together and the --load processes together
CPU_COLUMNS: tuple[Callable[[str], bool], ...] = (lambda name: name == 'stitcher',
                                                  lambda name: name.endswith('job process'),
                                                  lambda name: name.startswith('load '))


def cpu_cores(shares: Mapping[str, Mapping | None], column: Callable[[str], bool]) -> float | None:
    """The CPU cores of the processes whose name is in `column` together; None when none of them ran."""
    found = [share['cores'] for name, share in shares.items() if share is not None and column(name)]
    return sum(found) if found else None


def format_cores(cores: float | None) -> str:
    return 'n/a' if cores is None else f'{cores:.2f}'


def graph_processes(stitcher: int, camera: int,
                    camera_name: str = 'camera_group') -> dict[str, Callable[[], int | None]]:
    """What bench-nodes samples: the camera input and stitcher processes, the stitcher's job processes
    of each lane (found anew at each sample: one is restarted after a crash) and this process (the
    probe)."""
    def job_process(lane: str) -> Callable[[], int | None]:
        return lambda: child_pid(stitcher, LANE_ARGUMENT + lane)
    return {camera_name: lambda: camera, 'stitcher': lambda: stitcher, 'job process': job_process('state'),
            'depth job process': job_process('depth'), PROBE: os.getpid}


def sampling_period_s(seconds: float) -> float:
    """RSS sampling period for a window of `seconds`: 5 s, or shorter for at least 20 samples."""
    return min(5.0, max(0.1, seconds / 20.0))


@dataclass(frozen=True)
class RssTrend:
    """RSS over a window: first and last sample, their difference in percent of the first, and the
    least-squares growth per minute over all samples."""

    start_mb: float
    end_mb: float
    growth_percent: float
    growth_mb_per_min: float
    samples: int
    span_s: float


def rss_trend(samples: Sequence[tuple[float, float]]) -> RssTrend | None:
    """The trend of [(time s, MiB)] samples (in time order); None with fewer than two."""
    if len(samples) < 2:
        return None
    t, mb = np.array(samples, float).T
    span = float(t[-1] - t[0])
    slope = float(np.polyfit(t - t[0], mb, 1)[0]) if span > 0 else 0.0
    percent = 100.0 * (mb[-1] - mb[0]) / mb[0] if mb[0] > 0 else float('nan')
    return RssTrend(float(mb[0]), float(mb[-1]), float(percent), 60.0 * slope, len(samples), span)


@dataclass(frozen=True)
class SliceSummary:
    """Groups received in [start_s, end_s) of the window (seconds from its start) and their ERPs."""

    start_s: float
    end_s: float
    groups: int
    dropped: int  # of those groups, without an ERP
    drop_percent: float
    latency_median_ms: float
    latency_p95_ms: float
    depth_updates: int | None = None  # overlaps' depth maps accepted in the slice; None where not reported


def count_between(samples: Sequence[tuple[float, int]], start: float, end: float) -> int | None:
    """How much a reported counter ((receive clock s, value), in order) grew over [start, end): its
    last value before `end` less its last before `start`; None without a report before `start`."""
    before = [value for t, value in samples if t < start]
    upto = [value for t, value in samples if t < end]
    return upto[-1] - before[-1] if before else None


def slice_summaries(groups: Sequence[tuple[float, int]], erps: Sequence[tuple[float, int, int]],
                    t0: float, t1: float, slice_s: float,
                    depth_updates: Sequence[tuple[float, int]] = ()) -> list[SliceSummary]:
    """Per slice of `slice_s` seconds of the window [t0, t1) (the last one may be shorter, or up to 1 %
    longer, so that the clock's jitter on the window length adds no sliver of a slice): the groups
    received then (`groups`: (receive clock s, stamp ns)), how many of them got an ERP (`erps`:
    (receive clock s, stamp ns, receive wall ns), received at any time) and the latency of those,
    ERP receive wall time minus group stamp, as bench-nodes measures the whole window; with
    `depth_updates` (the stitcher's reported depth updates, summed over its overlaps), those of each slice."""
    if slice_s <= 0:
        raise ValueError(f'slice length must be > 0 s, got {slice_s}')
    received: dict[int, int] = {}
    for _, stamp, wall in erps:
        received.setdefault(stamp, wall)
    count = max(1, int(np.ceil((t1 - t0) / slice_s - 0.01)))  # a remainder under 1 % of a slice joins the last
    edges = [t0 + k * slice_s for k in range(count)] + [t1]
    slices = []
    for start, end in zip(edges[:-1], edges[1:]):
        stamps = [s for t, s in groups if start <= t < end]
        latency = [(received[s] - s) * 1e-9 for s in stamps if s in received]
        window = OutputStatistics(len(stamps), len(latency), latency)
        slices.append(SliceSummary(float(start - t0), float(end - t0), len(stamps), window.dropped,
                                   window.drop_percent, *window.latency_ms(),
                                   count_between(depth_updates, start, end) if depth_updates else None))
    return slices


def soak_problems(trends: Mapping[str, RssTrend | None], slices: Sequence[SliceSummary],
                  max_growth_percent: float = MAX_RSS_GROWTH_PERCENT,
                  max_drop_percent: float = MAX_SLICE_DROP_PERCENT,
                  max_median_ms: float = MAX_SLICE_MEDIAN_LATENCY_MS) -> list[str]:
    """What breaks the soak's done-when: a process (the probe aside) whose RSS grew more than
    `max_growth_percent` over the window, a slice above `max_drop_percent` drops or `max_median_ms`
    median latency, or without a depth update where they are reported."""
    problems = [f'{name} RSS +{trend.growth_percent:.1f} % (> {max_growth_percent:g} %)'
                for name, trend in trends.items()
                if name != PROBE and trend is not None and trend.growth_percent > max_growth_percent]
    for s in slices:
        where = f'slice {s.start_s:.0f}-{s.end_s:.0f} s'
        if s.groups and s.drop_percent > max_drop_percent:
            problems.append(f'{where}: drop {s.drop_percent:.2f} % (> {max_drop_percent:g} %)')
        if s.latency_median_ms > max_median_ms:
            problems.append(f'{where}: median latency {s.latency_median_ms:.1f} ms (> {max_median_ms:g} ms)')
        if s.depth_updates == 0:
            problems.append(f'{where}: no depth update')
    return problems


def format_rss(trends: Mapping[str, RssTrend | None]) -> str:
    """One line: each process's RSS at the start and end of the window and its growth."""
    parts = [f'{name} n/a' if trend is None else
             f'{name} {trend.start_mb:.1f} -> {trend.end_mb:.1f} ({trend.growth_mb_per_min:+.2f} MB/min, '
             f'{trend.growth_percent:+.1f} %)' for name, trend in trends.items()]
    return 'RSS MiB over the window: ' + '; '.join(parts)


def format_slice(s: SliceSummary) -> str:
    return (f'slice {s.start_s:5.0f}-{s.end_s:5.0f} s: drop {s.drop_percent:.2f} % ({s.dropped}/{s.groups}), '
            f'latency median {s.latency_median_ms:.1f} ms, P95 {s.latency_p95_ms:.1f} ms'
            + ('' if s.depth_updates is None else f', depth updates {s.depth_updates}'))


def window_drift(rss_samples: Mapping[str, Sequence[tuple[float, float]]], groups: Sequence[tuple[float, int]],
                 erps: Sequence[tuple[float, int, int]], t0: float, t1: float, slice_s: float,
                 depth_updates: Sequence[tuple[float, int]] = ()) -> dict:
    """The drift of one measured window as JSON-ready dicts: 'rss' per process (RssTrend fields, None
    without two samples), 'slices' (SliceSummary fields) and 'rss_samples' per process ([seconds from
    the window's start, MiB])."""
    trends = {name: rss_trend(samples) for name, samples in rss_samples.items()}
    return {'rss': {name: asdict(trend) if trend is not None else None for name, trend in trends.items()},
            'slices': [asdict(s) for s in slice_summaries(groups, erps, t0, t1, slice_s, depth_updates)],
            'rss_samples': {name: [(round(t - t0, 3), round(mb, 2)) for t, mb in samples]
                            for name, samples in rss_samples.items()}}


def drift_lines(drift: Mapping) -> list[str]:
    """What bench-nodes prints for a window's drift (`window_drift`): the RSS line, one line per slice
    when there are several, and the soak check against the done-when thresholds."""
    trends = {name: RssTrend(**d) if d is not None else None for name, d in drift['rss'].items()}
    slices = [SliceSummary(**d) for d in drift['slices']]
    lines = [format_rss(trends)] if trends else []
    if len(slices) > 1:
        lines += [format_slice(s) for s in slices]
    problems = soak_problems(trends, slices)
    lines.append(f'soak check (RSS growth <= {MAX_RSS_GROWTH_PERCENT:g} % per node process, per slice drop <= '
                 f'{MAX_SLICE_DROP_PERCENT:g} % and median latency <= {MAX_SLICE_MEDIAN_LATENCY_MS:g} ms, depth '
                 'updates in every slice where reported): '
                 + ('; '.join(problems) if problems else 'OK'))
    return lines
