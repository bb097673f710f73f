"""Close synthetic scenes (sim.scenes): their true depth in the overlap bands and their motion."""
import cv2
import numpy as np
import pytest

from openpano_ros import sim as syn
from openpano_ros.core.geometry.erp import ErpGrid, band_columns, scaled_px
from openpano_ros.evaluation.metrics import band_rows
from openpano_ros.sim import scenes

GRID = ErpGrid(640, 320)  # the grid of half_bank (test/conftest.py)


def band_depths(bank, depth, max_elevation_deg=60.0):
    """Per overlap, the true depth of the 72-px half-band within +-max_elevation_deg."""
    rows = band_rows(bank.grid, max_elevation_deg)
    half = scaled_px(72.0, bank.grid.width)
    return {o.index: depth[np.ix_(rows, band_columns(o.centre_column, half, bank.grid.width))]
            for o in bank.overlaps}


def sequence(rig, kind, n=1):
    return syn.load_or_render_sequence(rig, scenes.scene_config(kind), n, grid=GRID)


def test_indoor_room_bands_are_all_between_one_and_a_half_and_four_metres_with_furniture(half_rig, half_bank):
    group = sequence(half_rig, 'indoor')[0]
    for p, d in band_depths(half_bank, group.depth).items():
        assert np.isfinite(d).all(), p  # no sky indoors
        assert d.min() >= 1.3 and d.max() <= 4.3, p
        # furniture in front of the walls: the depth jumps by > 0.5 m between neighbouring columns
        assert (np.abs(np.diff(d, axis=1)) > 0.5).sum() >= 20, p
    assert group.erp.std() > 20


def test_low_flight_sees_the_ground_and_near_structures_in_every_band(half_rig, half_bank):
    config = scenes.scene_config('low_flight')
    group = sequence(half_rig, 'low_flight')[0]
    rays = half_bank.grid.rays()
    ground = np.where(rays[..., 1] > 1e-6, config.ground_depth / np.maximum(rays[..., 1], 1e-6), np.inf)
    assert config.ground_depth == scenes.FLIGHT_HEIGHT_M and np.all(group.depth <= ground * (1 + 1e-5))
    for p, d in band_depths(half_bank, group.depth).items():
        finite = d[np.isfinite(d)]
        assert (finite < 8.0).mean() > 0.45, p  # ground below and structures at 3.5-7 m
        assert (finite > 20.0).any(), p  # the far field beyond them


def test_poles_scene_has_thin_near_poles_before_a_far_background_in_every_band(half_rig, half_bank):
    group = sequence(half_rig, 'poles')[0]
    for p, d in band_depths(half_bank, group.depth).items():
        near = d < 3.2
        assert near.mean() > 0.05 and (d > 15.0).mean() > 0.1, p
        # thin structures: near pixels outside any near run 9 px wide (a horizontal opening keeps the boxes)
        wide = cv2.dilate(cv2.erode(near.astype(np.uint8), np.ones((1, 9), np.uint8)), np.ones((1, 9), np.uint8))
        thin = near & (wide == 0)
        assert thin.any(axis=1).sum() > 20, p


def test_moving_rig_translates_and_turns_so_the_band_depth_changes(half_rig, half_bank):
    groups = sequence(half_rig, 'moving', 6)
    first, last = groups[0].pose, groups[-1].pose
    assert np.linalg.norm(last.p_world_body - first.p_world_body) > 0.3
    yaw = np.degrees(np.arctan2(last.R_world_body[0, 2], last.R_world_body[2, 2]))
    assert abs(yaw) > 8.0
    # the walls and furniture (floor and ceiling depths depend on the elevation only)
    before, after = band_depths(half_bank, groups[0].depth, 20.0), band_depths(half_bank, groups[-1].depth, 20.0)
    for p in before:
        change = np.abs(1 / after[p] - 1 / before[p])
        assert np.median(change) > 0.01, p


def test_field_scene_motions_are_unchanged_and_close_kinds_have_their_own():
    assert syn.scene_motion('near') == {} and syn.scene_motion('sphere') == {'speed': 0.0}
    for kind in syn.CLOSE_SCENE_KINDS:
        poses = syn.trajectory(3, 20.0, 0, **syn.scene_motion(kind))
        speed = np.linalg.norm(poses[2].p_world_body - poses[1].p_world_body) * 20.0
        assert speed == pytest.approx(scenes.MOTIONS[kind]['speed'], rel=1e-3)
    with pytest.raises(ValueError, match='close scene kind'):
        scenes.build(syn.SceneConfig(kind='near'), np.random.default_rng(0))
