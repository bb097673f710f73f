"""Rig poses (core.navigation.rig_poses): relative motion, constant-velocity prediction, the pose
track's interpolation, and the mounting of the rig on the flight controller's FLU body."""
import cv2
import numpy as np
import pytest

from openpano_ros.core.geometry.frames import quaternion_xyzw
from openpano_ros.core.navigation.rig_poses import FLU_FROM_BODY, Mounting, Pose, PoseTrack, mounting_from_setting


def turned(axis, degrees):
    return cv2.Rodrigues(np.asarray(axis, float) * np.radians(degrees))[0]


def steady(k):
    """A rig turning 2 degrees per step about a tilted axis while moving 0.1 m per step."""
    axis = np.array([0.2, 1.0, 0.1]) / np.linalg.norm([0.2, 1.0, 0.1])
    return Pose(turned(axis, 2.0 * k), np.array([0.1, 0.0, 0.05]) * k)


def test_relative_motion_takes_a_body_point_to_the_same_world_point():
    source, target = steady(0), Pose(turned([0, 1, 0], 30), np.array([1.0, -2.0, 0.5]))
    rotation, translation = target.relative_to(source)
    point = np.array([0.3, -0.4, 2.0])  # in the target body
    in_source = rotation @ point + translation
    world = target.R_world_body @ point + target.p_world_body
    assert np.allclose(source.R_world_body @ in_source + source.p_world_body, world)
    degrees, metres = target.motion_from(source)
    assert metres == pytest.approx(np.linalg.norm([1.0, -2.0, 0.5]))
    assert 29 < degrees < 31


@pytest.mark.parametrize('steps', [1.0, 2.5])
def test_extrapolation_continues_a_steady_motion(steps):
    predicted = steady(3).extrapolated(steady(2), steps)
    truth = steady(3 + steps)
    assert np.allclose(predicted.R_world_body, truth.R_world_body, atol=1e-9)
    assert np.allclose(predicted.p_world_body, truth.p_world_body, atol=1e-9)


def test_the_track_interpolates_between_poses_and_extrapolates_only_a_little():
    track = PoseTrack(max_extrapolation_s=0.2)
    assert track.at(0) is None
    for k in (0, 2, 1):  # out of order: kept in stamp order
        track.add(k * 100_000_000, steady(k))
    middle = track.at(150_000_000)
    degrees, metres = middle.motion_from(steady(1.5))
    assert degrees < 1e-6 and metres < 1e-9
    assert track.at(100_000_000) is not None and track.at(-1) is None
    ahead = track.at(350_000_000)  # 0.15 s past the last pose
    assert ahead.motion_from(steady(3.5))[0] < 1e-6
    assert track.at(500_000_000) is None  # 0.3 s past it: the track cannot tell


def test_the_default_mounting_looks_forward_along_the_flu_body():
    mounting = Mounting()
    yaw_90 = quaternion_xyzw(turned([0, 0, 1], 90))  # FLU body facing north in ENU
    pose = mounting.rig_pose(yaw_90, np.array([5.0, 0.0, 2.0]))
    forward, down = pose.R_world_body @ [0, 0, 1], pose.R_world_body @ [0, 1, 0]
    assert np.allclose(forward, [0, 1, 0]) and np.allclose(down, [0, 0, -1])
    assert np.allclose(pose.p_world_body, [5.0, 0.0, 2.0])
    lever = mounting_from_setting([0, 0, 0, 0.2, 0.0, -0.1], 'rig_mounting')
    assert np.allclose(lever.R_flu_body, FLU_FROM_BODY)
    assert np.allclose(lever.rig_pose(yaw_90, np.zeros(3)).p_world_body, [0.0, 0.2, -0.1])
    pitched = mounting_from_setting([0, 30, 0], 'rig_mounting')  # looking 30 degrees down
    assert np.allclose(pitched.R_flu_body @ [0, 0, 1], [np.cos(np.radians(30)), 0, -np.sin(np.radians(30))])


@pytest.mark.parametrize('values', [[0, 0], [0, 0, 0, 1], [0, float('nan'), 0]])
def test_a_nonsense_mounting_is_refused_naming_the_setting(values):
    with pytest.raises(ValueError, match='rig_mounting'):
        mounting_from_setting(values, 'rig_mounting')


def test_the_flu_pose_of_a_rig_pose_gives_that_rig_pose_back():
    mounting = mounting_from_setting([5, -20, 40, 0.2, 0.0, -0.1], 'rig_mounting')
    pose = steady(7)
    quaternion, position = mounting.flu_pose(pose)
    back = mounting.rig_pose(quaternion, position)
    assert np.allclose(back.R_world_body, pose.R_world_body) and np.allclose(back.p_world_body, pose.p_world_body)
    assert not np.allclose(position, pose.p_world_body)  # the lever arm moved the FLU body's origin
