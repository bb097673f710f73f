"""Stitcher health levels (core.pipeline.health): each level driven by its cause, each ERROR with its
reason, and the state-job ages that say when the jobs are starved."""
import math

import pytest

from openpano_ros.core.pipeline.health import ERROR, OK, WARN, HealthThresholds, HealthWindow, JobAges, Since, judge

TH = HealthThresholds(min_rate_fraction=0.95, max_drop_percent=1.0, max_median_latency_s=0.1, stall_s=1.0)
FINE = dict(input_hz=20.0, output_hz=20.0, drop_percent=0.0, median_latency_s=0.04, absent=[], rejected=0)
RUNNING = Since(output_s=0.05, image_s=0.01, accepted_s=0.01, group_s=0.03)


@pytest.mark.parametrize('change, since, level, text', [
    ({}, {}, OK, ''),
    ({'output_hz': 18.9}, {}, WARN, 'output 18.90 Hz < 95 % of input 20.00 Hz'),
    ({'drop_percent': 1.5}, {}, WARN, '1.5 % of groups dropped'),
    ({'median_latency_s': 0.12}, {}, WARN, 'median latency 120 ms > 100 ms'),
    ({'absent': [2]}, {}, WARN, 'cameras 2 absent'),
    ({'rejected': 3}, {}, WARN, '3 input images rejected'),
    ({'stale': 'state jobs starved: x'}, {}, WARN, 'state jobs starved: x'),
    ({}, {'output_s': 1.2}, ERROR, 'no ERP for 1.2 s while images arrive: rendering stalled'),
    ({'rejected': 90}, {'output_s': 4.0, 'accepted_s': math.inf, 'group_s': math.inf}, ERROR,
     'no ERP for 4.0 s while images arrive: every image rejected (90 in the window)'),
    ({'silent': [1, 3]}, {'output_s': 2.0, 'group_s': 2.0}, ERROR,
     'no ERP for 2.0 s while images arrive: no complete group (no image accepted from cameras 1,3)'),
    ({}, {'paused_s': 3.0, 'image_s': 3.2, 'output_s': 3.1}, ERROR,
     'no ERP for 3.0 s while images arrived: the node stalled'),  # SIGSTOP: a judgement 3 s overdue
    ({}, {'paused_s': 3.0, 'image_s': 9.0, 'output_s': 9.0, 'accepted_s': 9.0, 'group_s': 9.0}, OK, ''),
    ({'input_hz': 0.0, 'output_hz': 0.0}, {'output_s': 5.0, 'image_s': 5.0, 'accepted_s': 5.0, 'group_s': 5.0},
     OK, ''),  # no input: idle
])
def test_each_cause_gives_its_level(change, since, level, text):
    got, problems = judge(**(FINE | change), since=Since(**(vars(RUNNING) | since)), th=TH)
    assert got == level
    assert text in '; '.join(problems) and (bool(problems) == (level != OK))


def test_job_ages_follow_the_counters_and_say_when_the_jobs_are_starved():
    ages = JobAges(now=100.0)
    ages.update(100.0, {'exposure': 0, 'radius': 0, 'depth': 0}, 0)
    ages.update(101.0, {'exposure': 1, 'radius': 0, 'depth': 0}, 0)
    ages.update(103.0, {'exposure': 1, 'radius': 2, 'depth': 0}, 0)
    assert ages.ages(112.5) == {'exposure': 11.5, 'radius': 9.5, 'depth': math.inf}
    assert ages.stale(112.5, waiting=True, stale_s=10.0) == ''  # radius finished 9.5 s ago
    assert ages.stale(113.5, waiting=False, stale_s=10.0) == ''  # none waiting: nothing is due
    assert ages.stale(113.5, waiting=True, stale_s=10.0) == (
        'state jobs starved: none finished for 10.5 s (last update: exposure 12.5 s, radius 10.5 s, depth never)')
    ages.update(114.0, {'exposure': 1, 'radius': 2, 'depth': 0}, 1)  # a failed job also finished
    assert ages.stale(120.0, waiting=True, stale_s=10.0) == ''


def test_window_forgets_an_old_drop():
    window = HealthWindow(span_s=5.0)
    for t in range(12):  # 20 groups per second, 4 dropped in the first second only
        window.add(float(t), 20 * t, 4 if t >= 1 else 0, 20 * t - (4 if t >= 1 else 0), 0)
    input_hz, output_hz, drop, rejected = window.rates()
    assert input_hz == pytest.approx(20.0) and output_hz == pytest.approx(20.0) and drop == 0.0 and rejected == 0
    early = HealthWindow(span_s=5.0)
    for t in range(3):
        early.add(float(t), 20 * t, 4 if t >= 1 else 0, 20 * t - (4 if t >= 1 else 0), 0)
    assert early.rates()[2] == pytest.approx(10.0)  # 4 of 40
