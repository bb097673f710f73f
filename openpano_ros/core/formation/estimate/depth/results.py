"""What the depth and transport jobs hand back to the render side."""
from __future__ import annotations

from dataclasses import dataclass

from openpano_ros.core.formation.estimate.depth.geometry import BandPatch
from openpano_ros.core.formation.estimate.depth.numerics import OverlapDepth
from openpano_ros.core.navigation.rig_poses import Pose


@dataclass(frozen=True, eq=False)
class DepthResult:
    """A depth job's output: the smoothed maps and the composed bands of its overlaps."""

    source_index: int
    depths: dict[int, OverlapDepth]
    patches: dict[tuple[int, int], BandPatch]  # (overlap, camera) -> composed band
    cpu_s: float = float('nan')  # CPU seconds of the estimate
    pose: Pose | None = None  # the rig's pose at the source group


@dataclass(frozen=True, eq=False)
class TransportResult:
    """A transport job's output: the composed bands of the accepted maps carried to a later pose."""

    source_index: int
    based_on: dict[int, int]  # overlap -> source group of the estimate it carried
    patches: dict[tuple[int, int], BandPatch]
    cpu_s: float = float('nan')
