"""The cached geometry of the depth estimate per overlap: its flow-grid band (both cameras' 30 m
maps, rays, validity, epipolar directions), its output band (rays, transition weights, the
resampling and projection tables) and the group's grey views."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from openpano_ros.core.formation.estimate.depth.kernels import table_lookup, tabled_difference, tabled_maps
from openpano_ros.core.formation.estimate.depth.numerics import log_grey, project_body_points, unit
from openpano_ros.core.formation.estimate.radius import gray, sphere_intersection
from openpano_ros.core.formation.tear_rule import image_gradient
from openpano_ros.core.geometry.erp import ErpGrid, wrapped_column_delta
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M
from openpano_ros.core.geometry.rig import Camera

RESAMPLE_DEPTHS = 33  # inverse depths of the resampling table (linear between them: < 0.01 px off)
PROJECTION_DEPTHS = 17  # inverse depths of the projection tables (linear between them: < 0.02 source px off
# on the built-in rig at 960 columns)


@dataclass(frozen=True, eq=False)
class FlowBand:
    """The match-grid region of one overlap (where the correspondence is computed): the left and
    right 30 m maps, rays, validity and epipolar directions."""

    start: int  # first flow-grid column (wrapped)
    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]  # left, right (x, y)
    valid: np.ndarray  # (Hf, Wb) both cameras see it
    rays: tuple[np.ndarray, np.ndarray]  # (Hf, Wb, 3) left, right camera rays (body frame, from their centres)
    near_shift: float  # the column shift (sign) of near points from the left to the right layer
    magnification: tuple[float, float]  # left, right: median source pixels per match-grid pixel over the band
    epipolar: tuple[np.ndarray, np.ndarray]  # (Hf, Wb, 2) left, right: unit direction a match slides along with depth


def layer_pixels(grid: ErpGrid, centre: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 2) pixels of `grid` where the 30 m layer of a camera at `centre` shows body points (..., 3)."""
    return grid.pixels(sphere_intersection(centre, unit(points - centre), BASE_RADIUS_M)[0])


def sampled(grey: np.ndarray, mapx: np.ndarray, mapy: np.ndarray) -> np.ndarray:
    return cv2.remap(grey, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def median_magnification(mapx: np.ndarray, mapy: np.ndarray, valid: np.ndarray) -> float:
    """Median length (source pixels) of one grid step along the band's rows over valid pixels."""
    step = np.hypot(np.diff(mapx, axis=1), np.diff(mapy, axis=1))[valid[:, 1:] & valid[:, :-1]]
    return float(np.median(step)) if step.size else 1.0


class GreyViews:
    """One group's images as the depth estimate reads them: per camera its grey, blurred copies of
    it and their logs, each computed once (a camera serves two overlaps)."""

    def __init__(self, images: Sequence[np.ndarray]) -> None:
        self.images = images
        self._greys: dict[int, np.ndarray] = {}
        self._blurred: dict[tuple[int, float], np.ndarray] = {}
        self._logs: dict[tuple[int, float], np.ndarray] = {}
        self._gradients: dict[int, np.ndarray] = {}

    def grey(self, camera: int) -> np.ndarray:
        """uint8 grey of a camera's image."""
        if camera not in self._greys:
            self._greys[camera] = gray(self.images[camera])
        return self._greys[camera]

    def blurred(self, camera: int, sigma: float) -> np.ndarray:
        """float32 grey blurred by a Gaussian of `sigma` pixels."""
        key = (camera, round(sigma, 2))
        if key not in self._blurred:
            self._blurred[key] = cv2.GaussianBlur(self.grey(camera).astype(np.float32), (0, 0), sigma)
        return self._blurred[key]

    def gradient(self, camera: int) -> np.ndarray:
        """float32 grey-level gradient magnitude per source pixel (3x3 Sobel)."""
        if camera not in self._gradients:
            self._gradients[camera] = image_gradient(self.grey(camera))
        return self._gradients[camera]

    def blurred_log(self, camera: int, sigma: float) -> np.ndarray:
        """log(1 + grey blurred by `sigma`), float32."""
        key = (camera, round(sigma, 2))
        if key not in self._logs:
            self._logs[key] = log_grey(self.blurred(camera, sigma))
        return self._logs[key]


def grey_views(images: Sequence[np.ndarray] | GreyViews) -> GreyViews:
    return images if isinstance(images, GreyViews) else GreyViews(images)


class SeenTable:
    """Where (flow-band column, row) one camera sees the point at inverse depth s on each of the
    band's body rays: tabled at `RESAMPLE_DEPTHS` values of s over the range and interpolated
    linearly, exactly (on the 30 m sphere) for the rays where the table is off by more than
    0.01 px between its depths (near the poles, where longitude changes fast). Columns are unwrapped
    to within half a turn of the band's middle."""

    def __init__(self, centre: np.ndarray, start: int, middle: float, grid: ErpGrid, s_range: tuple[float, float],
                 rays: np.ndarray) -> None:
        self.centre, self.start, self.middle, self.grid = centre, start, middle, grid
        self.s_min, self.s_max = s_range
        flat = rays.reshape(-1, 3)
        depths = np.linspace(self.s_min, self.s_max, RESAMPLE_DEPTHS)
        self.table = np.stack([self.exact(flat, np.full(len(flat), d)) for d in depths]).astype(np.float32)
        midpoints = np.stack([self.exact(flat, np.full(len(flat), d)) for d in (depths[:-1] + depths[1:]) / 2])
        off = np.abs(midpoints - 0.5 * (self.table[:-1] + self.table[1:])).max(axis=(0, 2))
        self.exact_index = np.flatnonzero(off > 0.01)
        self.exact_rays = flat[self.exact_index]
        self.shape = rays.shape[:2]

    def exact(self, rays: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(N, 2) coordinates for rays (N, 3) at inverse depths s (N,)."""
        pix = layer_pixels(self.grid, self.centre, rays / s[:, None])
        pix[:, 0] = wrapped_column_delta(pix[:, 0], self.start + self.middle, self.grid.width) + self.middle
        return pix

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Remap maps (x, y float32, the band's shape) at inverse depths s (the band's shape)."""
        s = np.ascontiguousarray(s, np.float32).reshape(-1)
        pix = table_lookup(self.table, s, self.s_min, self.s_max)
        pix[self.exact_index] = self.exact(self.exact_rays, s[self.exact_index])
        return (np.ascontiguousarray(pix[:, 0].reshape(self.shape), np.float32),
                np.ascontiguousarray(pix[:, 1].reshape(self.shape), np.float32))


class ProjectionTable:
    """Where one camera's image shows the point at inverse depth s on each of the band's body rays
    (`project_body_points`), tabled at `PROJECTION_DEPTHS` values of s over the range and
    interpolated linearly (a numba lookup instead of a projection per map)."""

    def __init__(self, camera: Camera, s_range: tuple[float, float], rays: np.ndarray) -> None:
        self.s_min, self.s_max = s_range
        self.shape = rays.shape[:2]
        self.depths = np.linspace(self.s_min, self.s_max, PROJECTION_DEPTHS)
        maps = [project_body_points(camera, rays / d) for d in self.depths]
        self.xy = np.stack([np.stack([x.ravel(), y.ravel()], axis=-1) for x, y, _ in maps]).astype(np.float32)
        self.valid = np.stack([v.ravel() for _, _, v in maps])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Maps (x, y float32) and validity of the points at inverse depths s (the band's shape)."""
        x, y, valid = tabled_maps(self.xy, self.valid, np.ascontiguousarray(s, np.float32).reshape(-1),
                                  self.s_min, self.s_max)
        return x.reshape(self.shape), y.reshape(self.shape), valid.reshape(self.shape)

    def decimated(self, step: int) -> ProjectionTable:
        """The table of every `step`-th row and column of the band (itself for 1)."""
        if step == 1:
            return self
        table = object.__new__(ProjectionTable)
        table.s_min, table.s_max, table.depths = self.s_min, self.s_max, self.depths
        rows, cols = self.shape
        xy = self.xy.reshape(len(self.depths), rows, cols, 2)[:, ::step, ::step]
        table.shape = xy.shape[1:3]
        table.xy = np.ascontiguousarray(xy.reshape(len(self.depths), -1, 2))
        table.valid = np.ascontiguousarray(self.valid.reshape(len(self.depths), rows, cols)[:, ::step, ::step]
                                           .reshape(len(self.depths), -1))
        return table

    def difference(self, image: np.ndarray, other: ProjectionTable, other_image: np.ndarray,
                   s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`image` where this camera shows the points at inverse depths s less `other_image` where
        the other camera does (bilinear), and 1 where both see them, else 0 (the band's shape)."""
        difference, weight = tabled_difference(image, self.xy, self.valid, other_image, other.xy, other.valid,
                                               np.ascontiguousarray(s, np.float32).reshape(-1), self.s_min,
                                               self.s_max)
        return difference.reshape(self.shape), weight.reshape(self.shape)


@dataclass(frozen=True, eq=False)
class OutputBand:
    """The output-grid band of one overlap: columns, transition weights, ERP rays, base maps."""

    columns: np.ndarray  # (Wb,) output ERP columns
    beta: np.ndarray  # (1, Wb) weight of the depth warp (1 inside, raised cosine to 0)
    rays: np.ndarray  # (H, Wb, 3) body rays
    base: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]  # camera -> 30 m (x, y, valid)
    coarse_columns: np.ndarray  # (Wf,) flow-grid columns of the band on the flow grid
    coarse_rays: np.ndarray  # (Hf, Wf, 3) their body rays (where depth is resampled)
    upsample: tuple[np.ndarray, np.ndarray]  # (H, Wb) flow-grid band coordinates of the output band pixels
    seen_at: tuple[SeenTable, SeenTable]  # left, right: where that camera sees the point of each coarse ray
    search_depths: np.ndarray  # (K,) the inverse depths of the photometric search
    projection: tuple[ProjectionTable, ProjectionTable]  # left, right: where that camera's image shows the coarse
    # rays' points
    search_projection: tuple[ProjectionTable, ProjectionTable]  # the same on the search's rows and columns


@dataclass(frozen=True, eq=False)
class BandPatch:
    """A camera's composed band: fixed-point remap tables and validity over `columns`."""

    columns: np.ndarray
    map1: np.ndarray
    map2: np.ndarray
    valid: np.ndarray
