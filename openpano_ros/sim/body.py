"""The rig's own body in a camera's view, with its true mask: a flat untextured plate along the bottom
of the field of view, a textured airframe arm, a landing-gear leg (striped above, plain paint below),
and a propeller (textured hub, three motion-blurred blades at a random phase in every frame) over the
top of the view. The body rides with the rig: it is painted at fixed pixels of each camera's image
(shapes in the unit field-of-view disc, so any camera model and resolution) over a rendered scene
(`sim.rig_body`'s sequences for the mask maker, the `rig_body` scene kind in `sim.cache`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from openpano_ros.core.geometry.body_masks import field_of_view
from openpano_ros.core.geometry.rig import Camera

BLADES = 3
BLADE_HALF_WIDTH = np.radians(25.0)  # blade plus motion blur, each side of its centre line
BLADE_COLOUR = np.array([0.06, 0.06, 0.07], np.float32)
EXPOSURE_RANGE = (0.85, 1.15)  # per-frame exposure gain (auto exposure)
NOISE_SIGMA = 1.5  # 8-bit units
_F32 = np.float32


@dataclass(frozen=True, eq=False)
class BodyView:
    """The body in one camera's calibrated image: colour and coverage of the static parts, the
    propeller's blade zone (coverage and angle about its centre), and the true mask (static parts
    or propeller disc covering at least half a pixel)."""

    colour: np.ndarray  # (H, W, 3) float32 in [0, 1]
    alpha: np.ndarray  # (H, W) float32
    blades: np.ndarray  # (H, W) float32 coverage of the annulus the blades sweep
    angle: np.ndarray  # (H, W) float32 angle about the propeller's centre (rad)
    truth: np.ndarray  # (H, W) bool


def _disc_coordinates(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's ray as a point of the unit field-of-view disc (x right, y down; radius = angle from
    the optical axis / half the field of view), and the size of a pixel in those units."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    rays, _ = camera.model.unproject(np.stack([u, v], axis=-1))
    theta = np.arccos(np.clip(rays[..., 2], -1, 1)) / np.radians(camera.model.fov_deg / 2)
    lateral = np.maximum(np.hypot(rays[..., 0], rays[..., 1]), 1e-12)
    q = np.stack([rays[..., 0], rays[..., 1]], axis=-1) * (theta / lateral)[..., None]
    step = np.fmax(np.linalg.norm(np.gradient(q, axis=1), axis=-1), np.linalg.norm(np.gradient(q, axis=0), axis=-1))
    bad = ~(step > 0)  # NaN or zero outside the field of view
    step[bad] = np.median(step[~bad])
    return q, step


def _capsule(q: np.ndarray, a, b, half_width: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance to a capsule from a to b, and the position along (0..1) and across it."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    axis = b - a
    length = np.linalg.norm(axis)
    rel = q - a
    along = np.clip((rel @ axis) / length ** 2, 0, 1)
    across = (rel @ np.array([-axis[1], axis[0]])) / length
    return np.linalg.norm(rel - along[..., None] * axis, axis=-1) - half_width, along, across


def _over(colour: np.ndarray, alpha: np.ndarray, part: np.ndarray, coverage: np.ndarray) -> None:
    """Composite a part with its coverage over the layers so far (in place)."""
    colour[:] = colour * (1 - coverage[..., None]) + part * coverage[..., None]
    alpha[:] = alpha + coverage * (1 - alpha)


def body_view(camera: Camera, seed: int = 0, index: int = 0) -> BodyView:
    """The body as camera `index` of a rig sees it (mirrored and shifted a little per camera, seeded)."""
    rng = np.random.default_rng([seed, 29, index])
    side = rng.choice([-1.0, 1.0])
    jitter = rng.uniform(-0.04, 0.04, 6)
    q, step = _disc_coordinates(camera)
    q = q * np.array([side, 1.0])  # the layout mirrored left-right per camera

    def cover(sdf: np.ndarray) -> np.ndarray:  # pixel coverage of a shape from its signed distance
        return np.clip(0.5 - sdf / step, 0, 1).astype(_F32)

    colour = np.zeros(q.shape[:2] + (3,), _F32)
    alpha = np.zeros(q.shape[:2], _F32)

    plate, _, _ = _capsule(q, (-0.6, 1.06 + jitter[0]), (0.6, 1.06 + jitter[0]), 0.13)  # untextured plate
    _over(colour, alpha, np.array([0.55, 0.56, 0.58], _F32), cover(plate))
    arm, along, across = _capsule(q, (1.25, 0.5 + jitter[1]), (0.3 + jitter[2], 0.8), 0.09)  # carbon arm
    weave = np.sin(2 * np.pi * along * 18) * np.sin(2 * np.pi * across / 0.05)
    bolts = np.abs(np.sin(np.pi * along * 4)) > 0.97
    arm_rgb = np.where(bolts[..., None], _F32(0.7), 0.14 + 0.1 * weave[..., None]).astype(_F32)
    _over(colour, alpha, arm_rgb, cover(arm))
    leg, along, across = _capsule(q, (-0.28 + jitter[3], 1.2), (-0.2 + jitter[3], 0.55), 0.055)  # landing gear
    stripes = (np.sin(2 * np.pi * along * 12) > 0) & (along > 0.45)  # striped above, plain paint below
    leg_rgb = np.where(stripes[..., None], _F32(0.12), np.array([0.85, 0.45, 0.1], _F32)).astype(_F32)
    _over(colour, alpha, leg_rgb, cover(leg))

    centre = np.array([0.45 + jitter[4], -0.62 + jitter[5]])
    radius, hub_radius = 0.26, 0.05
    rel = q - centre
    distance = np.linalg.norm(rel, axis=-1)
    angle = np.arctan2(rel[..., 1], rel[..., 0]).astype(_F32)
    hub = cover(distance - hub_radius)
    hub_rgb = np.repeat((0.3 + 0.15 * np.sign(np.sin(6 * angle)))[..., None], 3, axis=-1).astype(_F32)
    _over(colour, alpha, hub_rgb, hub)  # the motor: radial stripes
    blades = cover(distance - radius) * (1 - hub)
    valid = field_of_view(camera)
    truth = valid & ((alpha >= 0.5) | (cover(distance - radius) >= 0.5))
    return BodyView(colour, alpha * valid, blades * valid, angle, truth)


def paint_body(image: np.ndarray, view: BodyView, camera: Camera, gain: np.ndarray, frame: int, seed: int = 0,
               index: int = 0) -> np.ndarray:
    """A delivered uint8 RGB view with the body painted in: the blades at the frame's phase, the
    camera's colour gain on the body, the frame's exposure on everything, then sensor noise."""
    rng = np.random.default_rng([seed, frame, index, 29])
    phase, exposure = rng.uniform(0, 2 * np.pi), rng.uniform(*EXPOSURE_RANGE)
    offset = np.angle(np.exp(1j * (view.angle[..., None] - phase - 2 * np.pi * np.arange(BLADES) / BLADES)))
    blade = view.blades * 0.9 * np.clip(1 - np.abs(offset).min(axis=-1) / BLADE_HALF_WIDTH, 0, 1) ** 0.7
    out = image.astype(_F32)
    for part, coverage in ((BLADE_COLOUR, blade), (view.colour, view.alpha)):
        layer, c = np.broadcast_to(part * 255 * gain, view.colour.shape), coverage[..., None]
        if camera.upside_down:
            layer, c = layer[::-1, ::-1], c[::-1, ::-1]
        out = out * (1 - c) + layer * c
    out = out * exposure + rng.normal(0, NOISE_SIGMA, out.shape)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
