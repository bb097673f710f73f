"""The tear guard of the settled depth maps (DepthEstimator.settled, DepthParams.tear_guard): a step
of the inverse depth that would tear a layer where its image is flat is smoothed out; where the
image has edges it stays."""
from dataclasses import replace

import numpy as np
import pytest

from openpano_ros.core.formation.estimate.depth.estimator import DepthEstimator
from openpano_ros.core.formation.estimate.depth.geometry import GreyViews
from openpano_ros.core.formation.estimate.depth.kernels import step_pixels
from openpano_ros.core.formation.estimate.depth.numerics import DepthParams, OverlapDepth
from openpano_ros.core.formation.methods.depth import depth_range

NEAR, FAR = 1 / 1.5, 1 / 30.0  # inverse depths (1/m): a near plate on the base layer's sphere


@pytest.fixture(scope='module')
def estimator(half_bank):
    return DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank))


def stepped(estimator, overlap) -> OverlapDepth:
    """A map of the overlap's flow-grid band: the near plate over its middle third, far beside it."""
    shape = estimator.output_band(overlap).coarse_rays.shape[:2]
    inverse = np.full(shape, FAR, np.float32)
    inverse[:, shape[1] // 3: 2 * shape[1] // 3] = NEAR
    return OverlapDepth(inverse, np.ones(shape, np.float32), np.zeros(shape, np.float32))


def largest_step(inverse_depth: np.ndarray) -> float:
    return float(np.abs(np.diff(inverse_depth, axis=1)).max())


def settled_map(estimator, overlap, images) -> np.ndarray:
    depths, _ = estimator.settled({overlap.index: stepped(estimator, overlap)}, {}, GreyViews(images))
    return depths[overlap.index].inverse_depth


def test_a_step_on_flat_images_is_smoothed_until_the_layers_hardly_tear(half_rig, estimator):
    flat = [np.full((cam.height, cam.width, 3), 128, np.uint8) for cam in half_rig.cameras]
    overlap = estimator.overlaps[0]
    views = GreyViews(flat)
    torn_before, _ = estimator._torn(views, overlap, stepped(estimator, overlap).inverse_depth)
    guarded = settled_map(estimator, overlap, flat)
    torn_after, _ = estimator._torn(views, overlap, guarded)
    assert torn_before.sum() > 500  # both edges of the plate, every row
    assert torn_after.sum() < 0.05 * torn_before.sum()
    assert largest_step(guarded) < 0.25 * (NEAR - FAR)


def test_a_step_where_the_images_have_edges_stays(half_rig, estimator):
    rng = np.random.default_rng(3)
    textured = [rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8) for cam in half_rig.cameras]
    overlap = estimator.overlaps[1]
    guarded = settled_map(estimator, overlap, textured)
    original = stepped(estimator, overlap).inverse_depth
    assert np.mean(guarded != original) < 0.02
    assert largest_step(guarded) == pytest.approx(NEAR - FAR, rel=1e-6)


def test_without_the_guard_the_step_stays_on_flat_images(half_rig, half_bank):
    unguarded = DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank),
                               replace(DepthParams(), tear_guard=0))
    flat = [np.full((cam.height, cam.width, 3), 128, np.uint8) for cam in half_rig.cameras]
    overlap = unguarded.overlaps[0]
    assert np.array_equal(settled_map(unguarded, overlap, flat), stepped(unguarded, overlap).inverse_depth)


def test_step_pixels_flag_a_step_not_a_ramp():
    usable = np.ones((3, 12), bool)
    zero, ramp = np.zeros((3, 12), np.float32), np.tile(2.0 * np.arange(12, dtype=np.float32), (3, 1))
    assert not step_pixels(ramp, zero, usable, 1.0).any()  # 2 px per pixel everywhere
    step = zero.copy()
    step[:, 6:] = 3.0  # one 3 px step between columns 5 and 6
    flagged = step_pixels(zero, step, usable, 1.0)
    assert np.array_equal(np.nonzero(flagged[0])[0], [5, 6]) and flagged.sum() == 6
    usable[:, 6] = False  # a pixel of the step not usable (an image edge there): no tear
    assert not step_pixels(zero, step, usable, 1.0).any()
