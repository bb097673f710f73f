"""The rig's flight through a scene."""
from __future__ import annotations

import numpy as np

from openpano_ros.core.navigation.rig_poses import Pose
from openpano_ros.sim import scenes
from openpano_ros.sim.config import CLOSE_SCENE_KINDS

_SUB = 20  # integration steps per group interval


def _flight(n_steps: int, rate_hz: float, seed: int, speed: float | None, yaw_amp_deg: float | None,
            yaw_period_s: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float, float]:
    """Step times, yaw and positions of the first n_steps + 1 integration steps, and the drawn
    (speed, yaw amplitude in rad, angular frequency)."""
    rng = np.random.default_rng([seed, 7])
    speed = rng.uniform(2.0, 4.0) if speed is None else speed
    drawn_amp_deg = rng.uniform(4.0, 10.0)  # drawn in any case: the draws after it stay the same
    amp = np.radians(drawn_amp_deg if yaw_amp_deg is None else yaw_amp_deg) * rng.choice([-1, 1])
    drawn_period_s = rng.uniform(6.0, 12.0)
    omega = 2 * np.pi / (drawn_period_s if yaw_period_s is None else yaw_period_s)
    t = np.arange(n_steps + 1) / (rate_hz * _SUB)
    yaw = amp * np.sin(omega * t)
    vel = speed * np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], axis=1)
    pos = np.concatenate([np.zeros((1, 3)), np.cumsum((vel[1:] + vel[:-1]) / 2, axis=0) / (rate_hz * _SUB)])
    return t, yaw, pos, speed, amp, omega


def _pose(yaw: float, position: np.ndarray) -> Pose:
    c, s = np.cos(yaw), np.sin(yaw)
    return Pose(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), position)


def trajectory(n_groups: int, rate_hz: float = 20.0, seed: int = 0, speed: float | None = None,
               yaw_amp_deg: float | None = None, yaw_period_s: float | None = None) -> list[Pose]:
    """Smooth forward flight along +z with sinusoidal yaw; from the seed unless given: speed
    2-4 m/s, yaw amplitude 4-10 degrees (its sign is always drawn), period 6-12 s.

    The yaw oscillates about zero so the path stays within ~1.5 m of the z axis.
    """
    _, yaw, pos, *_ = _flight(max(n_groups - 1, 0) * _SUB, rate_hz, seed, speed, yaw_amp_deg, yaw_period_s)
    return [_pose(yaw[k * _SUB], pos[k * _SUB].copy()) for k in range(n_groups)]


def camera_pose(group: int, offset_s: float, rate_hz: float = 20.0, seed: int = 0, speed: float | None = None,
                yaw_amp_deg: float | None = None, yaw_period_s: float | None = None) -> Pose:
    """The pose of `trajectory` `offset_s` after group `group`'s nominal time (a camera triggered
    late); offset 0 gives the group's pose exactly."""
    step = max(group * _SUB + int(np.floor(offset_s * rate_hz * _SUB)), 0)
    t, yaw, pos, speed, amp, omega = _flight(step, rate_hz, seed, speed, yaw_amp_deg, yaw_period_s)
    dt = group / rate_hz + offset_s - t[step] if offset_s else 0.0
    if not dt:
        return _pose(yaw[step], pos[step].copy())
    yaw_t = amp * np.sin(omega * (t[step] + dt))
    vel = speed * np.array([[np.sin(y), 0.0, np.cos(y)] for y in (yaw[step], yaw_t)])
    return _pose(yaw_t, pos[step] + dt * vel.mean(axis=0))


def scene_motion(kind: str) -> dict[str, float]:
    """`trajectory` keywords of a scene kind: the sphere only turns; the close scenes move as
    `sim.scenes.MOTIONS` says; the field scenes fly as the seed draws."""
    if kind == 'sphere':
        return {'speed': 0.0}
    if kind in CLOSE_SCENE_KINDS:
        return dict(scenes.MOTIONS[kind])
    return {}
