"""Clock map: gyro-magnitude fit on a synthetic tlog, fixed/direct maps, refusals."""

import numpy as np
import pytest
from support import nav_synthetic as syn

from openpano_ros.core.navigation.clock_map import (
    ClockMap,
    fit_gyro_clock,
    fit_host_clock,
    fit_system_time,
    make_clock_map,
)
from openpano_ros.core.navigation.mavlink_logs import read_tlog


@pytest.fixture(scope='module')
def flight(tmp_path_factory):
    fl = syn.Flight()
    path = str(tmp_path_factory.mktemp('clock') / 'flight.tlog')
    fl.write_tlog(path)
    return fl, read_tlog(path)


def test_fit_recovers_drift_and_offset_from_tlog(flight):
    fl, rec = flight
    t_img, w_img = fl.image_gyro()
    cm = fit_gyro_clock(rec.gyro.t, rec.gyro.values, t_img, w_img)
    assert cm.mode == 'fit'
    assert abs(cm.b - fl.b) < 2e-3
    assert abs(cm.a - fl.a) < 50e-6
    assert cm.anchors >= 5 and cm.residual_s < 1e-3
    assert 'anchors=' in cm.describe()


def test_fit_accepts_magnitudes_and_another_offset(flight):
    fl, rec = flight
    other = syn.Flight(a=1 - 400e-6, b=-12.3456, gyro=fl.gyro)
    t_img, w_img = other.image_gyro(rate=100.0, noise=0.02)
    cm = fit_gyro_clock(rec.gyro.t, np.linalg.norm(rec.gyro.values, axis=1), t_img,
                        np.linalg.norm(w_img, axis=1))
    assert abs(cm.b - other.b) < 2e-3 and abs(cm.a - other.a) < 50e-6


def test_fit_refuses_too_few_anchors(flight):
    fl, rec = flight
    t_img, w_img = fl.image_gyro()
    keep = t_img < t_img[0] + 12.0  # two windows only
    with pytest.raises(ValueError, match='anchors'):
        fit_gyro_clock(rec.gyro.t, rec.gyro.values, t_img[keep], w_img[keep])


def test_fit_refuses_unrelated_streams(flight):
    _, rec = flight
    rng = np.random.default_rng(0)
    t_img = np.arange(0.0, 40.0, 0.005)
    with pytest.raises(ValueError, match='anchors'):
        fit_gyro_clock(rec.gyro.t, rec.gyro.values, t_img, rng.normal(0, 1, (len(t_img), 3)))


def test_fit_refuses_implausible_drift(flight):
    fl, rec = flight
    fast = syn.Flight(a=1 + 3000e-6, gyro=fl.gyro)
    t_img, w_img = fast.image_gyro()
    with pytest.raises(ValueError, match='implausible drift'):
        fit_gyro_clock(rec.gyro.t, rec.gyro.values, t_img, w_img)


def test_fit_refuses_short_stream():
    t = np.arange(0, 2, 0.005)
    with pytest.raises(ValueError, match='shorter than one window'):
        fit_gyro_clock(t, np.ones(len(t)), t, np.ones(len(t)))


def test_direct_and_fixed_maps():
    assert make_clock_map('direct') == ClockMap()
    cm = make_clock_map('fixed', 1.0001, 5.0)
    assert cm.apply(10.0) == pytest.approx(10.001 + 5.0)
    with pytest.raises(ValueError, match='a > 0'):
        make_clock_map('fixed', 0.0, 1.0)
    with pytest.raises(ValueError, match='clock mode'):
        make_clock_map('fit')


def test_host_envelope_fit_drops_the_link_latency():
    rng = np.random.default_rng(5)
    a, b = 1 + 35e-6, 1_700_000_000.25
    boot = np.sort(rng.uniform(10.0, 70.0, 12000))
    latency = 0.001 + rng.exponential(0.004, len(boot))
    latency[rng.random(len(boot)) < 0.02] += 0.5  # link stalls
    latency[(boot > 40) & (boot < 43)] += 0.2  # a buffered stretch: three windows late
    cm = fit_host_clock(boot, a * boot + b + latency)
    assert cm.mode == 'host_envelope' and abs(cm.drift_ppm - 35.0) < 1.0
    assert 0.9e-3 < cm.apply(40.0) - (a * 40.0 + b) < 1.3e-3  # the least latency (1 ms) stays
    assert cm.anchors == 57 and cm.records == len(boot) and cm.residual_s < 0.3e-3
    assert 'records=12000' in cm.describe()
    short = fit_host_clock(boot[boot < 12.0], boot[boot < 12.0] + b + latency[boot < 12.0])  # 2 windows
    assert short.mode == 'host_offset' and short.a == 1.0 and short.anchors == 2
    assert 1e-3 <= short.b - b < 1.2e-3  # the least latency, the drift held at zero
    with pytest.raises(ValueError, match='implausible host-stamp drift'):
        fit_host_clock(boot, 1.002 * boot + b)


def test_system_time_fit_and_refusal():
    boot = np.arange(10.0, 50.0, 1.0)
    cm = fit_system_time(boot, 1_700_000_000.0 + boot * (1 - 20e-6))
    assert cm.mode == 'system_time' and abs(cm.drift_ppm + 20.0) < 1e-3
    jumpy = 1_700_000_000.0 + boot + np.where(boot > 40, 2.0, 0.0)  # the UNIX clock set again
    with pytest.raises(ValueError, match='inconsistent SYSTEM_TIME'):
        fit_system_time(boot, jumpy)
