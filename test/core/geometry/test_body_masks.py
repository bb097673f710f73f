"""The body mask maker (core.geometry.body_masks) on the synthetic rig-body scene (sim.rig_body):
the rig's plate, arm, landing gear and propeller painted over low_flight, per-frame exposure and noise."""

import numpy as np
import pytest
from support.paths import REPO

from openpano_ros.core.geometry.body_masks import StillRecording, field_of_view, find_body
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.sim import body_view, rig_body_sequence

RIGS = {'built-in': REPO / 'calib' / 'openpano_rig.yaml',
        'omni_radtan': REPO / 'docs' / 'rigs' / 'omni_radtan_1280x720.yaml'}
PAIRS = 8


def camera_pairs(sequence, index):
    images = [group.images[index] for group in sequence.groups]
    return list(zip(images[0::2], images[1::2]))


def scores(found: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    """Share of the body found, and share of the other pixels of the field of view masked."""
    return float((found & truth).sum() / truth.sum()), float((found & ~truth & valid).sum() / (valid & ~truth).sum())


@pytest.mark.parametrize('name', list(RIGS))
def test_finds_the_body_with_few_false_positives(name):
    rig = load_camchain(RIGS[name], log_warnings=False).scaled(0.25)
    sequence = rig_body_sequence(rig, 'low_flight', pairs=PAIRS)
    for i, cam in enumerate(rig.cameras):
        valid, truth = field_of_view(cam), sequence.truth[i]
        assert 0.05 < truth.sum() / valid.sum() < 0.3, cam.name  # the body is in view, not the whole view
        found = find_body(camera_pairs(sequence, i), valid)
        detected, false_positive = scores(found.body, truth, valid)
        assert detected >= 0.9 and false_positive <= 0.01, (name, cam.name, detected, false_positive)
        assert found.share == pytest.approx(found.body.sum() / valid.sum())
        assert found.changing > 0.7


def test_a_still_recording_is_refused():
    rig = load_camchain(RIGS['built-in']).scaled(0.25)
    sequence = rig_body_sequence(rig, 'low_flight', pairs=PAIRS, still=True)
    with pytest.raises(StillRecording, match='does not move enough'):
        find_body(camera_pairs(sequence, 0), field_of_view(rig.cameras[0]))


def test_the_body_is_deterministic_and_differs_per_camera():
    rig = load_camchain(RIGS['built-in']).scaled(0.25)
    views = [body_view(cam, 0, i) for i, cam in enumerate(rig.cameras)]
    again = body_view(rig.cameras[1], 0, 1)
    assert np.array_equal(again.truth, views[1].truth) and np.array_equal(again.colour, views[1].colour)
    assert not np.array_equal(views[0].truth, views[1].truth)


def test_too_few_pairs_are_refused():
    image = np.zeros((40, 50, 3), np.uint8)
    with pytest.raises(ValueError, match='at least 6 pairs'):
        find_body([(image, image)] * 2)
