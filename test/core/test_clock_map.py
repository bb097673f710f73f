"""Clock map: gyro-magnitude fit on a synthetic tlog, fixed/direct maps, refusals."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import nav_synthetic as syn  # noqa: E402

from openpano_ros.core.navigation.clock_map import ClockMap, fit_gyro_clock, make_clock_map  # noqa: E402
from openpano_ros.core.navigation.mavlink_records import read_tlog  # noqa: E402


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
