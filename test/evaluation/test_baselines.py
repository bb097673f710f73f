"""External baselines at the composition interface: OpenCV cv2.detail compositions and enblend
on the synthetic rig's calibrated 30 m layers, and the seam / wrap helpers on known inputs."""
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import Overlap
from openpano_ros.evaluation import baselines
from openpano_ros.evaluation.baselines import (
    BASELINES,
    BaselineUnavailable,
    make_baseline,
    masks_to_seams,
    seam_from_output,
    wrap_shift,
)
from openpano_ros.sim import SceneConfig, load_or_render_sequence

GRID = ErpGrid(640, 320)


@pytest.fixture(scope='module')
def far(half_rig):
    return load_or_render_sequence(half_rig, SceneConfig(kind='far'), 2, grid=GRID)


def fake_bank(centres=(0.0, 160.0, 320.0, 480.0)):
    overlaps = [Overlap(k, k, (k + 1) % len(centres), c) for k, c in enumerate(centres)]
    return SimpleNamespace(grid=GRID, overlaps=overlaps)


def test_wrap_falls_between_overlaps():
    shift = wrap_shift(fake_bank())
    assert shift % 160 == 80  # midway between two overlap centres
    assert wrap_shift(fake_bank((100.0, 200.0, 300.0, 400.0))) == 570  # middle of the gap 400 -> 740


def test_seams_from_masks_and_from_a_hard_composite():
    bank = fake_bank([320.0])
    bank.overlaps = [Overlap(0, 0, 1, 320.0)]
    seam = (320 + 20 * np.sin(np.arange(GRID.height) / 20)).astype(int)
    cols = np.arange(GRID.width)[None, :]
    left_mask = (cols < seam[:, None]).astype(np.uint8) * 255
    found = masks_to_seams([left_mask, 255 - left_mask], bank)[0].columns
    assert np.array_equal(found, seam)
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, (*GRID.shape, 3), dtype=np.uint8)
    b = rng.integers(0, 255, (*GRID.shape, 3), dtype=np.uint8)
    composite = np.where(left_mask[..., None] > 0, a, b)
    estimated = seam_from_output(composite, [a, b], bank)[0].columns
    assert np.abs(estimated - seam).max() <= 2  # (the decision is smoothed over 5 columns)


@pytest.mark.parametrize('name', ['cv_feather', 'cv_dp_multiband', 'cv_graphcut_multiband', 'enblend'])
def test_baseline_composes_the_far_field_layers_close_to_the_truth(half_bank, far, name):
    if name == 'enblend' and shutil.which('enblend') is None:
        with pytest.raises(BaselineUnavailable, match='enblend is not installed'):
            make_baseline(name, half_bank)
        pytest.skip('enblend not installed (apt-get install enblend)')
    composer = make_baseline(name, half_bank)
    group = far[-1]
    erp = composer.render(group.images, np.ones((4, 3)))
    assert erp.shape == group.erp.shape and erp.dtype == np.uint8
    rows = slice(GRID.height // 6, GRID.height * 5 // 6)
    error = np.abs(erp[rows].astype(float) - group.erp[rows]).mean()
    assert error < 8.0, error
    # no seam at the ERP wrap: the columns either side of it match the truth as well as the rest
    wrap = np.abs(erp[rows][:, [-2, -1, 0, 1]].astype(float) - group.erp[rows][:, [-2, -1, 0, 1]]).mean()
    assert wrap < 2.5 * error + 4, (wrap, error)
    assert set(composer.last_seams) == {o.index for o in half_bank.overlaps}
    assert composer.last_seconds > 0
    getattr(composer, 'close', lambda: None)()


def test_gains_are_applied_to_the_layers(half_bank, far):
    composer = make_baseline('cv_feather', half_bank)
    plain = composer.render(far[-1].images).astype(float)
    darker = composer.render(far[-1].images, np.full((4, 3), 0.5)).astype(float)
    rows = slice(GRID.height // 4, GRID.height * 3 // 4)
    assert darker[rows].mean() == pytest.approx(0.5 * plain[rows].mean(), rel=0.03)


def test_unknown_and_missing_baselines(half_bank, monkeypatch):
    with pytest.raises(ValueError, match="unknown baseline 'hugin'"):
        make_baseline('hugin', half_bank)
    monkeypatch.setattr(baselines.shutil, 'which', lambda name: None)
    with pytest.raises(BaselineUnavailable):
        make_baseline('enblend', half_bank)
    assert set(BASELINES) == {'cv_feather', 'cv_dp_multiband', 'cv_graphcut_multiband', 'enblend'}
