"""The rig's pose per group (ROS-free): the body frame B of core.geometry.rig in a world frame, the
motion between two groups, its constant-velocity prediction, and poses of the flight controller's
FLU body (nav_bridge's `/pano/nav/pose`) turned into rig poses through the rig's mounting.
"""
from __future__ import annotations

from collections import deque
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
        """This pose moved on by `steps` times the motion from `previous` (constant velocity, body frame)."""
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


def rig_pose_of(nav: GroupNav, mounting: Mounting) -> Pose | None:
    """The rig's pose of a group's associated navigation (None unless its status is ok)."""
    if nav.status != OK:
        return None
    return mounting.rig_pose(np.asarray(nav.orientation, float), np.asarray(nav.position, float))


class PoseTrack:
    """The last `size` stamped rig poses; the pose at a stamp interpolated between them (SLERP and
    linear), or extrapolated from the last two by at most `max_extrapolation_s`."""

    def __init__(self, size: int = 64, max_extrapolation_s: float = 0.2) -> None:
        self._poses: deque[tuple[int, Pose]] = deque(maxlen=size)
        self.max_extrapolation_s = max_extrapolation_s

    def add(self, stamp_ns: int, pose: Pose) -> None:
        """Add a pose; one older than the newest is inserted in stamp order, one at a known stamp replaces it."""
        poses = [(s, p) for s, p in self._poses if s != stamp_ns] + [(stamp_ns, pose)]
        self._poses = deque(sorted(poses, key=lambda sp: sp[0]), maxlen=self._poses.maxlen)

    def at(self, stamp_ns: int) -> Pose | None:
        """The pose at `stamp_ns`, or None where the track cannot tell."""
        poses = self._poses  # `add` replaces it whole: one snapshot for a reader on another thread
        stamps = [s for s, _ in poses]
        if not stamps:
            return None
        k = int(np.searchsorted(stamps, stamp_ns))
        if k < len(stamps) and stamps[k] == stamp_ns:
            return poses[k][1]
        if 0 < k < len(stamps):
            (s0, p0), (s1, p1) = poses[k - 1], poses[k]
            return _between(p0, p1, (stamp_ns - s0) / (s1 - s0))
        if k == len(stamps) and len(stamps) >= 2 and (stamp_ns - stamps[-1]) * 1e-9 <= self.max_extrapolation_s:
            (s0, p0), (s1, p1) = poses[-2], poses[-1]
            return p1.extrapolated(p0, (stamp_ns - s1) / (s1 - s0))
        return None


def _between(p0: Pose, p1: Pose, fraction: float) -> Pose:
    q = slerp(quaternion_xyzw(p0.R_world_body), quaternion_xyzw(p1.R_world_body), fraction)
    return Pose(quaternion_matrix(q), (1 - fraction) * p0.p_world_body + fraction * p1.p_world_body)
