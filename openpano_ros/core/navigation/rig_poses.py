"""The rig's pose per group (ROS-free): the body frame B of core.geometry.rig in a world frame, the
motion between two groups, its constant-velocity prediction, and poses of the flight controller's
FLU body (nav_bridge's `/pano/nav/pose`) turned into rig poses through the rig's mounting.
"""
from __future__ import annotations

from bisect import bisect_left
from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np

from openpano_ros.core.geometry.frames import quaternion_matrix, quaternion_xyzw
from openpano_ros.core.navigation.enu_frames import euler_to_quat
from openpano_ros.core.navigation.pose_association import OK, GroupNav, slerp

# B (x right, y down, z forward) in the FLU body of a rig mounted looking forward: B's axes as columns
FLU_FROM_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class Pose:
    """Body pose in the world: X_world = R_world_body @ X_body + p_world_body."""

    R_world_body: np.ndarray = field(default_factory=lambda: np.eye(3))
    p_world_body: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def relative_to(self, source: Pose) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) taking points of this pose's body frame into `source`'s: X_source = R @ X + t."""
        rotation = source.R_world_body.T @ self.R_world_body
        return rotation, source.R_world_body.T @ (self.p_world_body - source.p_world_body)

    def motion_from(self, source: Pose) -> tuple[float, float]:
        """(rotation in degrees, translation in metres) from `source` to this pose."""
        rotation, translation = self.relative_to(source)
        angle = np.degrees(np.linalg.norm(cv2.Rodrigues(rotation)[0]))
        return float(angle), float(np.linalg.norm(translation))

    def extrapolated(self, previous: Pose, steps: float) -> Pose:
        """The pose moved on by `steps` times the motion from `previous` (constant velocity, body frame)."""
        rotation, translation = previous.relative_to(self)  # previous body -> this body
        step = cv2.Rodrigues(rotation.T)[0] * steps  # this body -> next body, per step
        turned = self.R_world_body @ cv2.Rodrigues(step)[0]
        return Pose(turned, self.p_world_body - steps * self.R_world_body @ translation)


@dataclass(frozen=True)
class Mounting:
    """The rig's body frame B in the flight controller's FLU body: X_flu = R_flu_body @ X_B + t_flu_body."""

    R_flu_body: np.ndarray = field(default_factory=lambda: FLU_FROM_BODY.copy())
    t_flu_body: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def rig_pose(self, q_world_flu_xyzw: np.ndarray, p_world_flu: np.ndarray) -> Pose:
        """The rig's pose from the FLU body's (orientation quaternion x, y, z, w and position)."""
        r_world_flu = quaternion_matrix(q_world_flu_xyzw)
        return Pose(r_world_flu @ self.R_flu_body, np.asarray(p_world_flu, float) + r_world_flu @ self.t_flu_body)

    def flu_pose(self, rig_pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """The FLU body's (quaternion x, y, z, w, position) of a rig pose: `rig_pose`'s inverse."""
        r_world_flu = rig_pose.R_world_body @ self.R_flu_body.T
        return quaternion_xyzw(r_world_flu), rig_pose.p_world_body - r_world_flu @ self.t_flu_body


def mounting_from_setting(values: list[float], where: str) -> Mounting:
    """A `Mounting` from [roll, pitch, yaw] degrees of B against its forward-looking mount (the
    FLU_FROM_BODY axes) and optionally [x, y, z] metres of B's origin in FLU; ValueError naming `where`."""
    if len(values) not in (3, 6) or not np.all(np.isfinite(values)):
        raise ValueError(f'{where}: expected [roll, pitch, yaw] degrees and optionally [x, y, z] metres, '
                         f'got {values!r}')
    turn = quaternion_matrix(euler_to_quat(*np.radians(values[:3])))  # yaw about z, pitch about y, roll about x
    return Mounting(turn @ FLU_FROM_BODY, np.asarray(values[3:6] if len(values) == 6 else [0.0] * 3, float))


def usable_nav_pose(position: np.ndarray, quaternion_xyzw: np.ndarray) -> bool:
    """A navigation pose that can be used: finite, with a unit orientation quaternion (within 1 %)."""
    return bool(np.all(np.isfinite(position)) and np.all(np.isfinite(quaternion_xyzw))
                and abs(np.linalg.norm(quaternion_xyzw) - 1.0) < 0.01)


def rig_pose_of(nav: GroupNav, mounting: Mounting) -> Pose | None:
    """The rig's pose of a group's associated navigation (None unless its status is ok)."""
    if nav.status != OK:
        return None
    return mounting.rig_pose(np.asarray(nav.orientation, float), np.asarray(nav.position, float))


class PoseTrack:
    """The last `size` stamped rig poses (None: all, e.g. a whole recording's); the pose at a stamp
    interpolated between them (SLERP and linear), or extrapolated from the last two by at most
    `max_extrapolation_s`."""

    def __init__(self, size: int | None = 64, max_extrapolation_s: float = 0.2,
                 poses: Iterable[tuple[int, Pose]] = ()) -> None:
        self.size, self.max_extrapolation_s = size, max_extrapolation_s
        self._track = self._ordered(poses)

    def _ordered(self, poses: Iterable[tuple[int, Pose]]) -> tuple[list[int], list[Pose]]:
        kept = sorted(poses, key=lambda sp: sp[0])
        kept = kept[-self.size:] if self.size else kept
        return [s for s, _ in kept], [p for _, p in kept]

    def add(self, stamp_ns: int, pose: Pose) -> None:
        """Add a pose; one older than the newest is inserted in stamp order, one at a known stamp replaces it."""
        stamps, poses = self._track
        self._track = self._ordered([(s, p) for s, p in zip(stamps, poses) if s != stamp_ns] + [(stamp_ns, pose)])

    def at(self, stamp_ns: int) -> Pose | None:
        """The pose at `stamp_ns`, or None where the track cannot tell."""
        stamps, poses = self._track  # `add` replaces it whole: one snapshot for a reader on another thread
        if not stamps:
            return None
        k = bisect_left(stamps, stamp_ns)
        if k < len(stamps) and stamps[k] == stamp_ns:
            return poses[k]
        if 0 < k < len(stamps):
            return _between(poses[k - 1], poses[k], (stamp_ns - stamps[k - 1]) / (stamps[k] - stamps[k - 1]))
        if k == len(stamps) and len(stamps) >= 2 and (stamp_ns - stamps[-1]) * 1e-9 <= self.max_extrapolation_s:
            return poses[-1].extrapolated(poses[-2], (stamp_ns - stamps[-1]) / (stamps[-1] - stamps[-2]))
        return None


def _between(p0: Pose, p1: Pose, fraction: float) -> Pose:
    q = slerp(quaternion_xyzw(p0.R_world_body), quaternion_xyzw(p1.R_world_body), fraction)
    return Pose(quaternion_matrix(q), (1 - fraction) * p0.p_world_body + fraction * p1.p_world_body)
