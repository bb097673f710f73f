"""The tear rule (core.formation.tear_rule): its step kernel against a numpy reference, steps
against ramps, and the image gradient it calls an edge."""
import numpy as np
import pytest

from openpano_ros.core.formation.tear_rule import TEAR_EDGE_GREY, image_gradient, step_pixels


def step_pixels_reference(ox, oy, usable, jump, both_sides):
    """numpy: the pixel before (and after) each neighbour step of (ox, oy) longer than `jump` and as
    much longer than the mean of the steps beside it (edge steps padded with themselves), where both
    pixels are usable."""
    offset, out = np.stack([ox, oy], axis=-1), np.zeros(usable.shape, bool)
    for axis in (0, 1):
        steps = np.diff(offset, axis=axis)
        n = steps.shape[axis]
        padded = np.pad(steps, [(1, 1) if a == axis else (0, 0) for a in range(3)], mode='edge')
        beside = 0.5 * (padded.take(range(n), axis=axis) + padded.take(range(2, n + 2), axis=axis))
        head = (slice(None, -1), slice(None)) if axis == 0 else (slice(None), slice(None, -1))
        tail = (slice(1, None), slice(None)) if axis == 0 else (slice(None), slice(1, None))
        step = (np.linalg.norm(steps, axis=-1) > jump) & (np.linalg.norm(steps - beside, axis=-1) > jump)
        step &= usable[head] & usable[tail]
        out[head] |= step
        if both_sides:
            out[tail] |= step
    return out


@pytest.mark.parametrize('both_sides', [True, False])
def test_step_pixels_match_the_numpy_reference(both_sides):
    rng = np.random.default_rng(11)
    ox, oy = (np.cumsum(rng.normal(0.0, 0.8, (40, 30)), axis=1).astype(np.float32) for _ in range(2))
    usable = rng.uniform(size=(40, 30)) > 0.2
    expected = step_pixels_reference(ox, oy, usable, 1.0, both_sides)
    assert 50 < expected.sum() < 0.9 * expected.size
    assert np.array_equal(step_pixels(ox, oy, usable, 1.0, both_sides), expected)


def test_step_pixels_flag_a_step_not_a_ramp():
    usable = np.ones((3, 12), bool)
    zero, ramp = np.zeros((3, 12), np.float32), np.tile(2.0 * np.arange(12, dtype=np.float32), (3, 1))
    assert not step_pixels(ramp, zero, usable, 1.0, True).any()  # 2 px per pixel everywhere
    step = zero.copy()
    step[:, 6:] = 3.0  # one 3 px step between columns 5 and 6
    flagged = step_pixels(zero, step, usable, 1.0, True)
    assert np.array_equal(np.nonzero(flagged[0])[0], [5, 6]) and flagged.sum() == 6
    before = step_pixels(zero, step, usable, 1.0, False)
    assert np.array_equal(np.nonzero(before[0])[0], [5]) and before.sum() == 3
    usable[:, 6] = False  # a pixel of the step not usable (an image edge there): no tear
    assert not step_pixels(zero, step, usable, 1.0, True).any()


def test_the_image_gradient_is_grey_levels_per_pixel():
    ramp = np.tile((np.arange(40) * 5.0).astype(np.uint8), (20, 1))  # 5 grey levels per pixel
    gradient = image_gradient(ramp)
    assert gradient.dtype == np.float32
    assert np.allclose(gradient[5:-5, 5:-5], 5.0)
    steep = np.tile((np.arange(28) * 9.0).astype(np.uint8), (20, 1))  # 9 grey levels per pixel
    assert (image_gradient(ramp)[5:-5, 5:-5] < TEAR_EDGE_GREY).all()
    assert (image_gradient(steep)[5:-5, 5:-5] >= TEAR_EDGE_GREY).all()
