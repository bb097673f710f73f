"""The stages a seam preset is composed of (paper Sec. V-A): how the projection radius is chosen, which seam
band widths are searched, and whether a gated local mesh is fitted at the proposed radii.

Each stage is a small frozen object with the verbs the formation and its estimator call; a preset is
one `Composition` of them (core.formation.methods: the name -> factory table), so no formation
branches on what preset it is. Compositions are hashable and pickle by value: they are part of a
state estimator's recipe (core.formation.estimate.state).
"""
from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from openpano_ros.core.formation.estimate.local_mesh import MeshParams, MeshResult, fit_overlap_mesh
from openpano_ros.core.formation.estimate.radius import RadiusCandidate, RadiusParams, pooled_candidate
from openpano_ros.core.formation.render.overlap_bands import BandParams
from openpano_ros.core.formation.runtime.render_budget import SKIP_WIDE_SEAM
from openpano_ros.core.geometry.erp import ErpGrid, band_columns, scaled_px
from openpano_ros.core.geometry.projection_bank import BASE_RADIUS_M, Overlap

WHOLE_PANORAMA = -1  # the one key of a global radius


class RadiusChoice(Protocol):
    """Which radii the temporal policy keeps, and how a radius job's candidates become theirs."""

    @property
    def estimates(self) -> bool:
        """Whether radius jobs run at all."""
        ...

    def keys(self, overlaps: Sequence[Overlap]) -> list[int]:
        """The keys of the kept radii."""
        ...

    def per_overlap(self, accepted: Mapping[int, float], overlaps: Sequence[Overlap]) -> dict[int, float]:
        """The accepted radius of every overlap from the kept ones."""
        ...

    def candidates(self, found: dict[int, RadiusCandidate], accepted: Mapping[int, float], params: RadiusParams,
                   px_scale: float) -> dict[int, RadiusCandidate]:
        """The candidates per kept key from a job's candidates per overlap."""
        ...


@dataclass(frozen=True)
class FixedRadius:
    """The base radius (30 m) everywhere; nothing is estimated."""

    estimates: bool = field(default=False, init=False)

    def keys(self, overlaps: Sequence[Overlap]) -> list[int]:
        return [o.index for o in overlaps]

    def per_overlap(self, accepted: Mapping[int, float], overlaps: Sequence[Overlap]) -> dict[int, float]:
        return dict(accepted)

    def candidates(self, found: dict[int, RadiusCandidate], accepted: Mapping[int, float], params: RadiusParams,
                   px_scale: float) -> dict[int, RadiusCandidate]:
        return found


@dataclass(frozen=True)
class PerOverlapRadius(FixedRadius):
    """One radius per overlap, each under its own temporal policy (per_seam, ours)."""

    estimates: bool = field(default=True, init=False)


@dataclass(frozen=True)
class GlobalRadius:
    """One radius for the whole panorama, chosen over the inliers of every overlap (global_radius)."""

    estimates: bool = field(default=True, init=False)

    def keys(self, overlaps: Sequence[Overlap]) -> list[int]:
        return [WHOLE_PANORAMA]

    def per_overlap(self, accepted: Mapping[int, float], overlaps: Sequence[Overlap]) -> dict[int, float]:
        return {o.index: accepted[WHOLE_PANORAMA] for o in overlaps}

    def candidates(self, found: dict[int, RadiusCandidate], accepted: Mapping[int, float], params: RadiusParams,
                   px_scale: float) -> dict[int, RadiusCandidate]:
        current = accepted[0] if accepted else BASE_RADIUS_M
        return {WHOLE_PANORAMA: pooled_candidate(found, current, params, px_scale)}


class SeamWidths(Protocol):
    """The seam band half-widths searched (the widths themselves: core.formation.render.seams.SeamParams)."""

    @property
    def adaptive(self) -> bool:
        """The argument of SeamTracker's searches: whether the wide width is tried at all."""
        ...

    def tries_wide(self, steps: Collection[str]) -> bool:
        """Whether this render tries the wide width, given the render budget's steps."""
        ...


@dataclass(frozen=True)
class NarrowSeams:
    """B_s = 72 px only."""

    adaptive: bool = field(default=False, init=False)

    def tries_wide(self, steps: Collection[str]) -> bool:
        return False


@dataclass(frozen=True)
class AdaptiveSeams:
    """B_s = 72 and 120 px, the wider kept where its cost is clearly lower; the wide try is the first
    work the render budget drops (core.formation.runtime.render_budget)."""

    adaptive: bool = field(default=True, init=False)

    def tries_wide(self, steps: Collection[str]) -> bool:
        return SKIP_WIDE_SEAM not in steps


class MeshFit(Protocol):
    """Local meshes a radius job fits at the radii it proposes."""

    def fit(self, candidates: dict[int, RadiusCandidate], overlaps: Sequence[Overlap], grid: ErpGrid,
            bands: BandParams, params: MeshParams) -> dict[int, tuple[float, MeshResult]]:
        """(proposed radius, mesh) per overlap."""
        ...


@dataclass(frozen=True)
class NoMesh:
    """No local mesh."""

    def fit(self, candidates: dict[int, RadiusCandidate], overlaps: Sequence[Overlap], grid: ErpGrid,
            bands: BandParams, params: MeshParams) -> dict[int, tuple[float, MeshResult]]:
        return {}


@dataclass(frozen=True)
class GatedMesh:
    """A local mesh from the inlier matches of every overlap whose candidate comes from features (its
    use is gated on the render side: core.formation.estimate.local_mesh.keep_mesh)."""

    def fit(self, candidates: dict[int, RadiusCandidate], overlaps: Sequence[Overlap], grid: ErpGrid,
            bands: BandParams, params: MeshParams) -> dict[int, tuple[float, MeshResult]]:
        height, width = grid.shape
        half = scaled_px(bands.half_width_px, width)
        meshes = {}
        for overlap in overlaps:
            candidate = candidates[overlap.index]
            if candidate.source != 'features' or candidate.matches is None:
                continue
            band = band_columns(overlap.centre_column, half, width)
            meshes[overlap.index] = (candidate.radius, fit_overlap_mesh(
                candidate.matches, candidate.radius, band, height, width, params))
        return meshes


@dataclass(frozen=True)
class Composition:
    """One seam preset: its radius choice, seam widths and mesh fit."""

    radius: RadiusChoice
    seams: SeamWidths = NarrowSeams()
    mesh: MeshFit = NoMesh()
