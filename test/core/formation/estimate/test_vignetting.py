"""Lens fall-off and exposure gains estimated jointly from the overlaps, against the rendered ground truth
(sim.renderer: V(t) = 1 - v t^2, t the angle from the optical axis over half the field of view)."""
import threading
import time
from dataclasses import replace

import cv2
import numpy as np
import pytest
from support.paths import REPO

import openpano_ros.sim as syn
from openpano_ros.core.formation.estimate.exposure import ExposureCompensator
from openpano_ros.core.formation.estimate.state import ExposureState, StateEstimator, warp_levels
from openpano_ros.core.formation.estimate.vignetting import VignettingEstimator, camera_angles, falloff
from openpano_ros.core.formation.methods import make_formation, seam
from openpano_ros.core.formation.methods.feather import FeatherFormation
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.render.fusion import TwoBandFusion
from openpano_ros.core.formation.render.gains import LEVEL_FACTORS, FalloffLevels, apply_gains
from openpano_ros.core.formation.render.seams import straight_seams
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.pipeline.assembly import assemble
from openpano_ros.core.pipeline.group import Group
from openpano_ros.sim import scenes

GROUPS = 3
TOLERANCE = 0.03  # relative, over each lens's field of view
_BANKS: dict = {}


def _bank(calib: str) -> ProjectionBank:
    if calib not in _BANKS:
        _BANKS[calib] = ProjectionBank(load_camchain(REPO / calib).scaled(0.5), ErpGrid(640, 320), (30.0,))
    return _BANKS[calib]


def _true_log_gains(photometric: syn.Photometric, n: int) -> np.ndarray:
    log_gains = np.log(np.array([photometric.gain(i) for i in range(n)], np.float64))
    return log_gains - log_gains.mean(axis=0)


def _fov_t(bank: ProjectionBank, index: int) -> np.ndarray:
    """t over the part of the field of view camera `index` images (sampled on its 30 m layer)."""
    rows, cols = np.nonzero(bank.base(index).valid[::4, ::4])
    t_max = float(camera_angles(bank, index, rows * 4, cols * 4).max())
    return np.linspace(0.0, t_max, 64)


def _max_relative_error(bank: ProjectionBank, coefficients: np.ndarray, strength: float) -> np.ndarray:
    errors = []
    for i in range(len(bank.rig)):
        t = _fov_t(bank, i)
        errors.append(np.abs(falloff(coefficients[i], t) / (1 - strength * t ** 2) - 1).max())
    return np.array(errors)


@pytest.mark.parametrize('calib, kind', [
    ('calib/openpano_rig.yaml', 'near'),
    ('calib/openpano_rig.yaml', 'indoor'),
    ('calib/openpano_rig.yaml', 'poles'),  # held out while tuning
    ('docs/rigs/omni_radtan_1280x720.yaml', 'low_flight'),
    ('docs/rigs/heldout_equi_1280x1088.yaml', 'far'),  # held out while tuning
])
def test_falloff_and_gains_recovered_with_field_photometry(calib, kind):
    bank = _bank(calib)
    photometric = syn.FIELD_PHOTOMETRIC
    groups = syn.load_or_render_sequence(bank.rig, scenes.scene_config(kind), GROUPS, photometric)
    estimator = VignettingEstimator(bank, np.ones(3))
    truth = _true_log_gains(photometric, len(bank.rig))
    for group in groups:
        fit = estimator.estimate(group.images)
        assert fit is not None
        errors = _max_relative_error(bank, fit.coefficients, photometric.vignetting)
        assert errors.max() <= TOLERANCE, (kind, group.index, errors)
        assert np.abs(fit.log_gains - truth).max() <= 0.025, (kind, group.index, fit.log_gains - truth)


def test_flat_without_vignetting():
    bank = _bank('calib/openpano_rig.yaml')
    photometric = replace(syn.FIELD_PHOTOMETRIC, vignetting=0.0)
    groups = syn.load_or_render_sequence(bank.rig, scenes.scene_config('near'), 2, photometric)
    estimator = VignettingEstimator(bank, np.ones(3))
    for group in groups:
        fit = estimator.estimate(group.images)
        assert fit is not None
        assert _max_relative_error(bank, fit.coefficients, 0.0).max() <= 0.01
        assert np.abs(fit.log_gains - _true_log_gains(photometric, 4)).max() <= 0.01


def test_not_observable_is_none():
    bank = _bank('calib/openpano_rig.yaml')
    estimator = VignettingEstimator(bank, np.ones(3))
    rig = bank.rig
    dark = [np.full((c.height, c.width, 3), 5, np.uint8) for c in rig.cameras]
    assert estimator.estimate(dark) is None  # every pixel too dark
    groups = syn.load_or_render_sequence(rig, scenes.scene_config('near'), 1, syn.FIELD_PHOTOMETRIC)
    images = list(groups[0].images)
    images[1] = np.full_like(images[1], 255)  # one camera saturated: its fall-off is not seen
    assert estimator.estimate(images) is None


def test_state_job_reports_smoothed_falloff_and_keeps_the_gains():
    """The exposure job carries the fall-off; the accepted state smooths it; the gains the render applies
    are the exposure compensator's, unchanged."""
    bank = _bank('calib/openpano_rig.yaml')
    groups = syn.load_or_render_sequence(bank.rig, scenes.scene_config('near'), GROUPS, syn.FIELD_PHOTOMETRIC)
    estimator = StateEstimator(bank, FormationParams())
    state = ExposureState(estimator)
    assert state.vignetting_edge == []
    reference = ExposureCompensator(bank)
    results = [estimator.exposure(g.images, g.index) for g in groups]
    state.accept(results[0])
    np.testing.assert_allclose(state.vignetting_edge, falloff(results[0].vignetting.coefficients, 1.0))
    for result in results[1:]:
        before = np.array(state.falloff.coefficients)
        state.accept(result)
        smoothing = estimator.compensator.params.smoothing
        np.testing.assert_allclose(state.falloff.coefficients,
                                   (1 - smoothing) * before + smoothing * result.vignetting.coefficients)
    np.testing.assert_allclose(state.vignetting_edge, 1 - syn.FIELD_PHOTOMETRIC.vignetting, atol=0.01)
    for group in groups:
        reference.update(reference.estimate(list(group.images)))
    np.testing.assert_array_equal(state.gains, reference.gains)


def test_formation_state_reports_the_falloff_at_the_edge_of_the_view():
    """What the stitcher's /diagnostics publishes as vignetting_edge_cam<i>."""
    bank = _bank('calib/openpano_rig.yaml')
    group = syn.load_or_render_sequence(bank.rig, scenes.scene_config('near'), 1, syn.FIELD_PHOTOMETRIC)[0]
    formation = FeatherFormation(bank)
    assert formation.state()['vignetting_edge'] == []
    formation.accept(formation.jobs(group, ('exposure',))['exposure'](), group.index)
    edge = formation.state()['vignetting_edge']
    assert len(edge) == 4
    np.testing.assert_allclose(edge, 1 - syn.FIELD_PHOTOMETRIC.vignetting, atol=0.01)


def _sky_rows(height: int) -> np.ndarray:
    return np.arange(int(0.05 * height), int(0.2 * height))  # sky in the near scene (above buildings and poles)


def _stitched(rig, groups, method: str, vignetting: str, absent: int | None = None):
    """The last ERP of the offline schedule and the seams it was fused along; with `absent`, the
    ERP of the last group again without that camera (the degraded render)."""
    pipeline = assemble(dict(method=method, erp_width=640, erp_height=320, job_runner='thread', layer_builds='render',
                             deadline_ms=0.0, radius_every=1, exposure_every=1, depth_every=1, job_cpu_cores=0.0,
                             seam_every=1, vignetting=vignetting), rig=rig)
    try:
        for group in groups:
            erp = pipeline.scheduler.process(Group(group.stamp_ns, list(group.images))).erp
            pipeline.scheduler.wait_for_jobs()
        record = pipeline.scheduler.formation.formation.last_render
        if absent is not None:
            images = [None if i == absent else image for i, image in enumerate(groups[-1].images)]
            erp = pipeline.scheduler.process(Group(groups[-1].stamp_ns, images)).erp
            assert pipeline.scheduler.formation.degraded_renders == 1
        return erp, (record.seams if record is not None else {}), pipeline.bank
    finally:
        pipeline.close()


def _seam_steps(erp, truth, seams, bank) -> np.ndarray:
    """Per seam: mean grey step from 4..14 px left of it to 4..14 px right of it over the sky rows,
    less the true ERP's step there (grey levels)."""
    grey, true_grey = (cv2.cvtColor(e, cv2.COLOR_RGB2GRAY).astype(np.float64) for e in (erp, truth))
    rows = _sky_rows(grey.shape[0])
    steps = []
    for overlap in bank.overlaps:
        cols = seams[overlap.index].columns[rows] if seams else np.full(len(rows), round(overlap.centre_column))
        left, right = ((cols[:, None] + np.arange(*span)) % grey.shape[1] for span in ((-14, -4), (4, 14)))
        steps.append(np.mean(grey[rows[:, None], right] - grey[rows[:, None], left])
                     - np.mean(true_grey[rows[:, None], right] - true_grey[rows[:, None], left]))
    return np.array(steps)


def _banding(erp, truth) -> float:
    """Spread (max - min over columns) of the sky rows' mean grey difference to the true ERP (over the
    columns the ERP shows in every sky row: a degraded render is black where only the absent camera sees)."""
    rows = _sky_rows(erp.shape[0])
    grey = cv2.cvtColor(erp, cv2.COLOR_RGB2GRAY)[rows].astype(np.float64)
    difference = grey - cv2.cvtColor(truth, cv2.COLOR_RGB2GRAY)[rows].astype(np.float64)
    profile = difference.mean(axis=0)[(grey > 0).all(axis=0)]
    return float(profile.max() - profile.min())


@pytest.mark.parametrize('method', ['ours', 'fixed_feather'])
def test_correcting_the_falloff_flattens_the_sky_across_the_seams(method):
    """Measured (near scene, default rig at half scale, 640x320, 4 groups), grey levels: ours: seam steps
    off up to 1.14, correct up to 0.26, sky banding 7.71 -> 1.38; fixed_feather: steps 0.20 -> 0.17,
    banding 2.65 -> 0.83."""
    rig, grid = _bank('calib/openpano_rig.yaml').rig, ErpGrid(640, 320)
    groups = syn.load_or_render_sequence(rig, scenes.scene_config('near'), 4, syn.FIELD_PHOTOMETRIC, grid=grid)
    truth = groups[-1].erp
    erp_off, seams_off, bank = _stitched(rig, groups, method, 'off')
    erp_on, seams_on, _ = _stitched(rig, groups, method, 'correct')
    assert np.abs(_seam_steps(erp_on, truth, seams_on, bank)).max() <= 2.0
    banding_off, banding_on = _banding(erp_off, truth), _banding(erp_on, truth)
    assert banding_on <= 2.0 and banding_on <= 0.5 * banding_off, (banding_off, banding_on)


@pytest.mark.parametrize('method', ['depth', 'fixed_feather'])
def test_correcting_the_falloff_flattens_the_sky_of_a_render_without_a_camera(method):
    """A group with camera 1 absent is feathered from the other three with the gains and the fall-off
    correction. Measured (near scene, default rig at half scale, 640x320, 4 groups), sky banding in grey
    levels: 14.52 off, 0.79 correct, for depth and fixed_feather alike (the present cameras' 30 m layers
    reach further into each lens's darkened edge; the old degraded render, gains only: 14.67)."""
    rig, grid = _bank('calib/openpano_rig.yaml').rig, ErpGrid(640, 320)
    groups = syn.load_or_render_sequence(rig, scenes.scene_config('near'), 4, syn.FIELD_PHOTOMETRIC, grid=grid)
    truth = groups[-1].erp
    erp_off, _, _ = _stitched(rig, groups, method, 'off', absent=1)
    erp_on, _, _ = _stitched(rig, groups, method, 'correct', absent=1)
    banding_off, banding_on = _banding(erp_off, truth), _banding(erp_on, truth)
    assert banding_on <= 2.0 and banding_on <= 0.5 * banding_off, (banding_off, banding_on)


def test_falloff_levels_fold_into_the_gains_of_every_fusion_path():
    """Camera i at level l everywhere fuses exactly as with gain g_i * LEVEL_FACTORS[l] (seam spans and
    the general pixel rule); the feather's pass agrees to rounding."""
    bank = _bank('calib/openpano_rig.yaml')
    group = syn.load_or_render_sequence(bank.rig, scenes.scene_config('near'), 1, syn.FIELD_PHOTOMETRIC)[0]
    layers = [bank.base(i).warp(image) for i, image in enumerate(group.images)]
    masks = [bank.base(i).valid for i in range(4)]
    weights = [bank.base(i).weight for i in range(4)]
    gains = np.array([[1.0, 0.9, 1.1], [1.2, 1.0, 0.95], [0.8, 0.85, 0.9], [1.05, 1.1, 1.0]])
    chosen = np.array([0, 40, 120, 255])
    falloff = FalloffLevels(tuple(np.full(bank.grid.shape, level, np.uint8) for level in chosen), LEVEL_FACTORS)
    folded = gains * LEVEL_FACTORS[chosen, None]
    fusion = TwoBandFusion(bank.grid, 4)
    for seams in (straight_seams(bank.overlaps, *bank.grid.shape), None):
        expected = fusion(layers, masks, seams, bank.overlaps, weights, folded).copy()
        np.testing.assert_array_equal(fusion(layers, masks, seams, bank.overlaps, weights, gains, falloff=falloff),
                                      expected)
    by_levels, by_gains = [layer.copy() for layer in layers], [layer.copy() for layer in layers]
    apply_gains(by_levels, gains, falloff)
    apply_gains(by_gains, folded)
    assert max(np.abs(a.astype(int) - b).max() for a, b in zip(by_levels, by_gains)) <= 1


def test_background_builds_warp_the_falloff_levels_on_the_build_thread(monkeypatch):
    """With `layer_builds: background` a new fall-off estimate's level maps are warped on the build
    thread, installed by the next render, and equal the inline ones."""
    bank = _bank('calib/openpano_rig.yaml')
    group = syn.load_or_render_sequence(bank.rig, scenes.scene_config('near'), 1, syn.FIELD_PHOTOMETRIC)[0]
    threads = []

    def recording(layers, levels):
        threads.append(threading.current_thread().name)
        return warp_levels(layers, levels)
    monkeypatch.setattr(seam, 'warp_levels', recording)
    params = FormationParams(vignetting='correct')
    inline = make_formation('ours', bank, params)
    background = make_formation('ours', bank, replace(params, background_builds=True))
    result = inline.estimator.exposure(group.images, group.index)
    threads.clear()
    inline.accept(result, 1)
    assert threads == ['MainThread'] and inline._built.falloff is not None
    threads.clear()
    background.accept(result, 1)
    assert background._built.falloff is None and background.builds.busy  # accepted, not yet installed
    while not background.builds.ready:
        time.sleep(0.01)
    assert len(threads) == 1 and threads[0].startswith('openpano-build')
    background.render(group.images)
    assert background._built.falloff is not None and not background.builds.busy
    for built, inlined in zip(background._built.falloff.levels, inline._built.falloff.levels):
        np.testing.assert_array_equal(built, inlined)
