"""Static TF frames of the rig (ROS-free): `pano_body -> pano_cam{i}` and `pano_body -> pano_sector{k}`.

A transform parent -> child is the child frame's pose in the parent (the TF convention):
p_parent = R p_child + t, where t is the child's origin in the parent and R's columns are the
child's axes in the parent.

- `pano_body` is the body frame B of core.geometry.rig, the ERP's frame: x right, y down, z forward,
  origin at cam0's optical centre (with `T_cam_imu`, forward/left/up are the IMU's x/y/z).
- `pano_cam{i}` is camera i's Kalibr frame, which is a ROS optical frame (x right, y down, z along the
  optical axis): the frame of its images and CameraInfo (camera_group's `frame_id_prefix`).
- `pano_sector{k}` is perspective sector k's view frame, also optical (x right, y down, z along the
  view axis), at B's origin (core.geometry.sectors).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from openpano_ros.core.geometry.rig import Rig
from openpano_ros.core.geometry.sectors import SectorView

BODY_FRAME = 'pano_body'
CAMERA_FRAME_PREFIX = 'pano_cam'
SECTOR_FRAME_PREFIX = 'pano_sector'


def quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a 3x3 rotation matrix (Shepperd's method)."""
    r = np.asarray(rotation, dtype=np.float64)
    trace = np.trace(r)
    diagonal = np.diag(r)
    if trace >= diagonal.max():
        w = np.sqrt(1.0 + trace) / 2
        q = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1], 4 * w * w]) / (4 * w)
    else:
        i = int(np.argmax(diagonal))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k]) * 2  # 4 |q_i|
        q = np.empty(4)
        q[i] = s / 4
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
        q[3] = (r[k, j] - r[j, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def quaternion_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of a quaternion (x, y, z, w), normalized first (the inverse of `quaternion_xyzw`)."""
    x, y, z, w = np.asarray(q_xyzw, np.float64) / np.linalg.norm(q_xyzw)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@dataclass(frozen=True, eq=False)
class StaticFrame:
    """One static transform parent -> child (see module docstring)."""

    parent: str
    child: str
    rotation: np.ndarray  # 3x3: child-frame vectors -> parent frame
    translation: np.ndarray  # (3,) child origin in the parent (m)

    @property
    def quaternion_xyzw(self) -> np.ndarray:
        return quaternion_xyzw(self.rotation)

    def to_parent(self, points: np.ndarray) -> np.ndarray:
        """Points (..., 3) given in the child frame, expressed in the parent frame."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation


def rig_frames(rig: Rig, body_frame: str = BODY_FRAME, camera_prefix: str = CAMERA_FRAME_PREFIX,
               sector_views: Sequence[SectorView] = (), sector_prefix: str = SECTOR_FRAME_PREFIX) -> list[StaticFrame]:
    """`body_frame -> <camera_prefix>{i}` for every camera of the rig (the inverse of its `T_cam_body`),
    then `body_frame -> <sector_prefix>{k}` for every sector view."""
    frames = []
    for i, cam in enumerate(rig.cameras):
        rotation = cam.T_cam_body[:3, :3].T
        frames.append(StaticFrame(body_frame, f'{camera_prefix}{i}', rotation, cam.center_body))
    for view in sector_views:
        frames.append(StaticFrame(body_frame, f'{sector_prefix}{view.index}', np.array(view.R_body_view, float),
                                  np.zeros(3)))
    return frames
