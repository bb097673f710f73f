"""Evaluation metrics against known truth: CIEDE2000 vs scikit-image, line continuity on drawn
seams, AKAZE band errors for identical and shifted layers, switch counting on scripted scores."""
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from openpano_ros.core.formation.estimate.radius import RadiusCandidate
from openpano_ros.core.formation.render.seams import SeamPath
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import Overlap
from openpano_ros.evaluation.metrics import (
    LineContinuity,
    UnitCount,
    akaze_overlap_errors,
    ciede2000,
    frame_summary,
    per_output_continuity,
    policy_ablation,
    pooled_continuity,
    replay_policies,
    rgb_to_lab,
    seam_colour_differences,
    sequence_summary,
    true_erp_flow_misalignment,
    worst_overlap_p90,
)

GRID = ErpGrid(640, 320)
CENTRES = [0.0, 160.0, 320.0, 480.0]


# ------------------------------------------------------------------------------ CIEDE2000
def test_ciede2000_matches_scikit_image_on_random_colour_pairs():
    color = pytest.importorskip('skimage.color')
    rng = np.random.default_rng(3)
    rgb1, rgb2 = rng.random((5000, 3)), rng.random((5000, 3))
    lab1, lab2 = color.rgb2lab(rgb1), color.rgb2lab(rgb2)
    assert np.abs(rgb_to_lab(rgb1) - lab1).max() < 1e-4
    assert np.abs(ciede2000(lab1, lab2) - color.deltaE_ciede2000(lab1, lab2)).max() < 1e-4
    # near-identical colours (small differences, hue wrap) and arbitrary Lab triples
    lab3 = lab1 + rng.normal(0, 0.5, lab1.shape)
    assert np.abs(ciede2000(lab1, lab3) - color.deltaE_ciede2000(lab1, lab3)).max() < 1e-4
    wide1 = np.c_[rng.uniform(0, 100, 2000), rng.uniform(-120, 120, (2000, 2))]
    wide2 = np.c_[rng.uniform(0, 100, 2000), rng.uniform(-120, 120, (2000, 2))]
    assert np.abs(ciede2000(wide1, wide2) - color.deltaE_ciede2000(wide1, wide2)).max() < 1e-4


@pytest.mark.parametrize('lab1, lab2, expected', [  # Sharma, Wu, Dalal (2005) test data
    ((50, 2.6772, -79.7751), (50, 0, -82.7485), 2.0425),
    ((50, 0, 0), (50, -1, 2), 2.3669),
    ((50, 2.5, 0), (73, 25, -18), 27.1492),
    ((60.2574, -34.0099, 36.2677), (60.4626, -34.1751, 39.4387), 1.2644),
])
def test_ciede2000_published_pairs(lab1, lab2, expected):
    assert ciede2000(np.array(lab1), np.array(lab2)) == pytest.approx(expected, abs=1e-4)
    assert ciede2000(np.array(lab1), np.array(lab1)) == 0.0


def test_seam_colour_differences_of_known_layers():
    height, width = 8, 16
    left = np.full((height, width, 3), 100, np.uint8)
    right = np.full((height, width, 3), 110, np.uint8)
    layers = [SimpleNamespace(valid=np.ones((height, width), bool))] * 2
    overlap = Overlap(0, 0, 1, 8.0)
    seams = {0: SeamPath(np.full(height, 8, np.int32), 0, 0.0)}
    rgb, de = seam_colour_differences([left, right], layers, [overlap], seams)
    assert rgb == pytest.approx(10.0)
    expected = ciede2000(rgb_to_lab(np.array([100 / 255] * 3)), rgb_to_lab(np.array([110 / 255] * 3)))
    assert de == pytest.approx(float(expected)) and de > 2
    # a gain of 1.1 on the left layer makes the two equal
    rgb, de = seam_colour_differences([left, right], layers, [overlap], seams, np.array([[1.1] * 3, [1.0] * 3]))
    assert rgb == pytest.approx(0.0, abs=1e-9) and de == pytest.approx(0.0, abs=1e-6)


# ------------------------------------------------------------------------------ line continuity
def draw_lines(shift_right: int = 0, bands=(0, 1, 2)) -> np.ndarray:
    """Dark straight lines crossing the seam bands of `bands`; the part right of each overlap
    centre (a hard seam there) moved down by `shift_right` rows."""
    image = np.full((GRID.height, GRID.width, 3), 200, np.uint8)
    for b in bands:
        c = CENTRES[b]
        for k, y0 in enumerate(range(80, 250, 30)):
            slope = 0.15 * (-1) ** k * (k % 3) / 2
            for dx in (-GRID.width, 0, GRID.width):
                x0, x1 = c - 90 + dx, c + 90 + dx
                p0 = (int(x0 * 16), int((y0 + slope * (x0 - c - dx)) * 16))
                p1 = (int(x1 * 16), int((y0 + slope * (x1 - c - dx)) * 16))
                cv2.line(image, p0, p1, (30, 30, 30), 3, cv2.LINE_AA, shift=4)
    if shift_right:
        shifted = np.roll(image, shift_right, axis=0)
        for b in bands:
            cols = np.arange(int(CENTRES[b]), int(CENTRES[b]) + 100) % GRID.width
            image[:, cols] = shifted[:, cols]
    return image


def test_line_continuity_is_complete_for_aligned_seams_and_drops_for_a_shifted_side():
    metric = LineContinuity(GRID, CENTRES)
    aligned = metric.units(draw_lines())
    assert [u.overlap for u in aligned] == [0, 1, 2, 3]
    assert all(u.structures >= 6 for u in aligned[:3])
    assert aligned[3].structures == 0  # no lines in the fourth band: excluded from pooling
    assert pooled_continuity(aligned) == 1.0
    shifted = metric.units(draw_lines(shift_right=4))
    assert sum(u.structures for u in shifted) >= sum(u.structures for u in aligned)
    assert pooled_continuity(shifted) < 0.3
    # a shift within the offset tolerance (1.5 px at 640 columns) mostly still continues
    assert pooled_continuity(metric.units(draw_lines(shift_right=1))) > 0.8


def test_pooling_excludes_zero_structure_units():
    frames = [[UnitCount(0, 4, 2), UnitCount(1, 0, 0)], [UnitCount(0, 0, 0), UnitCount(1, 0, 0)],
              [UnitCount(0, 1, 1), UnitCount(1, 5, 0)]]
    assert pooled_continuity([u for f in frames for u in f]) == pytest.approx(3 / 10)
    assert per_output_continuity(frames) == pytest.approx([0.5, 1 / 6])
    assert np.isnan(pooled_continuity([UnitCount(0, 0, 0)]))


# ------------------------------------------------------------------------------ AKAZE geometry
def textured(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = cv2.resize(rng.random((GRID.height // 4, GRID.width // 4)).astype(np.float32), GRID.shape[::-1],
                       interpolation=cv2.INTER_CUBIC)
    grey = cv2.normalize(noise, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)


def fake_bank():
    overlaps = [Overlap(0, 0, 1, 160.0), Overlap(1, 1, 2, 320.0)]
    return SimpleNamespace(grid=GRID, overlaps=overlaps)


def test_akaze_error_is_zero_for_identical_layers_and_recovers_a_known_shift():
    bank = fake_bank()
    layers = [SimpleNamespace(valid=np.ones(GRID.shape, bool))] * 3
    image = textured()
    same = akaze_overlap_errors([image, image, image], layers, bank)
    assert all(e.size >= 20 for e in same.values())
    assert frame_summary(same) == (0.0, 0.0)
    dx, dy = 3, 2
    moved = np.roll(image, (dy, dx), axis=(0, 1))
    errors = akaze_overlap_errors([image, moved, image], layers, bank)
    assert all(e.size >= 20 for e in errors.values())
    median, p90 = frame_summary(errors)
    assert median == pytest.approx(np.hypot(dx, dy), abs=0.3)
    assert worst_overlap_p90(errors) >= p90 - 1e-9


def test_true_erp_flow_is_zero_for_the_truth_recovers_a_subpixel_shift_and_skips_flat_pixels():
    bank = fake_bank()
    layers = [SimpleNamespace(valid=np.ones(GRID.shape, bool))] * 3
    truth = textured(1)
    truth[:, 100:220] = 128  # overlap 0's band (columns 124-196) without texture: no flow counted
    same = true_erp_flow_misalignment(truth.copy(), truth, bank, layers)
    assert same[0].size == 0 and same[1].size > 1000 and np.percentile(same[1], 90) < 0.02
    truth = textured(1)
    shift = 0.6  # px, sub-pixel, to the right
    moved = cv2.warpAffine(truth, np.float32([[1, 0, shift], [0, 1, 0]]), GRID.shape[::-1],
                           borderMode=cv2.BORDER_WRAP)
    errors = true_erp_flow_misalignment(moved, truth, bank, layers)
    assert all(e.size > 1000 for e in errors.values())
    median, p90 = frame_summary(errors)
    assert median == pytest.approx(shift, abs=0.05) and p90 < shift + 0.1
    one_side = [SimpleNamespace(valid=np.full(GRID.shape, k != 1)) for k in range(3)]  # camera 1 sees nothing
    assert all(e.size == 0 for e in true_erp_flow_misalignment(moved, truth, bank, one_side).values())


def test_worst_overlap_p90_takes_the_largest_overlap():
    errors = {0: np.linspace(0, 1, 11), 1: np.linspace(0, 10, 11), 2: np.zeros(0)}
    assert worst_overlap_p90(errors) == pytest.approx(9.0)
    assert np.isnan(worst_overlap_p90({0: np.zeros(0)}))


# ------------------------------------------------------------------------------ temporal ablation
def scored(best, gain, current=30.0, source='features'):
    """A candidate whose scores make `best` better than every other radius by `gain` px."""
    scores = dict.fromkeys((1.0, 2.0, 4.0, 12.0, 30.0), 1.0 + gain)
    scores[best] = 1.0
    return RadiusCandidate(overlap=0, radius=best, scores=scores, n_matches=30, source=source,
                           improvement=gain, current=current, best=best, accelerate_px=0.5)


def test_same_scores_through_three_policies_count_switches_and_kinds():
    # one overlap; scores alternate between 12 m (large gain) and 4 m (small gain)
    script = [(12.0, 0.8), (4.0, 0.3), (12.0, 0.8), (12.0, 0.3), (4.0, 0.3), (4.0, 0.3), (4.0, 0.3)]
    stream = [(k, {0: scored(best, gain)}) for k, (best, gain) in enumerate(script)]
    replayed = replay_policies(stream, [0], min_improvement=0.18, min_photometric_improvement=0.001)
    states = {name: h[:, 0].tolist() for name, (_, h) in replayed.items()}
    assert states['immediate'] == [12, 4, 12, 12, 4, 4, 4]
    assert states['two_confirmation'] == [30, 30, 30, 12, 12, 4, 4]
    assert states['ours'] == [12, 12, 12, 12, 12, 4, 4]
    ablation = policy_ablation(replayed)
    assert ablation.switches == {'immediate': 4, 'two_confirmation': 2, 'ours': 2}
    assert (ablation.accelerated, ablation.confirmed) == (1, 1)
    assert ablation.suppression == pytest.approx(50.0)
    assert ablation.opportunities == 7
    assert ablation.events['ours'].accelerated == 1 and ablation.events['ours'].confirmed == 1


def test_a_frame_without_any_match_has_no_summary_and_the_sequence_skips_it():
    """blank_walls: no AKAZE match in any overlap of a frame (it stopped `evaluate` before)."""
    empty = {0: np.zeros(0), 1: np.zeros(0)}
    assert all(np.isnan(frame_summary(empty))) and all(np.isnan(frame_summary({})))
    frames = [frame_summary(empty), frame_summary({0: np.array([1.0, 2.0, 3.0])})]
    assert sequence_summary(frames) == (2.0, pytest.approx(2.8))
