"""Hostile and nonsense calibrations (issue 18, items 4-6): one line naming file, camera and key,
fast and small; coverage problems as warnings, pairs that do not overlap not listed as overlaps."""
import copy
import math
import re
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from openpano_ros.cli.main import main
from openpano_ros.core.geometry.camchain_yaml import MAX_DEPTH
from openpano_ros.core.geometry.erp import ErpGrid
from openpano_ros.core.geometry.rig import CalibrationError, camchain_rostopics, load_camchain
from openpano_ros.ros.bag_io import camchain_topics

CALIB = Path(__file__).resolve().parents[2] / 'calib' / 'openpano_rig.yaml'
BASE = yaml.safe_load(CALIB.read_text())


def write(tmp_path: Path, data: dict, name: str = 'rig.yaml') -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def edited(camera: str, key: str, value, index: tuple[int, ...] = ()) -> dict:
    data = copy.deepcopy(BASE)
    if not index:
        data[camera][key] = value
        return data
    target = data[camera][key]
    for i in index[:-1]:
        target = target[i]
    target[index[-1]] = value
    return data


def error_of(path: Path) -> str:
    with pytest.raises(CalibrationError) as info:
        load_camchain(path)
    message = str(info.value)
    assert '\n' not in message
    return message


def assert_same_line_in_calib_check(path: Path, message: str, tmp_path: Path, capsys) -> None:
    capsys.readouterr()
    assert main(['calib-check', str(path), '--out', str(tmp_path / 'coverage.png')]) == 2
    err = capsys.readouterr().err
    assert err == f'openpano calib-check: error: {message}\n'


@pytest.mark.parametrize('camera, key, index, value, expected', [
    ('cam1', 'intrinsics', (2,), math.nan, 'cam1.intrinsics[2]: must be a finite number, got nan'),
    ('cam1', 'intrinsics', (0,), math.inf, 'cam1.intrinsics[0]: must be a finite number, got inf'),
    ('cam2', 'distortion_coeffs', (1,), math.nan, 'cam2.distortion_coeffs[1]: must be a finite number, got nan'),
    ('cam2', 'distortion_coeffs', (3,), -math.inf, 'cam2.distortion_coeffs[3]: must be a finite number, got -inf'),
    ('cam2', 'intrinsics', (0,), -3, 'cam2.intrinsics[0]: focal length fu must be > 0 and <= 128000, got -3'),
    ('cam0', 'intrinsics', (1,), 0.0, 'cam0.intrinsics[1]: focal length fv must be > 0 and <= 128000, got 0'),
    ('cam3', 'distortion_coeffs', (0,), 1e6, 'cam3.distortion_coeffs[0]: k1 must be >= -10 and <= 10, got 1e+06'),
    ('cam0', 'intrinsics', (1,), True, 'cam0.intrinsics[1]: must be a number, got True'),
    ('cam1', 'resolution', (0,), False, 'cam1.resolution[0]: must be a number, got False'),
    ('cam2', 'fov_deg', (), True, 'cam2.fov_deg: must be a number, got True'),
    ('cam1', 'resolution', (), [1, 1], 'cam1.resolution[0]: must be an integer within 16..16384, got 1'),
    ('cam3', 'resolution', (), [2000000, 2000000],
     'cam3.resolution[0]: must be an integer within 16..16384, got 2e+06'),
    ('cam2', 'T_cn_cnm1', (1, 1), math.nan, 'cam2.T_cn_cnm1[1][1]: must be a finite number, got nan'),
    ('cam3', 'T_cn_cnm1', (0, 3), math.inf, 'cam3.T_cn_cnm1[0][3]: must be a finite number, got inf'),
    ('cam1', 'T_cam_imu', (2, 3), 1e9, 'cam1.T_cam_imu[2][3]: translation must be within +-1000 m, got 1e+09'),
    ('cam0', 'fov_deg', (), 'wide', "cam0.fov_deg: must be a number, got 'wide'"),
    ('cam0', 'intrinsics', (0,), '300', "cam0.intrinsics[0]: must be a number, got '300'"),
    ('cam1', 'camera_model', (), ['omni'], "cam1.camera_model: must be a string, got ['omni']"),
    ('cam2', 'rostopic', (), 5, 'cam2.rostopic: must be a string, got 5'),
])
def test_nonsense_value_names_file_camera_and_key(tmp_path, capsys, camera, key, index, value, expected):
    path = write(tmp_path, edited(camera, key, value, index))
    message = error_of(path)
    assert message == f'{path}: {expected}'
    assert_same_line_in_calib_check(path, message, tmp_path, capsys)


@pytest.mark.parametrize('model, intrinsics, distortion_model, coeffs, expected', [
    ('omni', [7.0, 1100, 1100, 640, 360], 'radtan', [0, 0, 0, 0], 'intrinsics[0]: xi must be >= 0 and <= 5, got 7'),
    ('ds', [-0.2, 1.5, 340, 340, 640, 360], 'none', [], 'intrinsics[1]: alpha must be >= 0 and <= 1, got 1.5'),
    ('eucm', [0.6, 0.0, 360, 360, 640, 360], 'none', [], 'intrinsics[1]: beta must be > 0 and <= 10, got 0'),
    ('omni', [1.8, 1100, 1100, 640, 1e9], 'radtan', [0, 0, 0, 0], 'intrinsics[4]: principal point cv'),
    ('omni', [1.8, 1100, 1100, 640, 360], 'radtan', [0.1, 0.2, 5.0, 0], 'distortion_coeffs[2]: p1 must be >= -1'),
])
def test_model_ranges(tmp_path, model, intrinsics, distortion_model, coeffs, expected):
    data = {'cam0': dict(camera_model=model, intrinsics=intrinsics, distortion_model=distortion_model,
                         distortion_coeffs=coeffs, resolution=[1280, 720])}
    path = write(tmp_path, data)
    assert error_of(path).startswith(f'{path}: cam0.{expected}')


def test_rotation_must_be_orthonormal_within_1e_6(tmp_path):
    rotation = np.array(BASE['cam2']['T_cn_cnm1'])
    rotation[0, 0] += 1e-5
    message = error_of(write(tmp_path, edited('cam2', 'T_cn_cnm1', rotation.tolist())))
    assert 'cam2.T_cn_cnm1: not a rigid transform (|R^T R - I| = 1e-05, at most 1e-06' in message
    rotation[0, 0] -= 1e-5 - 1e-9
    rig = load_camchain(write(tmp_path, edited('cam2', 'T_cn_cnm1', rotation.tolist())))
    r = rig.cameras[2].T_cam_body[:3, :3]
    assert np.abs(r.T @ r - np.eye(3)).max() < 1e-12


def test_duplicate_camera_key(tmp_path, capsys):
    text = CALIB.read_text()
    cam1 = text[text.index('cam1:'):text.index('cam2:')]
    path = tmp_path / 'rig.yaml'
    path.write_text(text + cam1.replace('300.0, 300.0', '290.0, 290.0'))
    lines = path.read_text().splitlines()
    first, second = [i + 1 for i, line in enumerate(lines) if line == 'cam1:']
    message = error_of(path)
    assert message == f'{path}: cam1: duplicate key (lines {first} and {second}); each key may appear once'
    assert_same_line_in_calib_check(path, message, tmp_path, capsys)
    with pytest.raises(CalibrationError) as info:
        camchain_topics(path)
    assert str(info.value) == message


def test_duplicate_key_inside_a_camera(tmp_path):
    text = CALIB.read_text().replace('  rostopic: pano/cam2/image_raw\n',
                                     '  rostopic: pano/cam2/image_raw\n  rostopic: /other/image_raw\n')
    path = tmp_path / 'rig.yaml'
    path.write_text(text)
    assert error_of(path).startswith(f'{path}: cam2.rostopic: duplicate key (lines ')


def alias_bomb(levels: int = 9) -> str:
    """A billion-laughs document: `levels` anchors, each a list of nine aliases of the previous."""
    lines = ['    l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for level in range(1, levels):
        lines.append(f'    l{level}: &l{level} [' + ', '.join([f'*l{level - 1}'] * 9) + ']')
    return '\n'.join(lines)


@pytest.mark.parametrize('key', ['rostopic', 'camera_model'])
def test_alias_bomb_fails_fast_and_small(tmp_path, capsys, key):
    text = CALIB.read_text()
    target = f'  {key}: ' + ('pano/cam0/image_raw' if key == 'rostopic' else 'pinhole')
    assert target in text
    path = tmp_path / 'bomb.yaml'
    path.write_text(text.replace(target, f'  {key}:\n{alias_bomb()}', 1))
    tracemalloc.start()
    start = time.process_time()  # CPU time: the bound holds on a loaded machine too
    try:
        message = error_of(path)
        cpu_s = time.process_time() - start
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert message.startswith(f'{path}: cam0.{key}.l')
    assert message.endswith('the aliases expand the document beyond 1048576 values (an alias bomb?); refused')
    assert cpu_s < 0.5 and peak < 20 * 2 ** 20, (cpu_s, peak)
    assert_same_line_in_calib_check(path, message, tmp_path, capsys)
    with pytest.raises(CalibrationError) as info:
        camchain_topics(path)
    assert str(info.value) == message


def test_a_few_aliases_are_fine(tmp_path):
    text = CALIB.read_text().replace('  resolution: [1280, 1088]\n', '  resolution: &res [1280, 1088]\n', 1)
    text = text.replace('  resolution: [1280, 1088]\n', '  resolution: *res\n')
    path = tmp_path / 'rig.yaml'
    path.write_text(text)
    assert [c.width for c in load_camchain(path).cameras] == [1280] * 4


@pytest.mark.parametrize('levels, expected', [
    (MAX_DEPTH + 8, 'cam0.intrinsics[0][0][0][0]...: nested deeper than 32 levels'),
    (5000, 'cam0.intrinsics: nested deeper than 32 levels'),  # beyond libyaml's own limit
])
def test_deep_nesting(tmp_path, capsys, levels, expected):
    text = CALIB.read_text().replace('  intrinsics: [300.0, 300.0, 639.5, 543.5]\n',
                                     '  intrinsics: ' + '[' * levels + ']' * levels + '\n', 1)
    path = tmp_path / 'deep.yaml'
    path.write_text(text)
    message = error_of(path)
    assert message == f'{path}: {expected}'
    assert_same_line_in_calib_check(path, message, tmp_path, capsys)


def test_binary_and_undecodable_files(tmp_path, capsys):
    png = tmp_path / 'rig.yaml'
    png.write_bytes(b'\x89PNG\r\n\x1a\n' + bytes(range(256)))
    message = error_of(png)
    assert message == f'{png}: not a text file (byte 0x89 at offset 0 is not UTF-8); expected a YAML calibration'
    assert_same_line_in_calib_check(png, message, tmp_path, capsys)
    nul = tmp_path / 'nul.yaml'
    nul.write_bytes(b'cam0:\n  rostopic: /a\x00b\n')
    assert error_of(nul) == f'{nul}: not a text file (NUL byte at offset 20); expected a YAML calibration'
    big = tmp_path / 'big.yaml'
    big.write_bytes(b'#' * (2 << 20))
    assert error_of(big) == f'{big}: larger than 1 MiB; not a calibration file'


def test_associate_calib_errors_name_file_camera_and_key(tmp_path):
    """`associate --calib` reads only the topics, with the same bounded YAML and one-line errors."""
    cases = [
        ('- cam0\n- cam1\n', 'top level must be a mapping of cam0, cam1, ...'),
        ('cam0: [1, 2]\n', 'cam0 must be a mapping, got list'),
        ('cam0: {rostopic: /a}\ncam2: {rostopic: /c}\n', 'camera cam1 is missing (cameras must be cam0..cam1)'),
        ('cam0: {rostopic: /a}\ncam1: {camera_model: omni}\n', 'cam1.rostopic: missing key'),
        ('cam0: {rostopic: [/a]}\n', "cam0.rostopic: must be a string, got ['/a']"),
        ('cam0: {rostopic: " "}\n', 'cam0.rostopic: empty topic name'),
    ]
    for text, expected in cases:
        path = tmp_path / 'chain.yaml'
        path.write_text(text)
        with pytest.raises(CalibrationError) as info:
            camchain_topics(path)
        assert str(info.value) == f'{path}: {expected}', text
    path.write_text('cam0: {rostopic: /a}\ncam1: {rostopic: /b}\n')
    assert camchain_rostopics(path) == ['/a', '/b']


def erp_share_unseen_by_cones(rig, grid: ErpGrid) -> float:
    """Share of ERP pixels outside every camera's field-of-view cone (30 m points), from geometry alone."""
    points = grid.rays() * 30.0
    seen = np.zeros(grid.shape, bool)
    for cam in rig.cameras:
        v = points - cam.center_body
        seen |= (v @ cam.axis_body) / np.linalg.norm(v, axis=-1) >= np.cos(np.radians(cam.model.fov_deg / 2))
    return float(1 - seen.mean())


def test_narrow_field_of_view_warns_and_lists_no_overlap(tmp_path, capsys):
    data = copy.deepcopy(BASE)
    for i in range(4):
        data[f'cam{i}']['fov_deg'] = 60.0
    path = write(tmp_path, data)
    rig = load_camchain(path)
    expected = erp_share_unseen_by_cones(rig, ErpGrid(320, 160))
    assert abs(rig.coverage.unseen_share - expected) < 0.003 and 0.82 < expected < 0.84
    assert rig.coverage.overlaps == ()
    assert rig.warnings[0] == f'{path}: {100 * rig.coverage.unseen_share:.1f} % of the ERP is seen by no camera ' \
                              '(more than 5 %; 30 m layer)'
    pairs = ['cam3 | cam0', 'cam0 | cam1', 'cam1 | cam2', 'cam2 | cam3']
    assert [w.split(': ')[1] for w in rig.warnings[1:]] == pairs
    assert all('no common view at their bisector' in w and w.endswith('not an overlap') for w in rig.warnings[1:])
    assert main(['calib-check', str(path), '--out', str(tmp_path / 'c.png'), '--width', '320']) == 0
    out = capsys.readouterr().out
    assert 'overlap 0' not in out and out.count('warning: ') == 5
    assert main(['calib-check', str(path), '--out', str(tmp_path / 'c.png'), '--width', '320', '--strict']) == 1


def test_cameras_facing_one_way_are_no_overlaps(tmp_path):
    data = copy.deepcopy(BASE)
    for i in range(1, 4):
        data[f'cam{i}']['T_cn_cnm1'] = [[1.0, 0, 0, 0.05], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
        del data[f'cam{i}']['T_cam_imu']
    path = write(tmp_path, data)
    rig = load_camchain(path)
    assert rig.coverage.overlaps == ()
    same_way = [w for w in rig.warnings
                if 'optical axes face the same way around the ring (0.00 deg apart in azimuth): no seam' in w]
    assert [w.split(': ')[1] for w in same_way] == ['cam0 | cam1', 'cam1 | cam2', 'cam2 | cam3', 'cam3 | cam0']
    # four 200 degree cameras looking forward leave the rear 160 degrees unseen
    expected = erp_share_unseen_by_cones(rig, ErpGrid(320, 160))
    assert abs(rig.coverage.unseen_share - expected) < 0.003 and expected > 0.3
    share = f'{100 * rig.coverage.unseen_share:.1f} %'
    assert rig.warnings[0].startswith(f'{path}: {share} of the ERP is seen by no camera')


def test_overlap_narrower_than_seam_band_warns(tmp_path):
    data = copy.deepcopy(BASE)
    for i in range(4):
        data[f'cam{i}']['fov_deg'] = 120.0
    rig = load_camchain(write(tmp_path, data))
    # 120 degree cones 90 degrees apart share 30 degrees on the horizon: 1280 * 30 / 360 = 107 columns
    widths = [o.width_px for o in rig.coverage.overlaps]
    assert len(widths) == 4 and all(100 <= w <= 107 for w in widths)
    narrow = [w for w in rig.warnings if 'narrower than the seam band (145 px)' in w]
    assert len(narrow) == 4 and narrow[1].split(': ')[1] == 'cam0 | cam1'
    assert f'overlap {widths[1]} px wide on the horizon at W = 1280' in narrow[1]


def test_built_in_rig_has_four_wide_overlaps_and_no_warning():
    rig = load_camchain(CALIB)
    assert rig.warnings == () and rig.coverage.unseen_share == 0.0
    assert [(o.left, o.right) for o in rig.coverage.overlaps] == [(3, 0), (0, 1), (1, 2), (2, 3)]
    # 200 degree fields 90 degrees apart: 110 degrees = 391 columns, a little less for the 0.2 m baseline at 30 m
    assert all(385 <= o.width_px <= 391 for o in rig.coverage.overlaps)


HOSTILE_VALUES = ['.nan', '.inf', '-.inf', 'true', 'null', '1e309', '-0.0', "'x'", '[]', '{}', '9' * 400, '&a 1', '*a',
                  '0', '-1', '99999999', '[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]']


def mutated_camchains(count: int, seed: int = 0):
    """The built-in camchain with a number replaced by a hostile value, a line dropped or repeated, or bytes flipped."""
    rng = np.random.default_rng(seed)
    text = CALIB.read_text()
    numbers = [m.span() for m in re.finditer(r'-?\d+\.?\d*(e-?\d+)?', text)]
    lines = text.splitlines(keepends=True)
    for _ in range(count):
        kind = rng.integers(4)
        if kind == 0:
            start, end = numbers[rng.integers(len(numbers))]
            yield (text[:start] + HOSTILE_VALUES[rng.integers(len(HOSTILE_VALUES))] + text[end:]).encode()
        elif kind == 1:
            yield ''.join(lines[:(i := rng.integers(len(lines)))] + lines[i + 1:]).encode()
        elif kind == 2:
            i, j = rng.integers(len(lines), size=2)
            yield ''.join(lines[:j] + [lines[i]] + lines[j:]).encode()
        else:
            raw = np.frombuffer(text.encode(), np.uint8).copy()
            raw[rng.integers(raw.size, size=rng.integers(1, 9))] = rng.integers(256, size=1)
            yield raw.tobytes()


def test_fuzzed_camchains_load_or_fail_with_one_line(tmp_path):
    """1000 mutated camchains through the real loader: a rig or one CalibrationError line, nothing else."""
    path = tmp_path / 'fuzz.yaml'
    loaded, refused = 0, 0
    start = time.perf_counter()
    for raw in mutated_camchains(1000):
        path.write_bytes(raw)
        try:
            rig = load_camchain(path, log_warnings=False)
        except CalibrationError as exc:
            message = str(exc)
            assert message.startswith(f'{path}: ') and '\n' not in message and len(message) < 400, message
            refused += 1
            continue
        assert all(np.isfinite(c.T_cam_body).all() and np.isfinite(c.model.intrinsics).all() for c in rig.cameras)
        loaded += 1
    assert loaded + refused == 1000 and loaded > 50 and refused > 500
    assert time.perf_counter() - start < 60


def ros_accepts(name: str) -> bool:
    """rclpy's own verdict for a subscription of `name` by a node in the root namespace."""
    from rclpy.expand_topic_name import expand_topic_name
    from rclpy.validate_full_topic_name import validate_full_topic_name
    from rclpy.validate_topic_name import validate_topic_name
    try:
        validate_topic_name(name)
        validate_full_topic_name(expand_topic_name(name, 'stitcher', '/'))
    except Exception:
        return False
    return True


@pytest.mark.parametrize('topic', ['not a topic!!', '/pano/cam2/', '/pano//cam2', '/pano/2cam/image', '2cam',
                                   '/pano/cam-2', '/pano/kamera\u00e4', '/' + 'a' * 247, '~/image', '{node}/image'])
def test_rostopic_must_be_a_ros_topic_name(tmp_path, capsys, topic):
    """Issue 33 defects 1: calib-check and the loader refuse what rclpy refuses (and private or
    substitution names, which expand differently in camera_group and the stitcher)."""
    path = write(tmp_path, edited('cam2', 'rostopic', topic))
    message = error_of(path)
    assert message.startswith(f'{path}: cam2.rostopic: ')
    assert ros_accepts(topic) == (topic[0] in '~{')
    assert_same_line_in_calib_check(path, message, tmp_path, capsys)
    with pytest.raises(CalibrationError) as info:
        camchain_topics(path)
    assert str(info.value) == message


@pytest.mark.parametrize('topic', ['/pano/cam2/image_raw', 'cam2/image_raw', '/A_b/c9/__d', '/' + 'a' * 246])
def test_valid_ros_topic_names_load(tmp_path, topic):
    assert ros_accepts(topic)
    path = write(tmp_path, edited('cam2', 'rostopic', topic))
    assert load_camchain(path, log_warnings=False).cameras[2].rostopic == topic
    assert camchain_topics(path)[2] == '/' + topic.lstrip('/')  # as a node in the root namespace resolves it


def test_two_cameras_on_one_topic_are_refused(tmp_path, capsys):
    """Issue 33 defect 3: the stitcher refused it, calib-check said nothing."""
    path = write(tmp_path, edited('cam3', 'rostopic', BASE['cam1']['rostopic']))
    message = error_of(path)
    assert message == (f'{path}: cam3.rostopic: pano/cam1/image_raw is also the topic of cam1; '
                       'each camera needs its own topic')
    assert_same_line_in_calib_check(path, message, tmp_path, capsys)
    with pytest.raises(CalibrationError) as info:
        camchain_topics(path)
    assert str(info.value) == message


@pytest.mark.parametrize('stranger', ['camA', 'cam03', 'imu0', 'Cam3'])
def test_camera_keys_are_cam0_to_camN_and_nothing_else(tmp_path, capsys, stranger):
    """Issue 33 defect 4: a misspelt `cam3:` was dropped silently, leaving a three-camera rig."""
    data = copy.deepcopy(BASE)
    data[stranger] = data.pop('cam3')
    path = write(tmp_path, data)
    message = error_of(path)
    assert message == (f'{path}: {stranger}: not a camera key (the top-level keys must be cam0, cam1, ... '
                       'and nothing else)')
    assert_same_line_in_calib_check(path, message, tmp_path, capsys)
    with pytest.raises(CalibrationError) as info:
        camchain_topics(path)
    assert str(info.value) == message


@pytest.mark.parametrize('focal', [1e30, 1e308, 128000.5])
def test_focal_length_has_an_upper_bound_for_the_image_size(tmp_path, capsys, focal):
    """Issue 33 defect 5: 1e30 passed with a numpy RuntimeWarning; the bound is 100 x the larger side."""
    path = write(tmp_path, edited('cam1', 'intrinsics', focal, (1,)))
    message = error_of(path)
    assert message == f'{path}: cam1.intrinsics[1]: focal length fv must be > 0 and <= 128000, got {focal:g}'
    assert_same_line_in_calib_check(path, message, tmp_path, capsys)


@pytest.mark.parametrize('rig', sorted((CALIB.parents[1] / 'docs' / 'rigs').glob('*.yaml')) + [CALIB])
def test_focal_lengths_at_the_bound_load_without_numpy_warnings(tmp_path, rig):
    data = yaml.safe_load(rig.read_text())
    for entry in data.values():
        bound = 100.0 * max(entry['resolution'])
        first_focal = len(entry['intrinsics']) - 4
        entry['intrinsics'][first_focal:first_focal + 2] = [bound, bound]
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        loaded = load_camchain(write(tmp_path, data), log_warnings=False)
    assert [c.model.intrinsics[len(c.model.intrinsics) - 4] for c in loaded.cameras] == \
        [100.0 * max(c.width, c.height) for c in loaded.cameras]
