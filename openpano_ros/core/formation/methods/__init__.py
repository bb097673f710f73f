"""Method presets of paper Sec. V-A, selectable by name through one name -> factory table.

All presets share calibration, exposure compensation and ERP sampling; the seam presets are
compositions of stages (core.formation.composition):
- fixed_feather: 30 m projection, confidence feathering, no seam search
- fixed_radius:  30 m projection, dynamic seams (72 px), two-band fusion
- global_radius: one radius for the whole panorama, seams (72 px), two-band fusion
- per_seam:      one radius per overlap, seams (72 px), two-band fusion
- ours:          per-overlap radius, adaptive seams (72/120 px), gated local mesh, two-band fusion
- depth:         ours with per-pixel depth in every overlap band instead of the mesh (core.depth_alignment)
"""
from __future__ import annotations

from collections.abc import Callable
from functools import partial

from openpano_ros.core.formation.composition import (
    AdaptiveSeams,
    Composition,
    FixedRadius,
    GatedMesh,
    GlobalRadius,
    PerOverlapRadius,
)
from openpano_ros.core.formation.methods.depth import DepthFormation
from openpano_ros.core.formation.methods.feather import FeatherFormation
from openpano_ros.core.formation.methods.seam import SeamFormation
from openpano_ros.core.formation.params import FormationParams
from openpano_ros.core.formation.protocol import Formation
from openpano_ros.core.geometry.projection_bank import ProjectionBank

MethodFactory = Callable[[ProjectionBank, FormationParams], Formation]

METHODS: dict[str, MethodFactory] = {
    'fixed_feather': FeatherFormation,
    'fixed_radius': partial(SeamFormation, composition=Composition(FixedRadius())),
    'global_radius': partial(SeamFormation, composition=Composition(GlobalRadius())),
    'per_seam': partial(SeamFormation, composition=Composition(PerOverlapRadius())),
    'ours': partial(SeamFormation, composition=Composition(PerOverlapRadius(), AdaptiveSeams(), GatedMesh())),
    'depth': DepthFormation,
}


def make_formation(name: str, bank: ProjectionBank, params: FormationParams | None = None) -> Formation:
    """Build the formation of a named method; ValueError lists the known names."""
    try:
        factory = METHODS[name]
    except KeyError:
        raise ValueError(f'unknown method {name!r} (known: {", ".join(METHODS)})') from None
    return factory(bank, params or FormationParams())
