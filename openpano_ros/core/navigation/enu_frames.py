"""MAVLink NED / FRD to ROS REP 103 ENU / FLU: positions, rates and attitude quaternions (x, y, z, w)."""
from __future__ import annotations

import math

import numpy as np

_Q_ENU_NED = np.array([math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0])

_Q_FRD_FLU = np.array([1.0, 0.0, 0.0, 0.0])


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions, broadcasting over leading axes."""
    x1, y1, z1, w1 = np.moveaxis(np.asarray(q1, float), -1, 0)
    x2, y2, z2, w2 = np.moveaxis(np.asarray(q2, float), -1, 0)
    return np.stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
                     w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2], axis=-1)


def ned_frd_to_enu_flu(q_ned_frd_xyzw: np.ndarray) -> np.ndarray:
    """Attitude of the FRD body in NED -> attitude of the FLU body in ENU, (x, y, z, w), w >= 0."""
    q = quat_multiply(quat_multiply(_Q_ENU_NED, q_ned_frd_xyzw), _Q_FRD_FLU)
    q = q * np.where(q[..., 3:] < 0, -1.0, 1.0)  # w >= 0
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Aeronautical Z-Y-X Euler angles (rad) -> (x, y, z, w) quaternion of the same frames."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


def ned_to_enu(x_ned: float, y_ned: float, z_ned: float) -> tuple[float, float, float]:
    """NED vector -> ENU vector."""
    return y_ned, x_ned, -z_ned


def frd_to_flu(x: float, y: float, z: float) -> tuple[float, float, float]:
    """FRD body vector -> FLU body vector."""
    return x, -y, -z
