"""Soak arithmetic (evaluation.soak) on fabricated samples, RSS and CPU time read by pid from /proc (per
process and per thread), and the render threads' leak guard: no heap growth per render from threads
started per call (OpenCV per-thread data)."""
import ctypes
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from support.cpu_spinner import spin, spinner
from support.waiting import wait_until

from openpano_ros.core.pipeline.cpu_usage import parent_pid
from openpano_ros.core.pipeline.process_tuning import name_native_thread
from openpano_ros.evaluation.soak import (
    CPU_COLUMNS,
    CpuSampler,
    RssSampler,
    ThreadCpuSampler,
    child_pid,
    cpu_cores,
    drift_lines,
    format_cpu,
    format_slice,
    format_threads,
    rss_mb,
    rss_trend,
    slice_summaries,
    soak_problems,
    thread_role,
    window_drift,
)

STAMP0 = 1_700_000_000_000_000_000


def test_rss_trend_start_end_percent_and_least_squares_slope():
    samples = [(100.0 + 10 * k, 800.0 + 0.5 * k) for k in range(13)]  # +0.5 MiB per 10 s for 2 min
    trend = rss_trend(samples)
    assert (trend.start_mb, trend.end_mb, trend.samples, trend.span_s) == (800.0, 806.0, 13, 120.0)
    assert trend.growth_mb_per_min == pytest.approx(3.0)
    assert trend.growth_percent == pytest.approx(0.75)
    noisy = [(t, mb + (4.0 if k == 6 else 0.0)) for k, (t, mb) in enumerate(samples)]  # one transient buffer
    assert rss_trend(noisy).growth_mb_per_min == pytest.approx(3.0, abs=1e-9)
    assert rss_trend(samples[:1]) is None and rss_trend([]) is None
    assert rss_trend([(5.0, 100.0), (5.0, 100.0)]).growth_mb_per_min == 0.0


def _fabricated_window(seconds=600, rate=20, dropped_every=0, latency_ms=lambda t: 40.0):
    """Groups at `rate` from t = 0; an ERP for each (except every `dropped_every`-th) after `latency_ms`."""
    groups, erps = [], []
    for k in range(seconds * rate):
        t = k / rate
        stamp = STAMP0 + k * 50_000_000
        groups.append((t, stamp))
        if dropped_every and k % dropped_every == 0:
            continue
        lat = latency_ms(t)
        erps.append((t + lat * 1e-3, stamp, stamp + round(lat * 1e6)))
    return groups, erps


def test_slices_count_drops_and_latency_per_slice():
    # latency 40 ms for the first 5 minutes, 60 ms after; every 500th group dropped
    groups, erps = _fabricated_window(650, dropped_every=500, latency_ms=lambda t: 40.0 if t < 300 else 60.0)
    slices = slice_summaries(groups, erps, 0.0, 650.0, 300.0)
    assert [(s.start_s, s.end_s, s.groups) for s in slices] == [(0, 300, 6000), (300, 600, 6000), (600, 650, 1000)]
    assert [s.dropped for s in slices] == [12, 12, 2]
    assert slices[0].drop_percent == pytest.approx(0.2)
    assert [s.latency_median_ms for s in slices] == pytest.approx([40.0, 60.0, 60.0])
    assert slices[1].latency_p95_ms == pytest.approx(60.0)
    # a group's ERP that arrives after the window still counts for the slice the group is in
    late = [(650.5, STAMP0 + 12_999 * 50_000_000, STAMP0 + 12_999 * 50_000_000 + 500_000_000)]
    last = slice_summaries(groups, erps[:-1] + late, 0.0, 650.0, 300.0)[-1]
    assert last.dropped == 2  # 3 if the late ERP were missed
    # a window that starts later: slices are seconds from its start, groups before it left out
    later = slice_summaries(groups, erps, 100.0, 400.0, 300.0)
    assert [(s.start_s, s.end_s, s.groups) for s in later] == [(0.0, 300.0, 6000)]
    jitter = slice_summaries(groups, erps, 0.0, 600.0004, 300.0)  # no sliver slice of 0.4 ms
    assert [(s.start_s, s.groups) for s in jitter] == [(0.0, 6000), (300.0, 6001)]  # the group at 600 s joins
    with pytest.raises(ValueError, match='slice length'):
        slice_summaries(groups, erps, 0.0, 10.0, 0.0)


def test_slices_count_the_depth_updates_reported_in_them():
    """The stitcher's depth updates (reported once a second, summed over the overlaps): 4 every 10 s in
    the first slice, none after; each slice counts its own growth, and one without any fails the soak."""
    groups, erps = _fabricated_window(600)
    reported = [(t + 0.5, 4 * (max(0, min(t, 299)) // 10)) for t in range(-5, 600)]
    slices = slice_summaries(groups, erps, 0.0, 600.0, 300.0, reported)
    assert [s.depth_updates for s in slices] == [116, 0]  # 0 at -0.5 s, 116 at 299.5 s, then flat
    assert soak_problems({}, slices) == ['slice 300-600 s: no depth update']
    assert format_slice(slices[0]).endswith(', depth updates 116')
    assert slice_summaries(groups, erps, 0.0, 600.0, 300.0)[0].depth_updates is None  # a method without depth
    assert slice_summaries(groups, erps, 0.0, 600.0, 300.0, reported[10:])[0].depth_updates is None  # none before


def test_soak_check_names_the_process_and_slice_that_drift():
    groups, erps = _fabricated_window(600, dropped_every=500, latency_ms=lambda t: 40.0 if t < 300 else 55.0)
    rss = {'stitcher': [(0.0, 811.0), (600.0, 848.0)], 'camera_group': [(0.0, 300.0), (600.0, 301.0)],
           'job process': [(0.0, 400.0)]}
    drift = window_drift(rss, groups, erps, 0.0, 600.0, 300.0)
    assert drift['rss']['job process'] is None and drift['rss_samples']['job process'] == [(0.0, 400.0)]
    assert drift['rss']['stitcher']['growth_mb_per_min'] == pytest.approx(3.7)
    lines = drift_lines(drift)
    assert lines[0] == ('RSS MiB over the window: stitcher 811.0 -> 848.0 (+3.70 MB/min, +4.6 %); '
                        'camera_group 300.0 -> 301.0 (+0.10 MB/min, +0.3 %); job process n/a')
    assert lines[1].startswith('slice     0-  300 s: drop 0.20 % (12/6000), latency median 40.0 ms')
    assert lines[-1].endswith('slice 0-300 s: drop 0.20 % (> 0.1 %); slice 300-600 s: drop 0.20 % (> 0.1 %); '
                              'slice 300-600 s: median latency 55.0 ms (> 50 ms)')
    grown = {'stitcher': rss_trend([(0.0, 800.0), (60.0, 841.0)])}
    assert soak_problems(grown, []) == ['stitcher RSS +5.1 % (> 5 %)']
    assert soak_problems({'probe': grown['stitcher']}, []) == []  # the measuring process is not judged
    steady = window_drift({'stitcher': [(0.0, 800.0), (60.0, 801.0)]}, *_fabricated_window(60), 0.0, 60.0, 300.0)
    assert drift_lines(steady)[-1].endswith(': OK') and len(drift_lines(steady)) == 2  # one slice: not listed


def test_rss_of_a_known_pid_and_its_child_are_read_from_proc():
    ballast = 'import sys, time; b = bytearray(200 << 20); b[::4096] = b"x" * len(b[::4096]); time.sleep(60)'
    child = subprocess.Popen([sys.executable, '-c', ballast])
    try:
        deadline = time.monotonic() + 30
        while (rss_mb(child.pid) or 0) < 200 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert 200 <= rss_mb(child.pid) < 260  # 200 MiB touched plus the interpreter
        assert child_pid(os.getpid(), 'bytearray(200 << 20)') == child.pid
        assert child_pid(os.getpid(), 'no such command') is None
        with open(f'/proc/{child.pid}/stat') as f:
            assert parent_pid(f.read()) == os.getpid()
        sampler = RssSampler({'ballast': lambda: child.pid, 'gone': lambda: None}, period_s=0.05)
        sampler.start()
        wait_until(lambda: len(sampler.samples['ballast']) >= 3)
        sampler.stop()
        assert sampler.samples['gone'] == []
        assert all(200 <= mb < 260 for _, mb in sampler.samples['ballast'])
    finally:
        child.kill()
        child.wait()
    assert rss_mb(child.pid) is None  # reaped: no such process
    assert parent_pid('12 (a b) c) S 34 12 12 0') == 34


def test_cpu_time_of_a_process_over_the_window_and_of_one_restarted_in_it():
    steady, first, second = spinner(), spinner(), None
    try:
        spin(steady, 0.01)  # started: their interpreters' start-up is before the window
        spin(first, 0.01)
        job = {'pid': first.pid}
        sampler = CpuSampler({'steady': lambda: steady.pid, 'job': lambda: job['pid'], 'none': lambda: None},
                             period_s=60.0)
        sampler.start()
        spin(steady, 0.5)
        spin(first, 0.3)
        sampler.sample()  # the job process before it ends
        first.stdin.close()
        first.wait()
        second = spinner()
        job['pid'] = second.pid
        spin(second, 0.2)
        sampler.stop()
        shares = sampler.shares()
        spun = shares['steady']
        assert spun.cpu_s == pytest.approx(0.5, abs=0.04) and spun.complete and spun.pids == (steady.pid,)
        assert spun.cores == pytest.approx(spun.cpu_s / spun.wall_s) and spun.wall_s >= 0.5
        restarted = shares['job']  # the first's 0.3 s up to its last sample, the second's start-up and 0.2 s
        assert restarted.pids == (first.pid, second.pid) and not restarted.complete
        assert 0.48 <= restarted.cpu_s <= 0.7, restarted
        assert shares['none'] is None
        as_dicts = {name: None if s is None else s.__dict__ for name, s in shares.items()}
        line = format_cpu(as_dicts, 60.0)
        assert line == (f'CPU cores over the window (user + system time from /proc): steady {spun.cores:.2f}, '
                        f'job {restarted.cores:.2f} (restarted in the window, pids {first.pid}, {second.pid}; '
                        f"counted while running: an ended process's last <= 60 s of CPU missing), none n/a")
        assert cpu_cores(as_dicts, lambda name: name in ('steady', 'job')) == pytest.approx(
            spun.cores + restarted.cores)
        assert cpu_cores(as_dicts, CPU_COLUMNS[0]) is None  # no stitcher
    finally:
        for child in (steady, first, second):
            if child is not None:
                child.kill()
                child.wait()
    gone = CpuSampler({'gone': lambda: first.pid}, period_s=60.0)  # reaped: no such process
    gone.start()
    gone.stop()
    assert gone.shares() == {'gone': None}


@pytest.mark.skipif(not os.path.isdir('/proc/self/task'), reason='per-thread CPU is read from /proc (Linux)')
def test_cpu_time_of_named_threads_by_role_over_the_window():
    """Threads of this process that name themselves: two burn 0.4 and 0.2 s of their own CPU time
    in the window, one sleeps; a pool's numbered thread falls under its role."""
    go, release = threading.Event(), threading.Event()
    burnt = [threading.Event(), threading.Event()]

    def burn(seconds: float, done: threading.Event) -> None:
        name_native_thread()
        go.wait()
        end = time.thread_time() + seconds
        while time.thread_time() < end:
            pass
        done.set()
        release.wait()

    def sleep() -> None:
        name_native_thread()
        release.wait()

    threads = [threading.Thread(target=burn, args=(0.4, burnt[0]), name='op-test-burn'),
               threading.Thread(target=burn, args=(0.2, burnt[1]), name='op-test-pool_0'),
               threading.Thread(target=sleep, name='op-test-sleep')]
    for thread in threads:
        thread.start()
    wait_until(lambda: {'op-test-burn', 'op-test-pool_0', 'op-test-sleep'} <= _kernel_names(threads))
    sampler = ThreadCpuSampler(os.getpid, period_s=60.0)
    try:
        sampler.start()
        go.set()
        wait_until(lambda: all(done.is_set() for done in burnt))
        sampler.stop()
    finally:
        go.set()
        release.set()
        for thread in threads:
            thread.join()
    cores = sampler.cores()
    wall = sampler.wall_s
    assert cores['op-test-burn'] * wall == pytest.approx(0.4, abs=0.03)
    assert cores['op-test-pool'] * wall == pytest.approx(0.2, abs=0.03)  # 'op-test-pool_0' as its role
    assert cores['op-test-sleep'] * wall < 0.02
    assert 'main' in cores and list(cores) == sorted(cores, key=lambda role: -cores[role])
    assert format_threads({'render': 0.361, 'main': 0.17, 'idle': 0.001}) == \
        'stitcher threads, cores over the window: render 0.36, main 0.17'
    assert format_threads({}) == 'stitcher threads, cores over the window: n/a'


def _kernel_names(threads: list[threading.Thread]) -> set[str]:
    """The threads' kernel names (/proc/self/task/<tid>/comm)."""
    return {open(f'/proc/self/task/{t.native_id}/comm').read().strip() for t in threads if t.native_id}


def test_thread_roles_name_the_main_thread_and_drop_pool_numbers():
    assert thread_role('python', 100, 100) == 'main'
    assert [thread_role(name, 101, 100) for name in ('openpano-depth_', 'dds.shm.7413', 'stitcher-render', '42')] \
        == ['openpano-depth', 'dds.shm', 'stitcher-render', '42']


def test_render_threads_do_not_grow_the_heap_per_call():
    """OpenCV keeps per-thread data of every thread that called it: ~1 KB per call when parallel_map
    started fresh threads (measured), none with its persistent helpers."""
    cv2 = pytest.importorskip('cv2')
    from openpano_ros.core.formation.runtime.render_threads import helper_threads_started, parallel_map
    try:
        mallinfo2 = ctypes.CDLL(None).mallinfo2
    except (OSError, AttributeError):
        pytest.skip('glibc mallinfo2 not available')

    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in ('arena', 'ordblks', 'smblks', 'hblks', 'hblkhd', 'usmblks',
                                                         'fsmblks', 'uordblks', 'fordblks', 'keepcost')]
    mallinfo2.restype = MallInfo2
    image = np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)

    def blur(k):
        return float(cv2.GaussianBlur(image, (0, 0), 1 + k).mean())

    for _ in range(20):
        parallel_map(blur, list(range(4)), 3)
    started = helper_threads_started()
    in_use = mallinfo2().uordblks
    calls = 1000
    for _ in range(calls):
        parallel_map(blur, list(range(4)), 3)
    growth = (mallinfo2().uordblks - in_use) / calls
    assert helper_threads_started() == started
    assert growth < 100, f'{growth:.0f} B of heap per call'
