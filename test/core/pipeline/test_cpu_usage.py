"""CPU use from /proc (core.pipeline.cpu_usage): children found by command line (also those a
thread started, and without the kernel's children lists), and the CPU cores of this process and of
its children between two readings, against children that burn a known amount of CPU."""
import os
import threading
import time

import pytest
from support.cpu_spinner import spin, spinner

from openpano_ros.core.pipeline.cpu_usage import CpuRates, child_pids

MARKER = 'openpano-test-cpu-rates'


def test_children_by_command_line_from_the_threads_lists_and_by_ppid(tmp_path):
    started = []
    thread = threading.Thread(target=lambda: started.append(spinner(MARKER + '-thread')))
    thread.start()
    thread.join()
    other = spinner('unrelated')
    try:
        deadline = time.monotonic() + 30  # the ended thread's child moves to another thread's list
        while child_pids(os.getpid(), MARKER) != [started[0].pid] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert child_pids(os.getpid(), MARKER) == [started[0].pid]  # forked by another thread
        assert child_pids(os.getpid(), 'no such command') == []
        assert child_pids(started[0].pid, MARKER) == []  # no children of its own
    finally:
        for child in (started[0], other):
            child.kill()
            child.wait()
    # a /proc without children lists (CONFIG_PROC_CHILDREN off): every process's ppid
    for pid, ppid, cmdline in ((10, 1, b'init'), (11, 10, b'python\0-c\0' + MARKER.encode()), (12, 10, b'python'),
                               (13, 11, MARKER.encode())):
        (tmp_path / str(pid)).mkdir()
        (tmp_path / str(pid) / 'stat').write_text(f'{pid} (py thon) S {ppid} {pid} {pid} 0')
        (tmp_path / str(pid) / 'cmdline').write_bytes(cmdline)
    assert child_pids(10, MARKER, tmp_path) == [11]


def test_cpu_rates_of_this_process_and_of_its_children_between_updates():
    first, second = spinner(MARKER), None
    clock = iter([0.0, 2.0, 3.0]).__next__  # wall seconds at construction and at each update
    try:
        spin(first, 0.01)  # started: its interpreter's start-up is before the first reading
        rates = CpuRates(MARKER, clock)
        end = time.process_time() + 0.2
        while time.process_time() < end:  # this process: 0.2 s
            pass
        spin(first, 0.5)
        own, children = rates.update()
        assert own * 2.0 == pytest.approx(0.2, abs=0.04)
        assert children * 2.0 == pytest.approx(0.5, abs=0.04)
        first.stdin.close()  # the child ends, another starts and spins 0.3 s: counted from its start
        first.wait()
        second = spinner(MARKER)
        spin(second, 0.3)
        own, children = rates.update()
        assert 0.3 <= children <= 0.42, children  # its 0.3 s and its interpreter's start-up
        assert 0 < own < os.cpu_count()
    finally:
        for child in (first, second):
            if child is not None:
                child.kill()
                child.wait()
    assert child_pids(os.getpid(), MARKER) == []  # reaped: gone
    rates = CpuRates(MARKER, iter([0.0, 0.0]).__next__)
    assert all(v != v for v in rates.update())  # over no time: NaN
