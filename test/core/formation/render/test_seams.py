"""Seam search: DP constraints, known optima, avoidance of differences, adaptive width, wrap."""
import numpy as np
import pytest

from openpano_ros.core.formation.render.seams import (
    INVALID_COST,
    SeamParams,
    SeamTracker,
    apply_gain,
    band_terms,
    channel_tables,
    extract_band,
    leveled_tables,
    robust_path_cost,
    seam_cost,
    solve_seam,
)
from openpano_ros.core.geometry.erp import band_columns

P = SeamParams()


def reference_dp(cost, centre, half_width, params=P, prev=None):
    """Pure-numpy row loop of the same objective (oracle for the numba kernel)."""
    height, width = cost.shape
    k = np.arange(width)
    big = np.inf
    acc = None
    back = np.zeros((height, width), np.int64)
    steps = [0] + [s for d in range(1, params.max_row_step + 1) for s in (-d, d)]
    for y in range(height):
        unary = cost[y].astype(np.float64) + params.lambda_c * ((k - centre) / half_width) ** 2
        allowed = np.ones(width, bool)
        if prev is not None:
            unary += params.lambda_t * ((k - prev[y]) / (2 * half_width)) ** 2
            allowed = np.abs(k - prev[y]) <= params.max_frame_step
        if acc is None:
            acc = np.where(allowed, unary, big)
            continue
        best = np.full(width, big)
        arg = np.zeros(width, np.int64)
        for d in steps:
            shifted = np.full(width, big)
            src = k + d
            ok = (src >= 0) & (src < width)
            shifted[ok] = acc[src[ok]]
            better = shifted < best
            best[better], arg[better] = shifted[better], d
        acc = np.where(allowed, unary + best, big)
        back[y] = arg
    path = np.empty(height, np.int64)
    path[-1] = int(np.argmin(acc))
    for y in range(height - 1, 0, -1):
        path[y - 1] = path[y] + back[y, path[y]]
    return path, float(acc.min())


def textured(height, width, seed, channels=3):
    rng = np.random.default_rng(seed)
    import cv2
    noise = rng.integers(0, 256, (height, width, channels), dtype=np.uint8)
    image = cv2.GaussianBlur(noise, (0, 0), 2.0)
    return cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX)


def test_dp_matches_numpy_reference():
    rng = np.random.default_rng(3)
    cost = rng.random((120, 61)).astype(np.float32)
    path, objective = solve_seam(cost, 30.4, 30)
    ref_path, ref_objective = reference_dp(cost, 30.4, 30)
    assert objective == pytest.approx(ref_objective, rel=1e-6)
    assert np.array_equal(path, ref_path)
    prev = np.clip(path + rng.integers(-3, 4, path.shape), 0, 60)
    path_t, objective_t = solve_seam(cost, 30.4, 30, prev_offsets=prev)
    assert objective_t == pytest.approx(reference_dp(cost, 30.4, 30, prev=prev)[1], rel=1e-6)
    assert np.all(np.abs(path_t - prev) <= P.max_frame_step)


def test_path_follows_cheap_valley():
    height, half = 300, 72
    y = np.arange(height)
    valley = np.round(half + 30 * np.sin(y / 40.0)).astype(int)  # slope <= 0.75 px/row
    cost = np.ones((height, 2 * half + 1), np.float32)
    cost[y, valley] = 0.0
    path, _ = solve_seam(cost, half, half)
    assert np.array_equal(path, valley)


def test_constraints_hold_when_optimum_jumps():
    height, half = 200, 72
    tracker = SeamTracker(centre_column=400.0, width=800)
    previous = None
    offsets = np.arange(2 * half + 1)
    moved = []
    for frame in range(8):
        cheap = half + (60 if frame % 2 else -60)  # basin minimum jumps by 120 px between frames
        cost = np.tile(np.minimum(1.0, np.abs(offsets - cheap) / 100.0).astype(np.float32), (height, 1))
        path = tracker.update_from_cost(cost, adaptive=False)
        columns = path.columns.astype(int)
        assert np.all(np.abs(np.diff(columns)) <= P.max_row_step)
        if previous is not None:
            assert np.all(np.abs(columns - previous) <= P.max_frame_step)
            moved.append(np.abs(columns - previous).max())
        previous = columns
    assert max(moved) == P.max_frame_step  # the constraint is active
    # a static basin is reached after enough frames (16 px per frame) and then kept
    cost = np.tile(np.minimum(1.0, np.abs(offsets - (half + 60)) / 100.0).astype(np.float32), (height, 1))
    for _ in range(10):
        path = tracker.update_from_cost(cost, adaptive=False)
    assert np.all(np.abs(path.columns - (400 + 60)) <= 1)


def test_image_seam_constraints_with_moving_stripe():
    height, width, centre = 160, 640, 320.0
    a = textured(height, width, 1)
    valid = np.ones((height, width), bool)
    tracker = SeamTracker(centre, width)
    previous = None
    for frame, stripe in enumerate((250, 310, 370, 310, 250)):
        b = textured(height, width, 2 + frame)  # differs from a everywhere ...
        b[:, stripe - 4:stripe + 5] = a[:, stripe - 4:stripe + 5]  # ... except a moving stripe
        path = tracker.update(a, b, valid, valid, adaptive=True)
        columns = path.columns.astype(int)
        assert np.all(np.abs(np.diff(columns)) <= P.max_row_step)
        if previous is not None:
            assert np.all(np.abs(columns - previous) <= P.max_frame_step)
        previous = columns


def test_seam_avoids_object_and_stays_in_common_area():
    height, width, centre = 200, 640, 320
    a = textured(height, width, 5)
    b = a.copy()
    b[60:140, 280:360] = (255, 40, 40)  # object present only in layer b, across the centre
    valid_a = np.zeros((height, width), bool)
    valid_b = np.zeros((height, width), bool)
    valid_a[:, :370] = True  # common area: columns 260..369
    valid_b[:, 260:] = True
    path = SeamTracker(centre, width).update(a, b, valid_a, valid_b, adaptive=True)
    columns = path.columns.astype(int)
    assert np.all((columns >= 260) & (columns < 370))
    rows = slice(60, 140)
    assert np.all((columns[rows] < 280) | (columns[rows] >= 360))


def test_seam_cost_known_values():
    height, width = 40, 61
    a = np.full((height, width, 3), 100, np.uint8)
    b = np.full((height, width, 3), 130, np.uint8)
    valid = np.ones((height, width), bool)
    valid[:, :5] = False
    cost = seam_cost(a, b, valid)
    # flat layers: D_c = D_s = D_f = 30/255, D_g = E = 0
    assert cost[:, 5:] == pytest.approx((1 + 0.75 + 0.35) * 30 / 255, abs=1e-5)
    assert np.all(cost[:, :5] == INVALID_COST)
    same = seam_cost(a, a, np.ones((height, width), bool))
    assert np.all(same == 0.0)
    # a full-contrast vertical step in both layers: E = 1 on it, D_g = 0, D_c = 0
    step = np.zeros((height, width, 3), np.uint8)
    step[:, 30:] = 255
    edge = seam_cost(step, step, np.ones((height, width), bool))
    assert edge[:, 29:31] == pytest.approx(0.35, abs=1e-6)
    assert edge[:, :28].max() == 0.0


def adaptive_cost(height, gap):
    """Cost on the 120 band: valley at offsets 66..74 everywhere; in 20% of the rows the narrow band
    (|offset| <= 72) costs `gap` and offsets 73..90 are free."""
    half = 120
    cost = np.ones((height, 2 * half + 1), np.float32)
    cost[:, half + 66:half + 75] = 0.0
    rows = slice(height // 2, height // 2 + height // 5)
    cost[rows, half - 72:half + 73] = gap
    cost[rows, half + 73:half + 91] = 0.0
    return cost


@pytest.mark.parametrize('gap, expected', [(0.04, 72), (0.06, 120)])
def test_adaptive_takes_wide_band_only_for_gain_of_001(gap, expected):
    height = 200
    cost = adaptive_cost(height, gap)
    tracker = SeamTracker(400.0, 1000)
    path = tracker.update_from_cost(cost, adaptive=True)
    narrow, _ = solve_seam(cost[:, 48:193], 72, 72)
    narrow_cost = robust_path_cost(cost[:, 48:193], narrow)
    assert narrow_cost == pytest.approx(0.2 * gap, abs=1e-6)  # winsorized mean of the narrow path
    assert path.half_width == expected
    if expected == 120:
        assert path.cost == pytest.approx(0.0, abs=1e-6)
        assert np.any(np.mod(path.columns - 400 + 500, 1000) - 500 > 72)
    else:
        assert path.cost == pytest.approx(narrow_cost, abs=1e-6)
    # per-seam mode never leaves the 72 band
    per_seam = SeamTracker(400.0, 1000).update_from_cost(cost[:, 48:193], adaptive=False)
    assert per_seam.half_width == 72


def test_band_across_wrap():
    height, width = 120, 640
    a = textured(height, width, 7)
    b = textured(height, width, 8)
    stripe = width - 30  # cheap stripe left of column 0
    b[:, stripe - 3:stripe + 4] = a[:, stripe - 3:stripe + 4]
    valid = np.ones((height, width), bool)
    band = extract_band(a, 0.0, 72)
    assert np.array_equal(band, a[:, band_columns(0.0, 72, width)])
    assert np.array_equal(band[:, :72], a[:, width - 72:]) and np.array_equal(band[:, 72:], a[:, :73])
    path = SeamTracker(0.0, width).update(a, b, valid, valid, adaptive=False)
    assert np.all((path.columns >= 0) & (path.columns < width))
    assert np.all(np.abs(path.columns.astype(int) - stripe) <= 3)
    # same scene rolled by half the width: same seam, shifted
    shift = width // 2
    rolled = SeamTracker(float(shift), width).update(np.roll(a, shift, 1), np.roll(b, shift, 1), valid, valid,
                                                     adaptive=False)
    assert np.array_equal(rolled.columns, np.mod(path.columns + shift, width))


def test_reset_drops_temporal_constraint():
    height, half = 100, 72
    tracker = SeamTracker(300.0, 800)
    cost = np.ones((height, 2 * half + 1), np.float32)
    cost[:, half - 60] = 0.0
    tracker.update_from_cost(cost, adaptive=False)
    cost = np.ones((height, 2 * half + 1), np.float32)
    cost[:, half + 60] = 0.0
    assert np.all(np.abs(tracker.update_from_cost(cost, adaptive=False).columns - 240) <= 16)
    tracker.reset()
    assert np.all(tracker.update_from_cost(cost, adaptive=False).columns == 300 + 60)


@pytest.mark.parametrize('rows', [1, 2, 7, 640])
def test_robust_path_cost_is_the_mean_winsorized_at_the_90th_percentile(rows):
    rng = np.random.default_rng(rows)
    cost = rng.random((rows, 30)).astype(np.float32)
    offsets = rng.integers(0, 30, rows)
    values = cost[np.arange(rows), offsets]
    expected = np.minimum(values, np.percentile(values, 90)).mean()
    assert robust_path_cost(cost, offsets) == pytest.approx(float(expected), abs=1e-7)
    assert robust_path_cost(cost, offsets) <= values.mean() + 1e-7


def test_params_scale_with_the_erp_width():
    params = SeamParams()
    assert params.scaled_to(1280) == params
    double = params.scaled_to(2560)
    assert (double.half_width, double.adaptive_half_widths, double.max_frame_step) == (144, (144, 240), 32)
    assert (double.smooth_sigma, double.max_radius_x, double.max_radius_y) == (8.0, 36, 12)
    assert (double.max_row_step, double.lambda_c, double.w_max) == (2, 0.10, 0.35)  # a slope and weights
    assert params.scaled_to(100).half_width == 6 and params.scaled_to(10).half_width == 1


@pytest.mark.parametrize('start, gains', [(100, (None, None)), (600, ((0.8, 1.25, 1.0), 1.1)),
                                          (639, (2.5, (0.5, 0.9, 1.6)))])
def test_band_terms_equal_the_cv2_steps_bit_for_bit(start, gains):
    """One pass (band cut with wrap, gains, D_c, grey, validity) = the cv2 steps it replaces."""
    import cv2
    height, width, band = 60, 640, 145
    rng = np.random.default_rng(start)
    a, b = (rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(2))
    va, vb = (rng.random((height, width)) > 0.2 for _ in range(2))
    cols = np.mod(np.arange(start, start + band), width)
    cut = [layer[:, cols] if gain is None else apply_gain(np.ascontiguousarray(layer[:, cols]), gain)
           for layer, gain in zip((a, b), gains)]
    dc, grey_a, grey_b, both = band_terms(a, b, va, vb, start, band, *(channel_tables(g) for g in gains))
    expected_dc = cv2.absdiff(*cut).astype(np.float32).sum(axis=2) * np.float32(1 / 765)
    assert np.array_equal(dc, expected_dc)
    assert np.array_equal(grey_a, cv2.cvtColor(cut[0], cv2.COLOR_RGB2GRAY))
    assert np.array_equal(grey_b, cv2.cvtColor(cut[1], cv2.COLOR_RGB2GRAY))
    assert np.array_equal(both, va[:, cols] & vb[:, cols])


def test_band_terms_and_path_difference_with_falloff_levels_equal_the_corrected_layers():
    """With per-pixel fall-off levels the one pass equals `apply_gains` with that fall-off, then the
    cut, bit for bit; the reuse check's path difference agrees with the corrected layers' to rounding."""
    from openpano_ros.core.formation.render.gains import LEVEL_FACTORS, FalloffLevels, apply_gains
    height, width, start, band = 60, 640, 600, 145
    rng = np.random.default_rng(7)
    a, b = (rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(2))
    va, vb = (rng.random((height, width)) > 0.2 for _ in range(2))
    levels = [rng.integers(0, 256, (height, width), dtype=np.uint8) for _ in range(2)]
    gains = np.array([[0.8, 1.25, 1.0], [1.1, 1.1, 1.1]])
    corrected = [a.copy(), b.copy()]
    apply_gains(corrected, gains, FalloffLevels(tuple(levels), LEVEL_FACTORS))
    tables = [leveled_tables(g, LEVEL_FACTORS) for g in gains]
    leveled = band_terms(a, b, va, vb, start, band, *tables, *levels)
    for got, expected in zip(leveled, band_terms(*corrected, va, vb, start, band)):
        assert np.array_equal(got, expected)
    # the same content, the left camera's pixels 60 levels (x1.39) darkened by its fall-off
    same = rng.integers(40, 120, (height, width, 3), dtype=np.uint8)
    flat = [np.full((height, width), 60, np.uint8), np.zeros((height, width), np.uint8)]
    corrected = [same.copy(), same.copy()]
    apply_gains(corrected, np.ones((2, 3)), FalloffLevels(tuple(flat), LEVEL_FACTORS))
    tracker, valid = SeamTracker(0.0, width), np.ones((height, width), bool)
    columns = rng.integers(0, width, height)
    with_falloff = tracker.path_difference(same, same, valid, valid, columns, None, None,
                                           *((level, LEVEL_FACTORS) for level in flat))
    on_corrected = tracker.path_difference(*corrected, valid, valid, columns)
    assert with_falloff == pytest.approx(on_corrected, abs=0.5 / 255) and on_corrected > 0.1
    assert tracker.path_difference(same, same, valid, valid, columns) == 0.0


def test_a_tracker_on_every_second_pixel_finds_the_path_of_the_decimated_layers():
    """step 2: the band terms read every 2nd row and column, bit for bit the decimated layers'; the
    path, the reused one and the colour difference it is reused by are those of a tracker on the
    decimated layers, at the full resolution."""
    import cv2
    height, width = 240, 800
    rng = np.random.default_rng(11)
    a, b = (cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), (0, 0), 3) for _ in range(2))
    valid = np.ones((height, width), bool)
    valid[:, 395:405] = False
    for start in (150, 760):
        full = band_terms(a, b, valid, valid, start, 37, step=2)
        decimated = band_terms(a[::2, ::2], b[::2, ::2], valid[::2, ::2], valid[::2, ::2], start // 2, 37)
        assert all(np.array_equal(x, y) for x, y in zip(full, decimated))
    coarse, fine = SeamTracker(201.0, width // 2, step=2), SeamTracker(201.0, width // 2)
    small = [np.ascontiguousarray(x[::2, ::2]) for x in (a, b, valid)]
    for _ in range(2):  # the second search under the temporal constraint
        path, reference = coarse.update(a, b, valid, valid), fine.update(small[0], small[1], small[2], small[2])
        assert np.array_equal(path.columns, np.repeat(2 * reference.columns, 2)) and path.columns.shape == (height,)
        assert path.half_width == 2 * reference.half_width and path.cost == reference.cost
    reused = coarse.reuse(a, b, valid, valid, 0.0)
    assert reused is not None and np.array_equal(reused.columns, path.columns)


def test_band_terms_grey_is_cv2s_for_every_colour():
    """The 15-bit grey weights reproduce cv2.cvtColor RGB2GRAY for all 2^24 colours."""
    import cv2
    code = np.arange(1 << 24, dtype=np.uint32)
    image = np.stack([code >> 16, (code >> 8) & 255, code & 255], axis=-1).astype(np.uint8).reshape(4096, 4096, 3)
    valid = np.ones((4096, 4096), bool)
    _, grey, _, _ = band_terms(image, image, valid, valid, 0, 4096)
    assert np.array_equal(grey, cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
