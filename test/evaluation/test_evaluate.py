"""`openpano evaluate` on a short synthetic near-field sequence: the result objects (Ours best or
tied on geometry, its gain over Fixed Radius, the temporal ablation, external baselines side by
side), then the report written from them and the bag input."""
import math
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from support.replay_bags import camera_records, scaled_camchain, stamps, synthetic_images, write_records

from openpano_ros.cli.evaluate import options
from openpano_ros.cli.main import build_parser, main
from openpano_ros.core.formation.estimate.depth.estimator import DepthEstimator
from openpano_ros.core.formation.methods.depth import depth_range
from openpano_ros.core.geometry.body_masks import field_of_view, find_body
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.projection_bank import ProjectionBank
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.navigation.rig_poses import Mounting
from openpano_ros.evaluation.evaluate import EvaluateOptions, evaluate, write_report
from openpano_ros.evaluation.experiments import TRUE_DEPTH, TRUE_DEPTH_CADENCE, evaluate_synthetic, read_bag_groups
from openpano_ros.evaluation.metrics import nan_median
from openpano_ros.evaluation.references import true_measurements
from openpano_ros.paths import default_calib
from openpano_ros.ros.cdr import serialize_pose_stamped
from openpano_ros.sim import SyntheticScene, load_or_render_sequence, rig_body_sequence
from openpano_ros.sim.scenes import scene_config


def _args(*argv):
    """evaluate's options from `openpano evaluate` flags."""
    return options(build_parser().parse_args(['evaluate', *argv]))


def test_the_command_line_defaults_to_the_options_defaults():
    assert _args() == EvaluateOptions()
    assert _args('--baselines', '--figure-frames', '2', '3').baselines == ()
    assert _args('--figure-frames', '2', '3').figure_frames == (2, 3)


@pytest.fixture(scope='module')
def evaluated(tmp_path_factory):
    out = tmp_path_factory.mktemp('eval')
    evaluation = evaluate(_args('--synthetic', 'near', '--groups', '4', '--methods', 'fixed_feather', 'fixed_radius',
                                'ours', '--baselines', 'cv_feather', 'cv_dp_multiband', 'enblend'))
    write_report(evaluation, out)
    return evaluation, out


def test_depth_keeps_its_gain_over_ours_under_field_photometry():
    """Low flight with per-camera gains, vignetting and noise (`--photometric field`): the
    per-pixel depth keeps its gain over one radius per overlap (measured P90 0.59 against 7.3 px),
    and against the true panorama it is near what the true depth reaches (flow P90 0.43 against
    0.28 px, ours 2.48, over 12 groups)."""
    evaluation = evaluate(_args('--synthetic', 'low_flight', '--groups', '3', '--methods', 'ours', 'depth',
                                '--photometric', 'field', '--no-ablation'))
    assert 'field photometry' in evaluation.condition
    results = evaluation.results
    assert results['depth'].summary[1] < 0.2 * results['ours'].summary[1], {k: r.summary for k, r in results.items()}
    flow = {k: r.flow_summary[1] for k, r in results.items()}
    assert flow['depth'] < 0.4 * flow['ours'] and flow['depth'] <= 2 * flow[TRUE_DEPTH], flow


def test_true_depth_at_the_pipelines_cadence_reaches_the_reference_when_the_depth_moves_with_the_rig():
    """Indoor drifts 1 cm per group: the true depth, taken every few groups and accepted later like
    `depth`'s estimates, is several times the reference where it stays where it was estimated
    (measured P90 0.16 against 0.02 px, `--no-poses`), and near it where the rig's poses carry it
    (0.02); `depth` gains from the poses too (0.22 -> 0.19)."""
    def run(*extra):
        argv = ('--synthetic', 'indoor', '--groups', '6', '--methods', 'depth', '--no-ablation', *extra)
        results = evaluate(_args(*argv)).results
        assert set(results) == {'depth', TRUE_DEPTH, TRUE_DEPTH_CADENCE}
        return [results[k].summary[1] for k in (TRUE_DEPTH, TRUE_DEPTH_CADENCE, 'depth')]

    (truth, carried, depth), (_, stale, depth_stale) = run(), run('--no-poses')
    assert 3 * truth < stale < depth_stale, (truth, stale, depth_stale)
    assert carried < 1.5 * truth and depth < 0.95 * depth_stale, (truth, carried, depth, depth_stale)


def test_with_a_camchain_turned_half_a_degree_depth_is_no_worse_than_ours():
    """Every camera of the stitcher's camchain turned 0.5° (the images: the true rig's): even the true
    depth misaligns now (measured Flow P90 0.91 against 0.15 px untouched), and `depth` stays at least
    as good as one radius per overlap (1.13 against 1.32 px)."""
    evaluation = evaluate(_args('--synthetic', 'near', '--groups', '4', '--methods', 'ours', 'depth', '--no-ablation',
                                '--perturb-extrinsics', '0.5', '--perturb-seed', '1'))
    assert 'turned 0.5°' in evaluation.condition and evaluation.name == 'near_turned0.5'
    flow = {k: r.flow_summary[1] for k, r in evaluation.results.items()}
    assert flow[TRUE_DEPTH] > 0.5 and flow['depth'] <= flow['ours'], flow


@pytest.mark.parametrize('degrees, of_ours', [(1.0, 1.0), (2.0, 1.05)])
def test_with_a_camchain_turned_more_depth_falls_back_to_the_radius_and_is_no_worse_than_ours(degrees, of_ours):
    """Turned 1° or 2°, the matches of most overlaps leave their epipolar lines (the calibration
    check): those keep their radius bands. Flow P90 depth / ours over 4 groups 3.90 / 5.00 px at 1°;
    at 2° every overlap falls back, so depth is ours up to its band layout (5.82 / 5.84: the bound
    is 5 % over ours, not equality, which rounding could tip). Before the check 5.50 / 4.98 and
    8.04 / 5.88 over 6 groups."""
    evaluation = evaluate(_args('--synthetic', 'near', '--groups', '4', '--methods', 'ours', 'depth', '--no-ablation',
                                '--perturb-extrinsics', str(degrees)))
    flow = {k: r.flow_summary[1] for k, r in evaluation.results.items()}
    assert flow['depth'] <= of_ours * flow['ours'], flow


def test_with_cameras_triggered_20_ms_apart_on_the_moving_scene_depth_is_no_worse_than_ours():
    """`moving` with every other camera 20 ms late: the images of one overlap disagree by the motion, so
    even the true depth leaves flow (measured 2.86 px against 0.07 synchronous), and `depth` stays at
    or below one radius per overlap (4.05 against 5.17 px over 6 groups)."""
    evaluation = evaluate(_args('--synthetic', 'moving', '--groups', '4', '--methods', 'ours', 'depth', '--no-ablation',
                                '--trigger-offsets-ms', '0', '20'))
    flow = {k: r.flow_summary[1] for k, r in evaluation.results.items()}
    assert flow[TRUE_DEPTH] > 1.0 and flow['depth'] <= flow['ours'], flow


@pytest.mark.parametrize('kind', ['specular', 'blank_walls', 'walkers', 'exposure', 'rig_body'])
def test_on_the_scenes_with_real_effects_depth_is_within_twice_the_true_depth_and_under_ours(kind):
    """Issue 29's bound at `evaluate`'s defaults (12 groups, 640x320). Flow P90 depth / true depth /
    ours measured (px): specular 0.383 / 0.719 / 2.93, blank_walls 0.161 / 0.098 / 4.94, walkers
    0.207 / 0.245 / 4.66, exposure 0.112 / 0.090 / 3.08, rig_body 0.368 / 0.340 / 3.10. Over 6 groups
    walkers is 3.1x (0.859 / 0.279): its 5 scored groups all show the estimate of group 0 while the
    people walk on, and the true depth at depth's cadence is 7.2x there."""
    results = evaluate(_args('--synthetic', kind, '--methods', 'ours', 'depth', '--no-ablation')).results
    flow = {k: r.flow_summary[1] for k, r in results.items()}
    assert flow['depth'] <= min(2 * flow[TRUE_DEPTH], flow['ours']), flow


@pytest.mark.parametrize('kind', ['specular', 'walkers', 'near', 'low_flight', 'rig_body'])
def test_depth_tears_no_more_than_the_true_depth(kind):
    """Tears (band pixels whose remap steps without an image edge) within 0.75x the true depth's (the
    issue's bound is 1.5x): measured over 4 groups (depth against the true depth, %): specular 0.044 /
    0.078, walkers 0.074 / 0.188, near 0.033 / 0.167, low_flight 0.017 / 0.116, rig_body (no masks)
    0.075 / 0.122; with the tear guard's fill on flat pixels only (`tear_fill_textured_after` >=
    `tear_guard`) specular 0.063, walkers 0.091, near 0.053, low_flight 0.028, rig_body 0.128 (1.05x);
    with the guard's earlier blur under a cost bound (session 23) near 0.187 and low_flight 0.125;
    without the guard specular 0.523, walkers 0.309."""
    results = evaluate(_args('--synthetic', kind, '--groups', '4', '--methods', 'depth', '--no-ablation')).results
    tears = {k: nan_median(r.tears) for k, r in results.items()}
    assert tears['depth'] <= 0.75 * tears[TRUE_DEPTH], tears


def test_with_the_mask_makers_body_masks_depth_tears_no_more_than_the_true_depth_on_the_rig_body(half_rig):
    """rig_body with each camera's body masked as `calib-check --masks-from` finds it (body_masks.find_body
    on 8 pairs of low_flight frames 1 s apart): depth's tears within 1.5x the true depth's, its Flow P90
    within 2x the true depth's and under ours'. Measured (640x320, 4 groups, depth / true depth / ours):
    tears 0.253 / 0.214 / 0.033 %, Flow P90 0.45 / 0.38 / 2.69 px (with the tear guard's earlier blur,
    session 23); without the masks that guard left 0.254 / 0.125 / 0.000 % (2.0x: failed), the
    membrane fill leaves 0.116 / 0.125 (test_depth_tears_no_more_than_the_true_depth)."""
    sequence = rig_body_sequence(half_rig, 'low_flight', pairs=8)
    cameras = []
    for i, cam in enumerate(half_rig.cameras):
        pairs = [(sequence.groups[2 * j].images[i], sequence.groups[2 * j + 1].images[i]) for j in range(8)]
        cameras.append(replace(cam, mask=~find_body(pairs, field_of_view(cam)).body))
    masked = replace(half_rig, cameras=tuple(cameras), fingerprint=f'{half_rig.fingerprint} masked')
    grid, config = ErpGrid(640, 320), scene_config('rig_body')
    groups = load_or_render_sequence(half_rig, config, 4, grid=grid)
    results = evaluate_synthetic(ProjectionBank(masked, grid), SyntheticScene(config), groups,
                                 ['ours', 'depth', TRUE_DEPTH])
    tears = {k: nan_median(r.tears) for k, r in results.items()}
    flow = {k: r.flow_summary[1] for k, r in results.items()}
    assert tears['depth'] <= 1.5 * tears[TRUE_DEPTH], tears
    assert flow['depth'] <= min(2 * flow[TRUE_DEPTH], flow['ours']), flow


def test_ours_is_best_on_geometry_with_its_gain_over_fixed_radius(evaluated):
    results = evaluated[0].results
    assert set(results) == {'fixed_feather', 'fixed_radius', 'ours', TRUE_DEPTH}
    methods = {k: r for k, r in results.items() if k != TRUE_DEPTH}
    for summary in ('akaze_summary', 'summary'):  # (median, P90) of AKAZE and of the true geometry
        for q in (0, 1):
            values = {k: getattr(r, summary)[q] for k, r in methods.items()}
            assert values['ours'] <= min(values.values()) + 1e-9, (summary, q, values)
    # the 30 m layers are the same for Fixed Feather and Fixed Radius: identical geometry
    assert results['fixed_feather'].akaze_summary == results['fixed_radius'].akaze_summary
    (ours_med, ours_p90), (fr_med, fr_p90) = results['ours'].summary, results['fixed_radius'].summary
    assert ours_med < 0.7 * fr_med and ours_p90 < 0.7 * fr_p90
    assert nan_median(results['ours'].depth_error) < nan_median(results['fixed_radius'].depth_error)
    assert results[TRUE_DEPTH].summary[1] < ours_p90 / 5  # what the true geometry reaches
    flow = {k: r.flow_summary[1] for k, r in results.items()}  # against the true panorama
    assert flow[TRUE_DEPTH] < flow['ours'] / 5 and flow['ours'] < flow['fixed_radius'], flow


def test_style_metrics_and_temporal_ablation(evaluated):
    evaluation = evaluated[0]
    for r in evaluation.results.values():
        med, p90 = r.akaze_summary
        assert med <= p90 <= nan_median(r.worst_p90) and nan_median(r.ciede) > 0
    results = evaluation.results
    assert nan_median(results['fixed_radius'].ciede) < nan_median(results['fixed_feather'].ciede)  # seams cut the step
    switches = evaluation.temporal.ablation.switches
    assert switches['two_confirmation'] <= switches['immediate'] and switches['ours'] <= switches['immediate']
    a = evaluation.temporal.ablation
    assert a.accelerated + a.confirmed <= switches['ours']


def test_baselines_are_timed_side_by_side(evaluated):
    baselines = evaluated[0].baselines
    ours = baselines['ours'].latency_ms
    for name in ('cv_feather', 'cv_dp_multiband'):
        r = baselines[name]
        assert r.missed == 0 and math.isfinite(r.latency_ms / ours) and nan_median(r.ciede) > 0
    enblend = baselines['enblend']
    if shutil.which('enblend'):
        assert enblend.missed == 0 and enblend.latencies
    else:
        assert enblend.note.startswith('skipped: enblend is not installed')


def test_report_tables_figures_and_erps_are_written(evaluated):
    evaluation, out = evaluated
    quality = (out / 'quality_near.md').read_text()
    assert '| Ours |' in quality and '| True depth (reference) |' in quality and 'True P90 / true depth' in quality
    assert 'Flow P90 / true depth' in quality
    assert '| Ours (this pipeline) |' in (out / 'baselines_near.md').read_text()
    assert (out / 'style_near.md').is_file() and (out / 'temporal_near.md').is_file()
    names = {p.name for p in out.glob('*.png')}
    assert 'fig_bars_near.png' in names and any(n.startswith('fig_overlap_near_f') for n in names)
    assert 'fig_seams_near_ours_f3.png' in names and 'erp_near_ours.png' in names
    overlay = cv2.imread(str(next(out.glob('fig_overlap_near_f*.png'))))
    assert overlay is not None and overlay.shape[0] > 300  # one row per method
    erp = cv2.imread(str(out / 'erp_near_ours.png'))[..., ::-1]
    assert np.array_equal(erp, evaluation.results['ours'].last_erp)


def test_bag_input_needs_a_camchain(capsys):
    assert main(['evaluate', '--bag', '/nonexistent']) == 2
    assert '--calib' in capsys.readouterr().err


def test_bag_input_scores_every_method(tmp_path):
    topics = [f'/rig/cam{i}/image_raw' for i in range(4)]
    calib = scaled_camchain(tmp_path / 'rig.yaml', topics)
    bag = write_records(tmp_path / 'flight', camera_records(topics, stamps(4), synthetic_images(3)))
    evaluation = evaluate(_args('--bag', str(bag), '--calib', str(calib), '--groups', '4',
                                '--methods', 'fixed_radius', 'ours', '--no-ablation'))
    assert set(evaluation.results) == {'fixed_radius', 'ours'} and evaluation.scored == 3
    # geometry (AKAZE median, P90) is measured from the bag's own images: Ours is no worse
    assert evaluation.results['ours'].akaze_summary[0] <= evaluation.results['fixed_radius'].akaze_summary[0] + 1e-6
    assert not any(r.frames for r in evaluation.results.values())  # no true scene for a bag
    assert main(['evaluate', '--bag', str(bag), '--calib', str(calib), '--groups', '4', '--out', str(tmp_path / 'e'),
                 '--methods', 'ours', '--no-ablation']) == 0
    assert len(list((tmp_path / 'e').glob('quality_*.md'))) == 1


def test_bag_groups_carry_the_poses_the_bag_records():
    """A bag with nav_bridge's /pano/nav/pose: each group gets the rig's pose (default mounting),
    interpolated between two poses, extrapolated a little past the last, none beyond."""
    topics = [f'/rig/cam{i}/image_raw' for i in range(4)]
    with tempfile.TemporaryDirectory() as folder:
        calib = scaled_camchain(Path(folder) / 'rig.yaml', topics)
        group_stamps = stamps(8)
        poses = [('/pano/nav/pose', 'geometry_msgs/msg/PoseStamped', group_stamps[k],
                  serialize_pose_stamped(group_stamps[k], 'map', [k, 0, 2], [0, 0, 0, 1])) for k in (0, 2)]
        bag = write_records(Path(folder) / 'flight', camera_records(topics, group_stamps, synthetic_images(3)) + poses)
        groups = read_bag_groups(str(bag), str(calib), 8)
    assert groups[7].pose is None  # 0.25 s past the last pose
    for k in range(4):  # 1 m per group: group 1 interpolated, group 3 extrapolated
        expected = Mounting().rig_pose(np.array([0, 0, 0, 1.0]), np.array([k, 0, 2.0]))
        assert np.allclose(groups[k].pose.p_world_body, expected.p_world_body)
        assert np.allclose(groups[k].pose.R_world_body, expected.R_world_body)


def test_true_measurements_take_the_true_depth_of_the_flow_grid_band_whatever_the_output_size():
    """At 1280 columns the depth runs on a 640-column flow grid: the truth is sampled there, at the
    output pixel of each flow-grid ray (its 320 rows span the same poles as the output's 640: row y
    is output row 639 y / 319, not 2 y)."""
    rig = load_camchain(default_calib())
    grid = ErpGrid(1280, 640)
    bank = ProjectionBank(rig, grid)
    estimator = DepthEstimator(rig, grid, bank.overlaps, depth_range(bank))
    columns = np.linspace(0.05, 0.5, grid.width, dtype=np.float32)
    rows = np.linspace(0.0, 0.4, grid.height, dtype=np.float32)[:, None]
    measured = true_measurements(estimator, columns + rows)
    fg = estimator.flow_grid
    ray_pixels = grid.pixels(fg.rays())  # where each flow-grid ray lies on the output grid
    for overlap in bank.overlaps:
        band = estimator.output_band(overlap).coarse_columns
        u, v = ray_pixels[:, band, 0], ray_pixels[:, band, 1]
        expected = np.interp(np.rint(u), np.arange(grid.width), columns) + np.interp(np.rint(v), np.arange(grid.height),
                                                                                     rows[:, 0])
        assert np.allclose(measured[overlap.index].inverse_depth, expected, atol=1e-5)
