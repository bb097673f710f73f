"""The stages of the seam presets (core.formation.composition): their verbs, and compositions that pickle
by value as part of a state estimator's recipe."""
import pickle
from dataclasses import replace

import pytest

from openpano_ros.core.formation.composition import (
    WHOLE_PANORAMA,
    AdaptiveSeams,
    Composition,
    FixedRadius,
    GatedMesh,
    GlobalRadius,
    NarrowSeams,
    NoMesh,
    PerOverlapRadius,
)
from openpano_ros.core.formation.estimate.local_mesh import MeshParams
from openpano_ros.core.formation.estimate.radius import RadiusCandidate, RadiusParams
from openpano_ros.core.formation.render.overlap_bands import BandParams
from openpano_ros.core.formation.runtime.render_budget import REUSE_SEAMS, SKIP_WIDE_SEAM
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import Overlap


def overlaps(n: int = 4) -> list[Overlap]:
    return [Overlap(index=p, left=p, right=(p + 1) % n, centre_column=160 * p + 80) for p in range(n)]


def photometric(overlap: int, scores: dict[float, float]) -> RadiusCandidate:
    return RadiusCandidate(overlap=overlap, radius=min(scores, key=scores.get), scores=scores, n_matches=0,
                           source='photometric', improvement=0.0, current=30.0)


def test_radius_choices_keep_their_keys_and_give_every_overlap_a_radius():
    ring = overlaps()
    assert FixedRadius().keys(ring) == PerOverlapRadius().keys(ring) == [0, 1, 2, 3]
    assert GlobalRadius().keys(ring) == [WHOLE_PANORAMA]
    assert GlobalRadius().per_overlap({WHOLE_PANORAMA: 4.0}, ring) == {0: 4.0, 1: 4.0, 2: 4.0, 3: 4.0}
    accepted = {0: 2.0, 1: 30.0, 2: 8.0, 3: 30.0}
    assert PerOverlapRadius().per_overlap(accepted, ring) == accepted
    assert (FixedRadius().estimates, PerOverlapRadius().estimates, GlobalRadius().estimates) == (False, True, True)


def test_a_global_radius_pools_the_photometric_scores_of_every_overlap():
    """Without feature matches the pooled candidate takes the radius of the lowest mean score."""
    found = {0: photometric(0, {2.0: 1.0, 8.0: 3.0, 30.0: 5.0}), 1: photometric(1, {2.0: 5.0, 8.0: 2.0, 30.0: 4.0}),
             2: photometric(2, {2.0: 3.0, 8.0: 1.0, 30.0: 6.0}), 3: photometric(3, {2.0: 4.0, 8.0: 3.0, 30.0: 5.0})}
    pooled = GlobalRadius().candidates(found, dict.fromkeys(found, 30.0), RadiusParams(), px_scale=0.5)
    assert list(pooled) == [WHOLE_PANORAMA]
    assert pooled[WHOLE_PANORAMA].overlap == WHOLE_PANORAMA and pooled[WHOLE_PANORAMA].radius == 8.0
    assert pooled[WHOLE_PANORAMA].scores == pytest.approx({2.0: 3.25, 8.0: 2.25, 30.0: 5.0})
    assert PerOverlapRadius().candidates(found, {}, RadiusParams(), 0.5) is found


def test_only_adaptive_seams_try_the_wide_width_and_the_budget_can_skip_it():
    assert AdaptiveSeams().tries_wide(()) and AdaptiveSeams().tries_wide({REUSE_SEAMS})
    assert not AdaptiveSeams().tries_wide({SKIP_WIDE_SEAM})
    assert not NarrowSeams().tries_wide(())
    assert (NarrowSeams().adaptive, AdaptiveSeams().adaptive) == (False, True)


def test_no_mesh_fits_nothing_and_the_gated_mesh_needs_feature_candidates():
    found = {p: photometric(p, {8.0: 1.0, 30.0: 2.0}) for p in range(4)}
    found[3] = replace(found[3], source='features')  # without its matches
    for stage in (NoMesh(), GatedMesh()):
        assert stage.fit(found, overlaps(), ErpGrid(640, 320), BandParams(), MeshParams()) == {}


def test_compositions_are_values_a_job_process_can_rebuild_from():
    ours = Composition(PerOverlapRadius(), AdaptiveSeams(), GatedMesh())
    assert pickle.loads(pickle.dumps(ours)) == ours and hash(pickle.loads(pickle.dumps(ours))) == hash(ours)
    assert Composition(FixedRadius()) != Composition(PerOverlapRadius())  # equal fields, other stage
    assert Composition(GlobalRadius()) == Composition(GlobalRadius(), NarrowSeams(), NoMesh())
