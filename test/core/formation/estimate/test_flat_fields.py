"""Flat fields (the camchain's per-camera `vignetting` key) written from the rendered truth
(sim.renderer: V(t) = 1 - v t^2): read and validated like masks, they replace the estimated fall-off of
their cameras, and the layers they correct match the scene rendered without fall-off."""
from dataclasses import replace

import cv2
import numpy as np
import pytest
import yaml
from support.paths import CALIB

import openpano_ros.sim as syn
from openpano_ros.cli.main import main
from openpano_ros.core.formation.estimate.state import ExposureState, StateEstimator
from openpano_ros.core.formation.estimate.vignetting import (
    VignettingEstimator,
    camera_angles,
    falloff,
    flat_field_edge,
    pixel_angles,
)
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.render.gains import apply_gains
from openpano_ros.core.geometry.camchain_yaml import CalibrationError
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.sim import scenes

STRENGTH = syn.FIELD_PHOTOMETRIC.vignetting
GRID = ErpGrid(640, 320)


def _camchain(tmp_path, flats: dict[int, np.ndarray | bytes | None]) -> str:
    """The built-in camchain with `vignetting: camK_flat.<ext>` for the cameras of `flats` (an image,
    raw bytes for a file that is not one, None for no file), written beside it in tmp_path."""
    data = yaml.safe_load(CALIB.read_text())
    for index, image in flats.items():
        float_image = isinstance(image, np.ndarray) and image.dtype == np.float32
        name = f'cam{index}_flat.' + ('tiff' if float_image else 'png')
        if isinstance(image, bytes):
            (tmp_path / name).write_bytes(image)
        elif image is not None:
            assert cv2.imwrite(str(tmp_path / name), image)
        data[f'cam{index}']['vignetting'] = name
    path = tmp_path / 'camchain.yaml'
    path.write_text(yaml.safe_dump(data))
    return str(path)


def _true_flat(camera) -> np.ndarray:
    """The rendered fall-off at the calibration resolution, 16 bit."""
    t, valid = pixel_angles(camera)
    return np.rint(np.where(valid, np.clip(1 - STRENGTH * t ** 2, 0, 1), 0) * 65535).astype(np.uint16)


@pytest.fixture(scope='module')
def flat_rig(tmp_path_factory):
    """The built-in rig at half scale with the true flat fields of cameras 0 and 2."""
    plain = load_camchain(CALIB)
    path = _camchain(tmp_path_factory.mktemp('flat'), {i: _true_flat(plain.cameras[i]) for i in (0, 2)})
    return load_camchain(path).scaled(0.5)


def test_flat_field_is_read_scaled_and_normalized(flat_rig):
    for index, camera in enumerate(flat_rig.cameras):
        if index not in (0, 2):
            assert camera.flat_field is None
            continue
        assert camera.flat_field is not None and camera.flat_field.path.endswith(f'cam{index}_flat.png')
        t, valid = pixel_angles(camera)
        inside = valid & (t <= 1)
        assert np.abs(camera.flat_field.falloff[inside] - (1 - STRENGTH * t[inside] ** 2)).max() <= 2e-3
        assert flat_field_edge(camera) == pytest.approx(1 - STRENGTH, abs=0.01)


def test_calib_check_lists_the_flat_fields(flat_rig, tmp_path, capsys):
    plain = load_camchain(CALIB)
    path = _camchain(tmp_path, {1: _true_flat(plain.cameras[1])})
    assert main(['calib-check', path, '--out', str(tmp_path / 'c.png'), '--width', '320']) == 0
    text = capsys.readouterr().out
    assert 'vignetting from flat fields (the estimate is not used for these cameras):' in text
    lines = [line for line in text.splitlines() if 'flat field ' in line]
    prefix = f'  cam1: flat field {tmp_path / "cam1_flat.png"}, fall-off at the edge of the view '
    assert len(lines) == 1 and lines[0].startswith(prefix) and lines[0].endswith(' %')
    assert float(lines[0][len(prefix):-2]) == pytest.approx(100 * STRENGTH, abs=0.3)


def _bad_cases(width: int, height: int) -> dict[str, tuple[object, str]]:
    good = np.full((height, width), 200, np.uint8)
    negative = good.astype(np.float32)
    negative[1, 1] = -1.0
    not_finite = good.astype(np.float32)
    not_finite[2, 2] = np.nan
    return {'missing': (None, 'cannot read flat-field image'),
            'unreadable': (b'not an image', 'cannot read flat-field image'),
            'wrong size': (good[:-2], f'is {width}x{height - 2}, resolution is {width}x{height}'),
            'colour': (np.dstack([good] * 3), 'has 3 channels, must be a grey image'),
            'all zero': (np.zeros_like(good), 'is all zero'),
            'negative': (negative, 'has negative or non-finite pixels'),
            'not finite': (not_finite, 'has negative or non-finite pixels')}


@pytest.mark.parametrize('case', list(_bad_cases(4, 4)))
def test_a_bad_flat_field_is_one_error_line(case, tmp_path, capsys):
    camera = load_camchain(CALIB).cameras[3]
    image, message = _bad_cases(camera.width, camera.height)[case]
    path = _camchain(tmp_path, {3: image})
    with pytest.raises(CalibrationError) as error:
        load_camchain(path)
    text = str(error.value)
    assert '\n' not in text and text.startswith(f'{path}: cam3.vignetting: ') and message in text
    assert 'cam3_flat.' in text
    assert main(['calib-check', path, '--out', str(tmp_path / 'c.png')]) == 2
    assert message in capsys.readouterr().err


def _max_relative_error(bank, index: int, coefficients: np.ndarray) -> float:
    rows, cols = np.nonzero(bank.base(index).valid[::4, ::4])
    t = np.linspace(0.0, float(camera_angles(bank, index, rows * 4, cols * 4).max()), 64)
    return float(np.abs(falloff(coefficients, t) / (1 - STRENGTH * t ** 2) - 1).max())


def test_flat_fields_replace_the_estimate_of_their_cameras(flat_rig):
    """Cameras 0 and 2 take their flat fields' curves, 1 and 3 are estimated (the flat fields pull their
    shared curve). Measured: fall-off within 0.2 % (flat fields) and 0.5 % (estimated) of the rendered one,
    log gains within 0.002 of the truth."""
    bank = ProjectionBank(flat_rig, GRID, (30.0,))
    plain = load_camchain(CALIB).scaled(0.5)
    groups = syn.load_or_render_sequence(plain, scenes.scene_config('near'), 3, syn.FIELD_PHOTOMETRIC)
    estimator = VignettingEstimator(bank, np.ones(3))
    truth = np.log([syn.FIELD_PHOTOMETRIC.gain(i) for i in range(4)])
    truth -= truth.mean(axis=0)
    for group in groups:
        fit = estimator.estimate(group.images)
        assert fit is not None
        errors = [_max_relative_error(bank, i, fit.coefficients[i]) for i in range(4)]
        assert max(errors[0], errors[2]) <= 0.004 and max(errors[1], errors[3]) <= 0.01, errors
        np.testing.assert_array_equal(fit.coefficients[[0, 2]], np.stack([estimator.flat_curves[i] for i in (0, 2)]))
        assert np.abs(fit.log_gains - truth).max() <= 0.005, fit.log_gains - truth


def test_every_camera_with_a_flat_field_still_fits_the_gains(tmp_path):
    plain = load_camchain(CALIB)
    rig = load_camchain(_camchain(tmp_path, {i: _true_flat(c) for i, c in enumerate(plain.cameras)})).scaled(0.5)
    groups = syn.load_or_render_sequence(plain.scaled(0.5), scenes.scene_config('near'), 1, syn.FIELD_PHOTOMETRIC)
    fit = VignettingEstimator(ProjectionBank(rig, GRID, (30.0,)), np.ones(3)).estimate(groups[0].images)
    assert fit is not None
    truth = np.log([syn.FIELD_PHOTOMETRIC.gain(i) for i in range(4)])
    assert np.abs(fit.log_gains - (truth - truth.mean(axis=0))).max() <= 0.005
    np.testing.assert_allclose(falloff(fit.coefficients, 1.0), 1 - STRENGTH, atol=0.01)


def _radial_ratios(bank, index, corrected, reference) -> np.ndarray:
    """Per channel and band of t (5 bands over the layer), the mean of `corrected` over `reference`,
    over the pixels neither dark nor saturated."""
    valid = bank.base(index).valid
    rows, cols = np.nonzero(valid)
    t = camera_angles(bank, index, rows, cols)
    a, b = corrected[rows, cols].astype(np.float64), reference[rows, cols].astype(np.float64)
    usable = ((b > 20) & (b < 235) & (a < 250)).all(axis=1)
    edges = np.quantile(t[usable], np.linspace(0, 1, 6))
    band = np.clip(np.searchsorted(edges, t[usable], side='right') - 1, 0, 4)
    return np.array([[a[usable][band == k, c].mean() / b[usable][band == k, c].mean() for c in range(3)]
                     for k in range(5)])


def test_corrected_layers_match_the_scene_without_falloff(flat_rig):
    """`correct` with flat fields on cameras 0 and 2: every camera's layer, gains and fall-off applied,
    is the fall-off-free render times one gain per channel (flat across the field of view within 0.5 %;
    measured 0.06-0.23 %), and that gain is the same for every camera within 1 %."""
    bank = ProjectionBank(flat_rig, GRID, (30.0,))
    plain = load_camchain(CALIB).scaled(0.5)
    config = scenes.scene_config('near')
    groups = syn.load_or_render_sequence(plain, config, 2, syn.FIELD_PHOTOMETRIC)
    references = syn.load_or_render_sequence(plain, config, 2, replace(syn.FIELD_PHOTOMETRIC, vignetting=0.0))
    estimator = StateEstimator(bank, FormationParams(vignetting='correct'))
    state = ExposureState(estimator)
    for group in groups:
        state.accept(estimator.exposure(group.images, group.index))
    layers = [bank.base(i) for i in range(4)]
    corrected = [layer.warp(image) for layer, image in zip(layers, groups[-1].images)]
    uncorrected = [image.copy() for image in corrected]
    apply_gains(corrected, state.gains, state.falloff_levels(layers))
    ratios = []
    for i in range(4):
        reference = layers[i].warp(references[-1].images[i])
        ratio = _radial_ratios(bank, i, corrected[i], reference)
        assert np.abs(ratio / ratio.mean(axis=0) - 1).max() <= 0.005, (i, ratio)
        raw = _radial_ratios(bank, i, uncorrected[i], reference)
        assert raw[-1].mean() / raw[0].mean() <= 0.9  # what the correction removed: the test can fail
        ratios.append(ratio.mean(axis=0) * syn.FIELD_PHOTOMETRIC.gain(i))
    ratios = np.array(ratios)
    assert np.abs(ratios / ratios.mean(axis=0) - 1).max() <= 0.01, ratios
