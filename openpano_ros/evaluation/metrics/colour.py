"""Photometric agreement along the seams.

- `seam_rgb_difference`: mean absolute RGB difference of the two layers along the seam paths;
  `seam_colour_differences` gives it together with the mean CIEDE2000 (`ciede2000`, vectorized,
  tested against scikit-image's `deltaE_ciede2000`; `rgb_to_lab` is sRGB / D65 like skimage).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from openpano_ros.core.formation.render.seams import SeamPath
from openpano_ros.core.geometry.projection_bank import Layer


def seam_colour_pairs(warped: Sequence[np.ndarray], layers: Sequence[Layer], overlaps,
                      seams: Mapping[int, SeamPath], gains: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float RGB of the left and right layers on the seam pixels both cameras see (gains applied)."""
    lefts, rights = [], []
    for overlap in overlaps:
        path = seams.get(overlap.index)
        if path is None:
            continue
        cols = np.asarray(path.columns)
        rows = np.arange(len(cols))
        both = layers[overlap.left].valid[rows, cols] & layers[overlap.right].valid[rows, cols]
        a = warped[overlap.left][rows[both], cols[both]].astype(np.float64).reshape(-1, 3)
        b = warped[overlap.right][rows[both], cols[both]].astype(np.float64).reshape(-1, 3)
        if gains is not None:
            a, b = a * gains[overlap.left], b * gains[overlap.right]
        lefts.append(a)
        rights.append(b)
    if not lefts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(lefts), np.concatenate(rights)


def seam_rgb_difference(warped: Sequence[np.ndarray], layers: Sequence[Layer], overlaps,
                        seams: Mapping[int, SeamPath], gains: np.ndarray | None = None) -> float:
    """Mean |I_left - I_right| (8-bit RGB units) on the seam pixels both cameras see."""
    a, b = seam_colour_pairs(warped, layers, overlaps, seams, gains)
    return float(np.abs(a - b).mean()) if a.size else float('nan')


def seam_colour_differences(warped: Sequence[np.ndarray], layers: Sequence[Layer], overlaps,
                            seams: Mapping[int, SeamPath], gains: np.ndarray | None = None) -> tuple[float, float]:
    """(mean |RGB difference|, mean CIEDE2000) of the two layers on the seam pixels both see.

    Gain-corrected values are clipped to [0, 255] before the Lab conversion (what a display shows).
    """
    a, b = seam_colour_pairs(warped, layers, overlaps, seams, gains)
    if not a.size:
        return float('nan'), float('nan')
    rgb = float(np.abs(a - b).mean())
    lab_a, lab_b = rgb_to_lab(np.clip(a, 0, 255) / 255.0), rgb_to_lab(np.clip(b, 0, 255) / 255.0)
    return rgb, float(ciede2000(lab_a, lab_b).mean())


# ------------------------------------------------------------------------------------ CIEDE2000
_SRGB_TO_XYZ = np.array([[0.412453, 0.357580, 0.180423],
                         [0.212671, 0.715160, 0.072169],
                         [0.019334, 0.119193, 0.950227]])  # the matrix scikit-image uses
_D65_WHITE = np.array([0.95047, 1.0, 1.08883])


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """sRGB in [0, 1] (..., 3) -> CIE L*a*b* (D65, 2-degree observer), as `skimage.color.rgb2lab`."""
    c = np.asarray(rgb, dtype=np.float64)
    linear = np.where(c > 0.04045, ((c + 0.055) / 1.055) ** 2.4, c / 12.92)
    xyz = (linear @ _SRGB_TO_XYZ.T) / _D65_WHITE
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16.0 / 116.0)
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    return np.stack([116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)], axis=-1)


def ciede2000(lab1: np.ndarray, lab2: np.ndarray, kL: float = 1.0, kC: float = 1.0,
              kH: float = 1.0) -> np.ndarray:
    """CIEDE2000 colour difference of L*a*b* arrays (..., 3), vectorized (Sharma et al. 2005)."""
    lab1, lab2 = np.asarray(lab1, np.float64), np.asarray(lab2, np.float64)
    L1, a1, b1 = lab1[..., 0], lab1[..., 1], lab1[..., 2]
    L2, a2, b2 = lab2[..., 0], lab2[..., 1], lab2[..., 2]
    c_bar = 0.5 * (np.hypot(a1, b1) + np.hypot(a2, b2))
    c7 = c_bar ** 7
    g = 0.5 * (1.0 - np.sqrt(c7 / (c7 + 25.0 ** 7)))
    a1p, a2p = a1 * (1.0 + g), a2 * (1.0 + g)
    c1p, c2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1p = np.mod(np.arctan2(b1, a1p), 2 * np.pi)
    h2p = np.mod(np.arctan2(b2, a2p), 2 * np.pi)
    chroma = c1p * c2p
    dh = h2p - h1p
    dh = np.where(dh > np.pi, dh - 2 * np.pi, np.where(dh < -np.pi, dh + 2 * np.pi, dh))
    dh = np.where(chroma == 0, 0.0, dh)
    dL, dC = L2 - L1, c2p - c1p
    dH = 2.0 * np.sqrt(chroma) * np.sin(dh / 2.0)
    L_bar, cp_bar = 0.5 * (L1 + L2), 0.5 * (c1p + c2p)
    h_sum = h1p + h2p
    h_bar = np.where(np.abs(h1p - h2p) <= np.pi, 0.5 * h_sum,
                     np.where(h_sum < 2 * np.pi, 0.5 * (h_sum + 2 * np.pi), 0.5 * (h_sum - 2 * np.pi)))
    h_bar = np.where(chroma == 0, h_sum, h_bar)
    t = (1.0 - 0.17 * np.cos(h_bar - np.radians(30)) + 0.24 * np.cos(2 * h_bar)
         + 0.32 * np.cos(3 * h_bar + np.radians(6)) - 0.20 * np.cos(4 * h_bar - np.radians(63)))
    d_theta = np.radians(30) * np.exp(-(((np.degrees(h_bar) - 275.0) / 25.0) ** 2))
    cp7 = cp_bar ** 7
    r_c = 2.0 * np.sqrt(cp7 / (cp7 + 25.0 ** 7))
    l50 = (L_bar - 50.0) ** 2
    s_l = 1.0 + 0.015 * l50 / np.sqrt(20.0 + l50)
    s_c = 1.0 + 0.045 * cp_bar
    s_h = 1.0 + 0.015 * cp_bar * t
    r_t = -np.sin(2.0 * d_theta) * r_c
    l_term, c_term, h_term = dL / (kL * s_l), dC / (kC * s_c), dH / (kH * s_h)
    return np.sqrt(np.maximum(l_term ** 2 + c_term ** 2 + h_term ** 2 + r_t * c_term * h_term, 0.0))
