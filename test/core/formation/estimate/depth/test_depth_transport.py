"""The band depth carried with the rig's pose (core.formation.estimate.depth transport) against the
synthetic scenes' true depth: world-fixed scenes move with the pose, parts that ride with the rig stay."""
import pickle

import numpy as np
import pytest

from openpano_ros import sim as syn
from openpano_ros.core.formation.estimate.depth.estimator import DepthEstimator
from openpano_ros.core.formation.estimate.depth.geometry import GreyViews
from openpano_ros.core.formation.estimate.depth.jobs import DepthJob, TransportJob
from openpano_ros.core.formation.estimate.depth.results import DepthResult, TransportResult
from openpano_ros.core.formation.methods.depth import DepthFormation, depth_range
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.core.pipeline.scheduler import Group, ScheduledStitcher
from openpano_ros.evaluation.metrics import frame_summary, true_overlap_misalignment
from openpano_ros.evaluation.references import true_inverse_depth, true_measurements
from openpano_ros.sim import scenes

GRID = ErpGrid(640, 320)  # the grid of half_bank (test/conftest.py)
LATER = 3  # the later group of each pair


@pytest.fixture(scope='module')
def estimator(half_bank):
    return DepthEstimator(half_bank.rig, half_bank.grid, half_bank.overlaps, depth_range(half_bank))


def pair(rig, kind):
    groups = syn.load_or_render_sequence(rig, scenes.scene_config(kind), LATER + 1, syn.Photometric(), grid=GRID)
    return groups[0], groups[LATER]


def band_truth(estimator, group):
    """Per overlap the true inverse depth on the flow-grid band (the flow grid is the output grid here)."""
    truth = true_inverse_depth(group.depth, estimator.depth_range)
    return {o.index: truth[:, estimator.output_band(o).coarse_columns] for o in estimator.overlaps}


def relative(a, b):
    return np.abs(a - b) / b


def test_a_world_fixed_scene_moves_with_the_pose(half_rig, estimator):
    earlier, later = pair(half_rig, 'moving')  # translation and yaw: ~0.2 m and ~7 degrees apart
    degrees, metres = later.pose.motion_from(earlier.pose)
    assert degrees > 3 and metres > 0.1
    before, after = band_truth(estimator, earlier), band_truth(estimator, later)
    for overlap in estimator.overlaps:
        moved = estimator.transported(overlap, before[overlap.index], *later.pose.relative_to(earlier.pose))
        stale = relative(before[overlap.index], after[overlap.index])
        error = relative(moved, after[overlap.index])
        changed = stale > 0.02
        assert changed.mean() > 0.03, overlap.index
        assert np.median(error[changed]) <= 0.01, (overlap.index, np.median(error[changed]))
        assert np.percentile(error, 95) <= 0.2 * np.percentile(stale, 95), overlap.index


def test_the_per_pixel_choice_keeps_what_rides_with_the_rig_and_moves_the_rest(half_rig, estimator):
    """`near`'s obstacles follow the body, its background does not: the pose alone moves the
    obstacles wrongly, the choice on the later group's images keeps them."""
    earlier, later = pair(half_rig, 'near')
    before, after = band_truth(estimator, earlier), band_truth(estimator, later)
    views = GreyViews(later.images)
    worst_moved, worst_carried = [], []  # per overlap
    for overlap in estimator.overlaps:
        s, truth = before[overlap.index], after[overlap.index]
        moved = estimator.transported(overlap, s, *later.pose.relative_to(earlier.pose))
        carried = estimator.carried(views, overlap, s, earlier.pose, later.pose)
        worst_moved.append(np.mean(relative(moved, truth) > 0.1))
        worst_carried.append(np.mean(relative(carried, truth) > 0.1))
    assert max(worst_moved) > 0.03  # share of pixels off by over 10 %: obstacles moved against the background
    assert max(worst_carried) <= 0.2 * max(worst_moved), (worst_carried, worst_moved)


def test_no_pose_or_a_still_rig_asks_for_no_transport(half_bank):
    formation = DepthFormation(half_bank)
    images = [np.zeros((c.height, c.width, 3), np.uint8) for c in half_bank.rig.cameras]
    formation.accept(DepthJob(formation.depth, 0, tuple(images), (0, 1, 2, 3), pose=Pose())(), 1)
    assert formation.transport_job(Group(0, images, index=1)) is None  # no pose
    assert formation.transport_job(Group(0, images, index=2, pose=Pose())) is None  # no motion to extrapolate yet
    assert formation.transport_job(Group(0, images, index=3, pose=Pose())) is None  # not moved


def test_an_accepted_transport_aligns_the_later_group_and_a_stale_one_is_dropped(half_rig, half_bank):
    earlier, later = pair(half_rig, 'moving')
    scene = syn.SyntheticScene(scenes.scene_config('moving'))
    formation = DepthFormation(half_bank)
    measured = true_measurements(formation.depth, true_inverse_depth(earlier.depth, formation.depth.depth_range))
    depths, patches = formation.depth.settled(measured, {})
    formation.accept(DepthResult(0, depths, patches, pose=earlier.pose), 1)
    stale = frame_summary(true_overlap_misalignment(half_bank, formation.layers, scene, later.pose))[1]
    # the group before at the same pose (it asks for none: nothing to extrapolate from), then this one
    assert formation.transport_job(Group(0, later.images, index=LATER - 1, pose=later.pose)) is None
    job = formation.transport_job(Group(0, later.images, index=LATER, pose=later.pose))
    assert isinstance(job, TransportJob) and job.portable
    result = pickle.loads(pickle.dumps(job))()
    assert isinstance(result, TransportResult) and result.based_on == dict.fromkeys(range(4), 0)
    newer = DepthFormation(half_bank)  # the same transport after a newer estimate was accepted: not pasted
    newer.accept(DepthResult(2, depths, patches, pose=earlier.pose), 3)
    before = [layer.map1.copy() for layer in newer.layers]
    newer.accept(result, 4)
    assert all(np.array_equal(b, layer.map1) for b, layer in zip(before, newer.layers))
    assert newer.transports == dict.fromkeys(range(4), 0)
    formation.accept(result, LATER + 1)
    assert formation.transports == dict.fromkeys(range(4), 1) and formation._transport_lag == 1
    carried = frame_summary(true_overlap_misalignment(half_bank, formation.layers, scene, later.pose))[1]
    assert stale > 0.5 and carried <= 0.2 * stale, (stale, carried)


def test_transport_jobs_run_beside_exposure_jobs_in_the_state_lane(half_rig, half_bank):
    earlier, later = pair(half_rig, 'moving')
    formation = DepthFormation(half_bank)
    stitcher = ScheduledStitcher(formation, radius_every=1, exposure_every=1)
    try:
        for group in (earlier, earlier, later, later):  # the third asks for a transport, the fourth accepts it
            stitcher.process(Group(group.stamp_ns, group.images, pose=group.pose))
            stitcher.wait_for_jobs()
        accepted = stitcher.counters.accepted_by_kind
        assert accepted['depth'] >= 1 and accepted['transport'] >= 1 and accepted['exposure'] >= 2
        assert sum(formation.transports.values()) >= 1
    finally:
        stitcher.close()
