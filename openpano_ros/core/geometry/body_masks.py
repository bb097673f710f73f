"""Masks of the rig's own body (airframe, landing gear, propeller discs) from a recording in which the
rig moves: the pixels of a camera that show the same thing in every frame while the rest changes.

Input per camera: pairs of consecutive frames (delivered orientation) spread over the recording.
1. Grey, blurred by about a pixel of a 300-pixel image (noise), the rim of the view left out; each
   frame's exposure divided out: its most common ratio to the temporal median (the pixels that stay
   the same agree on it, the moving scene spreads out), twice.
2. Static: every frame within STATIC_TOL of the temporal median. Textured: the median's local
   standard deviation above TEXTURE (not counting flicker pixels). Static and textured is body; sky
   and plain walls are static too, so a static untextured region counts only where at least
   ENCLOSED of its border is body (a plain panel attached to the airframe; the sky borders on the
   moving scene).
3. Flicker (propeller blades): in a pair, one frame leaves the [min, max] of the other's
   neighbourhood (a change no small motion explains) in at least FLICKER_SHARE of the pairs (and
   three) but not in all of them (a fast-moving scene changes in every pair); thin streaks dropped;
   each disc-like cluster filled to its convex hull (the envelope of the blades).
4. Clean-up: specks dropped, gaps closed, the static parts grown by the pixel the blur took from
   their edges; all sizes scale with the image.
A recording in which fewer than MIN_CHANGING of the textured pixels change is refused (the rig did
not move enough: its masks would cover the world).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from openpano_ros.core.geometry.rig import Camera

STATIC_TOL = (4.0, 0.04)  # grey levels + share of the level
FLICKER_TOL = (10.0, 0.06)  # grey levels + share of the level
TEXTURE = 3.0  # grey levels of local standard deviation
ENCLOSED = 0.6  # share of a static untextured region's border that is body
MIN_CHANGING = 0.5  # share of the textured pixels that must change
FLICKER_SHARE = 0.3  # of the pairs
MIN_PAIRS = 6  # the flicker test needs a few pairs with and without a change
SOLIDITY = 0.6  # share of its convex hull a cluster of flicker covers to count as one disc
_F32 = np.float32


@dataclass(frozen=True, eq=False)
class BodyMask:
    """A camera's body pixels (True, delivered orientation), the share of the field of view they
    cover and the share of its textured pixels that changed over the recording."""

    body: np.ndarray
    share: float
    changing: float


class StillRecording(ValueError):
    """The recording does not move enough to tell the rig's body from the world."""


def field_of_view(camera: Camera) -> np.ndarray:
    """(H, W) bool: the calibrated pixels inside the camera's field of view."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    uv = np.stack([u, v], axis=-1)
    _, valid = camera.model.unproject(uv)
    return valid & camera.model.in_image(uv)


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _local_std(image: np.ndarray, weight: np.ndarray, size: int) -> np.ndarray:
    """Standard deviation over a size x size window of the pixels where `weight` (float32 0/1) is 1."""
    total = np.maximum(cv2.blur(weight, (size, size)), 1e-6)
    mean = cv2.blur(image * weight, (size, size)) / total
    return np.sqrt(np.maximum(cv2.blur(image * image * weight, (size, size)) / total - mean * mean, 0))


def _enclosed(candidates: np.ndarray, body: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The connected regions of `candidates` whose valid 4-neighbours outside them are at least
    ENCLOSED body."""
    labels: np.ndarray  # cv2's Mat is an ndarray
    count, labels = cv2.connectedComponents(candidates.astype(np.uint8), connectivity=4)
    height, width = labels.shape
    padded: list[np.ndarray] = [np.pad(a, 1) for a in (labels, body, valid)]
    inside, outside = np.zeros(count), np.zeros(count)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        label, is_body, is_valid = (a[1 + dy:height + 1 + dy, 1 + dx:width + 1 + dx] for a in padded)
        edge = candidates & (label != labels) & is_valid
        inside += np.bincount(labels[edge & is_body], minlength=count)
        outside += np.bincount(labels[edge & ~is_body], minlength=count)
    accepted = inside >= ENCLOSED * np.maximum(inside + outside, 1)
    accepted[0] = False
    return accepted[labels] & candidates


def _drop_specks(mask: np.ndarray, min_area: int) -> np.ndarray:
    labels: np.ndarray  # cv2's Mat is an ndarray
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area
    keep[0] = False
    return keep[labels]


def _gain(ratio: np.ndarray) -> float:
    """The most common ratio of a frame to the temporal median (the pixels that stay the same agree
    on it, the moving scene spreads out): the peak of the log ratios, refined by their median near it."""
    logs = np.log(ratio)
    counts, edges = np.histogram(logs, bins=200, range=(-1.0, 1.0))
    peak = (edges[counts.argmax()] + edges[counts.argmax() + 1]) / 2
    return float(np.exp(np.median(logs[np.abs(logs - peak) <= 0.02])))


def _envelope(mask: np.ndarray, reach: int) -> np.ndarray:
    """`mask` with the convex hull of each cluster (parts within 2 x `reach` of each other) filled
    where the cluster covers at least SOLIDITY of its hull, within 2 x `reach` of the mask (a
    propeller disc with sectors the blades happened to miss; not a long curved streak)."""
    out = mask.copy()
    count, labels = cv2.connectedComponents((cv2.dilate(mask.astype(np.uint8), _disc(reach)) > 0).astype(np.uint8))
    for label in range(1, count):
        points = np.argwhere((labels == label) & mask)[:, ::-1].astype(np.int32)
        if len(points) < 3:
            continue
        hull = np.zeros(mask.shape, np.uint8)
        cv2.fillConvexPoly(hull, cv2.convexHull(points), 1)
        if len(points) >= SOLIDITY * hull.sum():
            out |= hull > 0
    return out & (cv2.dilate(mask.astype(np.uint8), _disc(2 * reach)) > 0)


def _normalized(frames: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames with each one's exposure gain divided out, their temporal median and static test."""
    for _ in range(2):
        median = np.median(frames, axis=0)
        sample = valid & (median > 10)
        frames = frames / np.array([_gain(f[sample] / median[sample]) for f in frames], _F32)[:, None, None]
    median = np.median(frames, axis=0)
    return frames, median, np.abs(frames - median).max(axis=0) <= STATIC_TOL[0] + STATIC_TOL[1] * median


def _flicker(frames: np.ndarray, scale: float, valid: np.ndarray) -> np.ndarray:
    """Pixels that change within the pairs (frames 0-1, 2-3, ...) in a way no small motion explains,
    in some pairs but not all, as disc-like envelopes."""
    kernel = _disc(round(2 * scale))
    changed = np.zeros(frames.shape[1:], np.int32)
    for a, b in zip(frames[0::2], frames[1::2]):
        excess = np.maximum.reduce([cv2.erode(a, kernel) - b, b - cv2.dilate(a, kernel),
                                    cv2.erode(b, kernel) - a, a - cv2.dilate(b, kernel)])
        changed += excess > FLICKER_TOL[0] + FLICKER_TOL[1] * np.maximum(a, b)
    pairs = len(frames) // 2
    flicker = (changed >= max(3, round(FLICKER_SHARE * pairs))) & (changed < pairs)
    flicker = cv2.morphologyEx(flicker.astype(np.uint8), cv2.MORPH_OPEN, kernel) > 0  # no thin streaks
    return _envelope(_drop_specks(flicker, round((4 * scale) ** 2)), round(3 * scale)) & valid


def find_body(pairs: Sequence[tuple[np.ndarray, np.ndarray]], valid: np.ndarray | None = None) -> BodyMask:
    """The body mask of one camera from pairs of consecutive RGB (or grey) frames spread over a
    recording; `valid`: the pixels in the field of view (default all). StillRecording when the
    recording does not move enough."""
    if len(pairs) < MIN_PAIRS:
        raise ValueError(f'need at least {MIN_PAIRS} pairs of consecutive frames, got {len(pairs)}')
    height, width = pairs[0][0].shape[:2]
    valid = np.ones((height, width), bool) if valid is None else np.asarray(valid, bool)
    scale = max(1.0, min(height, width) / 300)
    texture_size = 2 * round(2 * scale) + 1
    inner = cv2.erode(valid.astype(_F32), _disc(round(scale)))  # the rim of the view is left out
    spread = np.maximum(cv2.GaussianBlur(inner, (0, 0), scale), 1e-6)

    def grey(image: np.ndarray) -> np.ndarray:
        image = np.asarray(image, _F32)
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        return cv2.GaussianBlur(image * inner, (0, 0), scale) / spread

    valid_frames, valid = valid, inner > 0
    frames, median, static = _normalized(np.stack([grey(f) for pair in pairs for f in pair]), valid)
    textured_frames = np.mean([_local_std(f, inner, texture_size) > TEXTURE for f in frames], axis=0) > 0.5
    textured_view = textured_frames & valid
    changing = float((textured_view & ~static).sum() / max(textured_view.sum(), 1))
    if changing < MIN_CHANGING:
        raise StillRecording(f'the recording does not move enough: {100 * changing:.0f} % of the textured '
                             f'pixels change between frames (need {100 * MIN_CHANGING:.0f} %); record the rig '
                             'moving or turning')
    flicker = _flicker(frames, scale, valid)

    # static and textured (not from the flicker: the sky beside a propeller disc is not textured)
    weight = (valid & ~flicker).astype(_F32)
    solid = valid & static & (_local_std(median, weight, 2 * round(scale) + 1) > TEXTURE)
    solid = _drop_specks(solid, round((6 * scale) ** 2))
    solid |= _enclosed(valid & static & ~solid, solid | flicker, valid)
    solid = cv2.dilate(solid.astype(np.uint8), _disc(round(scale))) > 0  # the edge pixels the blur mixed
    body = cv2.morphologyEx((solid | flicker).astype(np.uint8), cv2.MORPH_CLOSE, _disc(round(2 * scale))) > 0
    body = _drop_specks(body, round((10 * scale) ** 2))
    body &= valid_frames
    return BodyMask(body, float(body.sum() / max(valid_frames.sum(), 1)), changing)
