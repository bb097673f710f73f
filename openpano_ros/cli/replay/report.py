"""Replay reporting: progress line, error report, statistics JSON and the printed summary."""
from __future__ import annotations

import math
import resource
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from openpano_ros.core.pipeline.statistics import OutputStatistics, median_p95, rate_hz
from openpano_ros.ros.bag_io import ReadCounters

if TYPE_CHECKING:
    from openpano_ros.cli.replay.feed import ReplayRun

MAX_ERRORS_SHOWN = 5  # per topic; the rest are counted


class Progress:
    r"""One stderr line, redrawn with \\r: groups done / total, rate, ETA. `on_update(done, total)`, where
    given, hears of the progress even when the line is not drawn (at most twice a second, and at the
    end): a folder run's single display (fleet) is fed by it."""

    def __init__(self, label: str, total: int, enabled: bool, stream=None, on_update=None) -> None:
        self.label, self.total, self.enabled = label, total, enabled
        self.stream = stream or sys.stderr
        self.start = time.monotonic()
        self._last_draw = 0.0
        self._shown = False
        self.lock = threading.Lock()
        self.on_update, self._last_told = on_update, 0.0

    def _tell(self, done: int, force: bool) -> None:
        now = time.monotonic()
        if force or now - self._last_told >= 0.5:
            self._last_told = now
            try:
                if self.on_update is not None:
                    self.on_update(done, self.total)
            except Exception:  # a display that went away does not stop the replay
                self.on_update = None

    def update(self, done: int, extra: str = '', force: bool = False) -> None:
        if self.on_update is not None:
            self._tell(done, force)
        if not self.enabled:
            return
        self._extra = extra = extra or getattr(self, '_extra', '')
        now = time.monotonic()
        if not force and now - self._last_draw < 0.2:
            return
        self._last_draw = now
        elapsed = now - self.start
        rate = done / elapsed if elapsed > 0 else 0.0
        if self.total:
            frac = min(done / self.total, 1.0)
            eta = (self.total - done) / rate if rate > 0 else float('nan')
            line = (f'{self.label} {progress_bar(frac)} {done}/{self.total} groups '
                    f'{rate:5.1f} Hz ETA {eta_text(eta)}')
        else:
            line = f'{self.label} {done} groups {rate:5.1f} Hz'
        with self.lock:
            redraw_line(self.stream, f'{line}{extra}')
            self._shown = True

    def clear(self) -> None:
        if self.enabled and self._shown:
            redraw_line(self.stream, '')

    def finish(self, done: int) -> None:
        if self.on_update is not None:
            self._tell(done, True)
        if self.enabled and self._shown:
            self.update(done, force=True)
            with self.lock:
                self.stream.write('\n')
                self.stream.flush()
            self._shown = False


def progress_bar(frac: float, width: int = 24) -> str:
    """`[####....]` filled to `frac` (0..1)."""
    filled = int(width * min(frac, 1.0))
    return f'[{"#" * filled}{"." * (width - filled)}]'


def redraw_line(stream, text: str) -> None:
    """Replace the terminal's current line by `text` (empty: clear it)."""
    stream.write(f'\r{text}\x1b[K')
    stream.flush()


def eta_text(seconds: float) -> str:
    return duration(seconds) if math.isfinite(seconds) else '--:--'


def duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f'{h}:{m:02d}:{s:02d}' if h else f'{m:02d}:{s:02d}'


class ErrorReport:
    """Prints the first few errors per topic (clearing the progress line), counts them all."""

    def __init__(self, progress: Progress, prefix: str = 'openpano replay') -> None:
        self.progress, self.prefix = progress, prefix
        self.by_topic: Counter = Counter()
        self.first: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, err: Exception) -> None:
        topic = getattr(err, 'topic', '') or '-'
        with self._lock:
            self.by_topic[topic] += 1
            count = self.by_topic[topic]
            if len(self.first) < 20:
                self.first.append(str(err))
            if count > MAX_ERRORS_SHOWN:
                return
            self.progress.clear()
            more = (f' (further errors on {topic} are counted, not shown)' if count == MAX_ERRORS_SHOWN else '')
            print(f'{self.prefix}: error: {err}; skipping the group{more}', file=sys.stderr, flush=True)

    def warn(self, text: str) -> None:
        with self._lock:
            self.progress.clear()
            print(f'{self.prefix}: warning: {text}', file=sys.stderr, flush=True)


def percentiles_ms(values: list[float]) -> dict:
    """Median, P95, mean and maximum latency (ms); None each without values."""
    if not values:
        return {'median': None, 'p95': None, 'mean': None, 'max': None}
    median, p95 = median_p95(values, 1e3)
    return {'median': median, 'p95': p95, 'mean': 1e3 * float(np.mean(values)), 'max': 1e3 * float(np.max(values))}


def peak_rss_mb() -> float:
    """Peak resident memory of this process (MB; ru_maxrss is KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024 * 1024) if sys.platform == 'darwin' else rss / 1024


def switch_stats(formation, state: dict) -> dict:
    overlaps = sorted(state.get('radii', {}))
    events = list(formation.events)
    per = Counter(e.overlap for e in events)
    keys = overlaps if not any(e.overlap == -1 for e in events) else [-1]
    return {'per_overlap': {str(o): int(per.get(o, 0)) for o in sorted({*keys, *per})},
            'total': len(events),
            'by_kind': {str(k): int(v) for k, v in Counter(str(e.kind) for e in events).items()}}


def replay_stats(args, settings: dict, bag: Path, out: Path | None, run: ReplayRun, formation, connections, grid,
                  counters: ReadCounters, errors: ErrorReport, sampler, nav, elapsed: float,
                  interrupted: bool) -> dict:
    """The statistics JSON of one replay."""
    c = run.stitcher.counters
    fast = args.rate is None
    n_input = len(run.arrivals)
    dropped = 0 if fast else c.dropped
    state = formation.state()
    written = run.sink.written
    return {
        'input_bag': str(bag), 'output_bag': str(out) if out is not None else None, 'storage': args.storage,
        'method': settings['method'], 'mode': 'fast' if fast else 'rate', 'rate_hz': args.rate,
        'camera_topics': [c_.topic for conns in connections for c_ in conns[:1]],
        'erp_size': [grid.width, grid.height],
        'groups': {**counters.as_dict(), 'input': n_input, 'processed': c.processed,
                   'written': written, 'render_errors': run.render_errors},
        'input_rate_hz': rate_hz(run.arrivals, default=None),
        'output_rate_hz': rate_hz(run.completions, default=None),
        'drop_percent': OutputStatistics(n_input, n_input - dropped).drop_percent if n_input else 0.0,
        'dropped': dropped,
        'dropped_after_first_second': sum(t - run.arrivals[0] > 1.0 for t in run.drop_times),
        'lost_at_startup': sum(t <= run.completions[0] for t in run.drop_times) if run.completions else 0,
        'late': int(c.late), 'late_after_s': float(settings['late_after_s']),
        'latency_ms': percentiles_ms(run.latencies),
        'radius_switches': switch_stats(formation, state),
        'radii': {str(k): float(v) for k, v in state.get('radii', {}).items()},
        'jobs': {'submitted': c.jobs_submitted, 'accepted': c.jobs_accepted, 'failed': c.jobs_failed,
                 'accepted_by_kind': dict(c.accepted_by_kind)},
        'groups_with_pose': run.posed,
        'poses_rejected': run.poses_rejected,
        'elapsed_s': elapsed,
        'peak_rss_mb': peak_rss_mb(),
        'power': sampler.summary(written) if sampler is not None else None,
        'navigation': (dict(Counter(g.status for g in nav)) if nav is not None else None),
        'errors': {'count': sum(errors.by_topic.values()), 'by_topic': dict(errors.by_topic),
                   'first': errors.first},
        'interrupted': interrupted,
        'fatal': run.feed.fatal[0] if run.feed.fatal else None,
    }


def print_summary(bag: Path, out: Path, stats: dict, counters: ReadCounters) -> None:
    lat = stats['latency_ms']
    print(f'replay {bag}: {stats["groups"]["written"]} ERPs from {counters.groups} groups ({counters.incomplete} '
          f'incomplete, {counters.skipped} skipped, {counters.late} late, {counters.implausible} implausible '
          f'stamps, {stats["errors"]["count"]} errors) -> {out}')
    if lat['median'] is not None:
        rates = ', '.join(f'{k} {v:.2f} Hz' for k, v in (('input', stats['input_rate_hz']),
                                                          ('output', stats['output_rate_hz'])) if v)
        print(f'  {rates}; drop {stats["drop_percent"]:.2f} %, late {stats["late"]}, latency median '
              f'{lat["median"]:.1f} ms p95 {lat["p95"]:.1f} ms; peak RSS {stats["peak_rss_mb"]:.0f} MB'
              + (f'; {stats["power"]["mean_w"]:.2f} W' if stats['power'] and stats['power']['mean_w'] else ''))
