"""The tear rule: a layer tears where its remap steps in the source image between two neighbouring
output pixels while the image has no edge at either of them (a piece of the image pasted beside one
from elsewhere). The depth estimate's tear guard smooths its maps where they would tear a layer;
`openpano evaluate` counts the tears (evaluation.metrics.tears). Both apply this one rule."""
from __future__ import annotations

import cv2
import numpy as np
from numba import njit

TEAR_JUMP_PX = 1.0  # source pixels a step exceeds, and exceeds the mean of the steps beside it by, to tear
TEAR_EDGE_GREY = 8.0  # source gradient (grey levels per pixel) at or above which a step is at an edge


def image_gradient(grey: np.ndarray) -> np.ndarray:
    """float32 grey-level gradient magnitude per pixel of a grey image (3x3 Sobel)."""
    grey = grey.astype(np.float32)
    gx, gy = (cv2.Sobel(grey, cv2.CV_32F, dx, dy, ksize=3, scale=1 / 8) for dx, dy in ((1, 0), (0, 1)))
    return cv2.magnitude(gx, gy)


@njit(cache=True, nogil=True)
def step_pixels(ox: np.ndarray, oy: np.ndarray, usable: np.ndarray, jump: float, both_sides: bool) -> np.ndarray:
    """(H, W) bool: the pixels before (and with `both_sides` also after) each step of the offsets
    (ox, oy) (H, W) between row or column neighbours that is longer than `jump` and as much longer
    than the mean of the steps beside it along the same axis (the first and last steps count as
    their own neighbours: a step, not a ramp), where both pixels are `usable`."""
    height, width = ox.shape
    out = np.zeros((height, width), np.bool_)
    limit = jump * jump
    for axis in range(2):
        n = height if axis == 0 else width
        for i in range(height - 1 if axis == 0 else height):
            for j in range(width if axis == 0 else width - 1):
                k = i if axis == 0 else j  # the step from k to k + 1 along the axis
                i1, j1 = (i + 1, j) if axis == 0 else (i, j + 1)
                if not (usable[i, j] and usable[i1, j1]):
                    continue
                sx, sy = ox[i1, j1] - ox[i, j], oy[i1, j1] - oy[i, j]
                if sx * sx + sy * sy <= limit:
                    continue
                kb, ka = max(k - 1, 0), min(k + 1, n - 2)  # the steps before and after
                if axis == 0:
                    bx, by = ox[kb + 1, j] - ox[kb, j], oy[kb + 1, j] - oy[kb, j]
                    ax, ay = ox[ka + 1, j] - ox[ka, j], oy[ka + 1, j] - oy[ka, j]
                else:
                    bx, by = ox[i, kb + 1] - ox[i, kb], oy[i, kb + 1] - oy[i, kb]
                    ax, ay = ox[i, ka + 1] - ox[i, ka], oy[i, ka + 1] - oy[i, ka]
                dx, dy = sx - 0.5 * (bx + ax), sy - 0.5 * (by + ay)
                if dx * dx + dy * dy > limit:
                    out[i, j] = True
                    if both_sides:
                        out[i1, j1] = True
    return out
