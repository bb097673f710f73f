"""The guards of the depth estimate (core.formation.estimate.depth.estimator): the tear guard of the
settled maps (DepthParams.tear_guard: a step of the inverse depth that would tear a layer where its
image is flat is filled out as a membrane; where the image has edges it stays) and the calibration check
(DepthParams.calibration_tolerance_deg: an overlap whose matches leave the epipolar lines keeps its
radius)."""
from dataclasses import replace

import cv2
import numpy as np
import pytest

from openpano_ros import sim as syn
from openpano_ros.core.formation.estimate.depth.estimator import DepthEstimator
from openpano_ros.core.formation.estimate.depth.geometry import GreyViews
from openpano_ros.core.formation.estimate.depth.numerics import DepthParams, OverlapDepth, membrane_fill
from openpano_ros.core.formation.estimate.depth.results import DepthResult
from openpano_ros.core.formation.methods.depth import DepthFormation, depth_range, paste_patches
from openpano_ros.core.formation.render.overlap_bands import compose_layer
from openpano_ros.core.geometry.erp import band_columns, scaled_px
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.evaluation.metrics.alignment import band_rows
from openpano_ros.evaluation.metrics.tears import layer_tears
from openpano_ros.sim import scenes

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


def flat_images(rig) -> list[np.ndarray]:
    """A uniform grey image per camera: no edge anywhere, so every step of a map tears."""
    return [np.full((cam.height, cam.width, 3), 128, np.uint8) for cam in rig.cameras]


def settled_map(estimator, overlap, images) -> np.ndarray:
    depths, _ = estimator.settled({overlap.index: stepped(estimator, overlap)}, {}, GreyViews(images))
    return depths[overlap.index].inverse_depth


def test_a_step_on_flat_images_is_smoothed_until_the_layers_hardly_tear(half_rig, estimator):
    flat = flat_images(half_rig)
    overlap = estimator.overlaps[0]
    views = GreyViews(flat)
    torn_before, _ = estimator._torn(views, overlap, stepped(estimator, overlap).inverse_depth)
    guarded = settled_map(estimator, overlap, flat)
    torn_after, _ = estimator._torn(views, overlap, guarded)
    assert torn_before.sum() > 500  # both edges of the plate, every row
    assert torn_after.sum() == 0  # the Gaussian blur pasted into the same pixels left 16 of 1280, a step of 0.23
    assert largest_step(guarded) < 0.1 * (NEAR - FAR)


def test_the_guards_later_passes_fill_a_wider_region(half_rig, half_bank):
    """From pass `tear_fill_wide_after` on the fill reaches `tear_fill_wide_px` (24 px at 1280 columns:
    12 on this 640-wide grid) instead of `tear_fill_px` (2 output px) from a tear: next to a step on
    flat images the guard changes columns up to that far from the plate's edges (measured: 12.5
    columns; 5.5 without the wide passes, whose fills spread from pass to pass)."""
    flat = flat_images(half_rig)

    def farthest_change(wide_after: int) -> float:
        params = DepthParams(tear_fill_wide_px=24.0, tear_fill_wide_after=wide_after)
        guard = DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank), params)
        overlap = guard.overlaps[0]
        original = stepped(guard, overlap).inverse_depth
        changed = np.flatnonzero((settled_map(guard, overlap, flat) != original).any(axis=0))
        middle = np.flatnonzero(np.diff(original[0])) + 0.5  # between the columns of the plate's two steps
        return float(np.abs(changed[:, None] - middle[None, :]).min(axis=1).max())

    narrow, wide = farthest_change(99), farthest_change(0)
    assert wide == pytest.approx(12.0, abs=1.0)
    assert narrow < wide - 3


def test_a_smooth_map_joined_to_the_base_by_the_raised_cosine_is_no_tear(half_rig, estimator):
    """A near plate over the whole band: the band's ends ramp its layer to the 30 m base by tens of
    source pixels near the poles. A ramp, not a step: the guard finds nothing to fill (it used to
    mark, and refill in every pass, hundreds of pixels there that the layer does not tear)."""
    flat = GreyViews(flat_images(half_rig))
    for overlap in estimator.overlaps:
        plate = np.full(estimator.output_band(overlap).coarse_rays.shape[:2], NEAR, np.float32)
        assert estimator._torn(flat, overlap, plate)[0].sum() == 0


def test_the_guard_finds_the_rows_the_tear_measure_counts_in_the_layer(half_rig, half_bank, estimator):
    """A step whose height grows over the rows (0.7-1.3 x 0.035 1/m): about half of its source steps
    exceed the tear rule's pixel, some by less than the projection table's 0.02-0.04 px. The guard
    tests the points the patch projects, as the layer's fixed-point table holds them, so it finds
    tears in exactly the rows the tear measure counts in the pasted layer (with the table's
    points it missed 8 rows and found 4 the layer does not tear). The overlaps are cam0's: the
    body origin, its layer does not move with the depth, so every tear is the other camera's."""
    flat = flat_images(half_rig)
    rows = band_rows(half_bank.grid, 60.0)
    for overlap in (o for o in estimator.overlaps if 0 in (o.left, o.right)):
        band, camera = estimator.output_band(overlap), overlap.left or overlap.right
        inverse = np.full(band.coarse_rays.shape[:2], FAR, np.float32)
        inverse[:, inverse.shape[1] // 2:] += 0.035 * np.linspace(0.7, 1.3, inverse.shape[0], dtype=np.float32)[:, None]
        layer = paste_patches(compose_layer(half_bank, camera, {}), [estimator.patch(overlap, camera, inverse)])
        columns = band_columns(overlap.centre_column, scaled_px(72.0, half_bank.grid.width), half_bank.grid.width)
        measured = rows[layer_tears(layer, half_bank.base(camera), flat[camera], rows, columns)[0].any(axis=1)]
        torn, _ = estimator._torn(GreyViews(flat), overlap, inverse)
        guard_rows = np.clip(np.rint(band.upsample[1][rows, 0]).astype(int), 0, torn.shape[0] - 1)
        guarded = rows[torn[guard_rows].any(axis=1)]
        assert 0.2 * len(rows) < len(measured) < 0.8 * len(rows)
        assert np.array_equal(guarded, measured)


def test_the_guards_later_passes_test_only_the_rows_its_fills_reach(half_rig, estimator, monkeypatch):
    """A plate over 40 of the band's rows on flat images: after the first pass the guard tests only
    the rows around what it filled, and ends with the map it makes testing every row every pass."""
    flat = GreyViews(flat_images(half_rig))
    overlap = estimator.overlaps[1]
    plate = np.full(estimator.output_band(overlap).coarse_rays.shape[:2], FAR, np.float32)
    plate[100:140, plate.shape[1] // 3: 2 * plate.shape[1] // 3] = NEAR
    tested = []
    torn = DepthEstimator._torn

    def recorded(self, views, band_overlap, inverse_depth, rows=None):
        tested.append(rows)
        return torn(self, views, band_overlap, inverse_depth, rows)

    monkeypatch.setattr(DepthEstimator, '_torn', recorded)
    windowed = estimator.without_tears(flat, overlap, plate)
    monkeypatch.setattr(DepthEstimator, '_torn', lambda self, views, o, inverse_depth, rows=None:
                        torn(self, views, o, inverse_depth))
    everywhere = estimator.without_tears(flat, overlap, plate)
    assert tested[0] == (0, len(plate)) and len(tested) > 2
    assert all(first > 60 and stop < 180 for first, stop in tested[1:])
    assert np.array_equal(windowed, everywhere) and not np.array_equal(windowed, plate)


def test_a_membrane_fill_spreads_a_step_over_its_region_and_leaves_the_rest():
    values = np.zeros((20, 40), np.float32)
    values[:, 20:] = 9.0  # one step of 9 between columns 19 and 20
    region = np.zeros(values.shape, bool)
    region[:, 14:26] = True  # six columns on each side of the step
    filled = membrane_fill(values, region)
    assert np.array_equal(filled[~region], values[~region])
    steps = np.abs(np.diff(filled, axis=1))
    assert steps.max() < 9.0 / 12 * 1.3  # about even over the 13 steps from column 13 to 26
    assert steps[:, 12:14].max() > 0.3 and steps[:, 25:27].max() > 0.3  # spread out to the region's border
    assert np.allclose(filled[:, 19:21].mean(), 4.5, atol=0.1)
    assert np.array_equal(membrane_fill(values, np.zeros(values.shape, bool)), values)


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
    flat = flat_images(half_rig)
    overlap = unguarded.overlaps[0]
    assert np.array_equal(settled_map(unguarded, overlap, flat), stepped(unguarded, overlap).inverse_depth)


def test_where_no_depth_explains_both_images_a_step_is_filled_too(half_rig, estimator):
    """Each camera shows its own smooth (flat by the tear rule) pattern, so the map's photometric
    cost is high at every depth: nothing the images confirm is lost, and the step goes."""
    rng = np.random.default_rng(5)
    images = []
    for cam in half_rig.cameras:  # +-15 grey levels over ~4 px: under the tear rule's 8 levels per px
        noise = cv2.GaussianBlur(rng.normal(0, 1, (cam.height, cam.width)).astype(np.float32), (0, 0), 4)
        images.append(np.repeat((128 + 15 * noise / noise.std()).clip(0, 255).astype(np.uint8)[..., None], 3, 2))
    views, overlap = GreyViews(images), estimator.overlaps[0]
    before = estimator._torn(views, overlap, stepped(estimator, overlap).inverse_depth)[0].sum()
    after = estimator._torn(views, overlap, settled_map(estimator, overlap, images))[0].sum()
    assert before > 1000  # both edges of the plate, nearly every row
    assert after < 0.05 * before


@pytest.mark.parametrize('degrees, calibrated', [(0.0, True), (2.0, False)])
def test_an_overlap_keeps_its_radius_where_the_matches_leave_the_epipolar_lines(half_rig, half_bank, degrees,
                                                                               calibrated):
    """The true rig's near images measured with every camera of the camchain turned `degrees`: at 2°
    the confident matches lie 2-5 flow-grid px off their epipolar lines (0.03-0.10 px untouched), so
    the estimate is the fallback radius, and the formation composes that overlap's radius band again."""
    group = syn.load_or_render_sequence(half_rig, scenes.scene_config('near'), 1, syn.FIELD_PHOTOMETRIC,
                                        grid=half_bank.grid)[0]
    rig = half_rig.rotations_perturbed(degrees, seed=1) if degrees else half_rig
    bank = ProjectionBank(rig, half_bank.grid) if degrees else half_bank
    estimator = DepthEstimator(rig, bank.grid, bank.overlaps, depth_range(bank))
    overlap = estimator.overlaps[0]
    depth = estimator.measure(group.images, overlap, 3.0)
    assert depth.calibrated is calibrated
    assert (depth.across_px > estimator.params.calibration_tolerance_deg * estimator.flow_grid.px_per_degree) is (
        not calibrated)
    if not calibrated:
        assert np.all(depth.inverse_depth == np.float32(1 / 3.0)) and not depth.confidence.any()
        formation = DepthFormation(bank)
        depths, patches = estimator.settled({overlap.index: depth}, {}, GreyViews(group.images))
        assert not patches
        formation.accept(DepthResult(0, depths, patches), 1)
        assert formation.off_calibration[overlap.index] == 1 and overlap.index not in formation.depths
