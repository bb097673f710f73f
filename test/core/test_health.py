"""Stitcher health levels (core.pipeline.health): each level driven by its cause."""
import math

import pytest

from openpano_ros.core.pipeline.health import ERROR, OK, WARN, HealthThresholds, HealthWindow, judge

TH = HealthThresholds(min_rate_fraction=0.95, max_drop_percent=1.0, max_median_latency_s=0.1, stall_s=1.0)
FINE = dict(input_hz=20.0, output_hz=20.0, drop_percent=0.0, median_latency_s=0.04, absent=[], rejected=0,
            since_output_s=0.05, since_input_s=0.05)


@pytest.mark.parametrize('change, level, text', [
    ({}, OK, ''),
    ({'output_hz': 18.9}, WARN, 'output 18.90 Hz < 95 % of input 20.00 Hz'),
    ({'drop_percent': 1.5}, WARN, '1.5 % of groups dropped'),
    ({'median_latency_s': 0.12}, WARN, 'median latency 120 ms > 100 ms'),
    ({'absent': [2]}, WARN, 'cameras 2 absent'),
    ({'rejected': 3}, WARN, '3 input images rejected'),
    ({'since_output_s': 1.2}, ERROR, 'no output for 1.2 s while input arrives'),
    ({'since_output_s': math.inf}, ERROR, 'no output'),
    ({'since_output_s': 5.0, 'since_input_s': 5.0, 'input_hz': 0.0, 'output_hz': 0.0}, OK, ''),  # no input: idle
])
def test_each_cause_gives_its_level(change, level, text):
    got, problems = judge(**(FINE | change), th=TH)
    assert got == level
    assert text in '; '.join(problems) and (bool(problems) == (level != OK))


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
