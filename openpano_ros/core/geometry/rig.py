"""Multi-camera rig from a Kalibr camchain YAML.

Frames
- Camera frames are Kalibr optical frames (x right, y down, z forward).
- Body frame B (the ERP frame): origin at the optical centre of cam0; axes x right, y down,
  z forward, so the ERP centre column looks forward and the top row up.
  * `body_frame='imu'` (the default whenever cam0 has `T_cam_imu`): forward, left, up of B are
    the IMU's x, y, z (REP-103), i.e. B = (-y_imu, -z_imu, x_imu).
  * `body_frame='cam0'` (the default without `T_cam_imu`): B is cam0's optical frame.
  * `body_rpy_deg` then turns B by roll (about forward), pitch (about right) and yaw (about
    down: positive yaw moves the ERP centre to the right), applied yaw first.
- Inter-camera extrinsics come from the `T_cn_cnm1` chain; `T_cam_imu` fills in a camera
  without `T_cn_cnm1` and is otherwise only compared with the chain (a warning when they
  disagree by more than 0.5 degrees or 1 cm). The chain wins.

Optional per-camera keys beyond Kalibr's: `mask` (image path, relative to the camchain file;
non-zero = valid), `vignetting` (a flat field: a grey image of the lens's fall-off at the calibration
resolution, relative to the camchain file; `flat_field`), `upside_down` (the driver delivers the image
rotated by 180 degrees with respect to the calibration), `fov_deg` (field-of-view limit, default 200).

Validation: the file is read with the bounded YAML of `camchain_yaml`; every number must be a
finite number (booleans are not) within its model's range (`camera_models.make_camera_model`);
transforms must be rigid (|R^T R - I| <= 1e-6, det R > 0, last row 0 0 0 1) with translations
within 1 km; the top-level keys are cam0..camN and nothing else; each `rostopic` is a ROS 2
topic name (`topic_names`) of its own camera. Every error is one line 'file: camN.key[i]: problem'.
Coverage and overlap problems are warnings (`coverage.check_coverage`), in `Rig.warnings` and logged.
"""
from __future__ import annotations

import hashlib
import logging
import math
import numbers
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal, overload

import cv2
import numpy as np
import yaml

from openpano_ros.core.geometry.camchain_yaml import CalibrationError, load_yaml_file, show
from openpano_ros.core.geometry.camera_models import DEFAULT_FOV_DEG, CameraModel, make_camera_model
from openpano_ros.core.geometry.coverage import CoverageCheck, check_coverage
from openpano_ros.core.geometry.flat_field import FlatField, read_flat_field
from openpano_ros.core.geometry.topic_names import topic_name_problem

LOG = logging.getLogger(__name__)
MAX_ROTATION_DISAGREEMENT_DEG = 0.5
MAX_TRANSLATION_DISAGREEMENT_M = 0.01
MAX_ORTHONORMALITY_ERROR = 1e-6
MAX_TRANSLATION_M = 1000.0
MAX_CAMERAS = 64
# B axes (right, down, forward) expressed in the IMU frame (forward, left, up)
R_BODY_FROM_IMU = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera of the rig."""

    name: str
    model: CameraModel
    T_cam_body: np.ndarray
    rostopic: str = ''
    mask: np.ndarray | None = None
    upside_down: bool = False
    flat_field: FlatField | None = None

    @property
    def width(self) -> int:
        return self.model.width

    @property
    def height(self) -> int:
        return self.model.height

    @property
    def center_body(self) -> np.ndarray:
        """Optical centre in B (metres)."""
        return -self.T_cam_body[:3, :3].T @ self.T_cam_body[:3, 3]

    @property
    def axis_body(self) -> np.ndarray:
        """Unit optical axis in B."""
        return self.T_cam_body[2, :3].copy()

    def check_image_shape(self, shape: tuple[int, ...], source: str = '') -> None:
        """Raise ValueError naming the camera when an image does not match the calibration."""
        if len(shape) < 2 or shape[0] != self.height or shape[1] != self.width:
            where = f' ({source})' if source else ''
            got = f'{shape[1]}x{shape[0]}' if len(shape) >= 2 else str(shape)
            raise ValueError(f'{self.name}{where}: image is {got}, calibration resolution is '
                             f'{self.width}x{self.height}')

    def scaled(self, factor: float) -> Camera:
        size = (round(self.width * factor), round(self.height * factor))
        mask = None
        if self.mask is not None:
            mask = cv2.resize(self.mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        flat = None if self.flat_field is None else self.flat_field.scaled(size)
        return replace(self, model=self.model.scaled(factor), mask=mask, flat_field=flat)


@dataclass(frozen=True, eq=False)
class Rig:
    """Cameras with extrinsics in the body frame B; `fingerprint` identifies the calibration."""

    cameras: tuple[Camera, ...]
    body_frame: str
    source: str = ''
    fingerprint: str = ''
    warnings: tuple[str, ...] = field(default_factory=tuple)
    # camera name -> (rotation deg, translation m) between T_cam_imu and the T_cn_cnm1 chain
    imu_disagreement: dict[str, tuple[float, float]] = field(default_factory=dict)
    coverage: CoverageCheck | None = None

    def __len__(self) -> int:
        return len(self.cameras)

    def scaled(self, factor: float) -> Rig:
        """The rig with every image resampled by `factor` (for fast tests and previews)."""
        return replace(self, cameras=tuple(c.scaled(factor) for c in self.cameras),
                       fingerprint=f'{self.fingerprint}@{factor:g}')

    def rotations_perturbed(self, degrees: float, seed: int = 0) -> Rig:
        """The rig with each camera turned by `degrees` about its optical centre, about an axis drawn
        at random (seeded): a calibration that is slightly off, for evaluation."""
        rng = np.random.default_rng(seed)
        cameras = []
        for cam in self.cameras:
            axis = rng.normal(size=3)
            turn, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(degrees))
            transform = cam.T_cam_body.copy()
            transform[:3, :3] = turn @ cam.T_cam_body[:3, :3]
            transform[:3, 3] = -transform[:3, :3] @ cam.center_body
            cameras.append(replace(cam, T_cam_body=transform))
        return replace(self, cameras=tuple(cameras),
                       fingerprint=f'{self.fingerprint}|turned {degrees:g} deg seed {seed}')

    def camera(self, name: str) -> Camera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f'{self.source}: no camera {name!r} (have {[c.name for c in self.cameras]})')


def rotation_angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))


def body_rotation(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """Rotation taking B-frame vectors to the turned B frame (yaw about y, pitch about x, roll about z)."""
    r, p, y = np.radians([roll_deg, pitch_deg, yaw_deg])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    return (rz @ rx @ ry).T


def _invert(t: np.ndarray) -> np.ndarray:
    inv = np.eye(4)
    inv[:3, :3] = t[:3, :3].T
    inv[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return inv


def _camera_names(data: dict, where: str) -> list[str]:
    """cam0..camN in order; any other top-level key (`camA`, `cam01`, `imu0`) is refused."""
    names = sorted((k for k in data if re.fullmatch(r'cam(0|[1-9]\d*)', str(k))), key=lambda k: int(k[3:]))
    strangers = [str(k) for k in data if k not in names]
    if strangers:
        raise CalibrationError(f'{where}: {strangers[0]}: not a camera key (the top-level keys must be '
                               'cam0, cam1, ... and nothing else)')
    if not names:
        raise CalibrationError(f'{where}: no camera entries (expected keys cam0, cam1, ...)')
    if len(names) > MAX_CAMERAS:
        raise CalibrationError(f'{where}: {len(names)} cameras, at most {MAX_CAMERAS} are supported')
    expected = [f'cam{i}' for i in range(len(names))]
    if names != expected:
        missing = sorted(set(expected) - set(names), key=lambda k: int(k[3:]))
        raise CalibrationError(f'{where}: camera {missing[0]} is missing (cameras must be cam0..cam{len(names) - 1})')
    return names


class _CamReader:
    """Typed access to one camera's keys with errors that name file, camera and key."""

    def __init__(self, where: str, name: str, entry: object) -> None:
        if not isinstance(entry, dict):
            raise CalibrationError(f'{where}: {name} must be a mapping, got {type(entry).__name__}')
        self.where, self.name, self.entry = where, name, entry

    def error(self, key: str, message: str) -> CalibrationError:
        return CalibrationError(f'{self.where}: {self.name}.{key}: {message}')

    def has(self, key: str) -> bool:
        return self.entry.get(key) is not None

    def number(self, key: str, value: object) -> float:
        """`value` as a finite float; booleans, strings and lists are refused."""
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise self.error(key, f'must be a number, got {show(value)}')
        try:
            number = float(value)
        except OverflowError:
            number = math.inf
        if not math.isfinite(number):
            raise self.error(key, f'must be a finite number, got {show(value)}')
        return number

    @overload
    def vector(self, key: str, length: int | None = None, required: Literal[True] = True) -> list[float]: ...

    @overload
    def vector(self, key: str, length: int | None = None, *, required: bool) -> list[float] | None: ...

    def vector(self, key: str, length: int | None = None, required: bool = True) -> list[float] | None:
        if not self.has(key):
            if required:
                raise self.error(key, 'missing key')
            return None
        value = self.entry[key]
        if not isinstance(value, list):
            raise self.error(key, f'must be a list of numbers, got {show(value)}')
        if length is not None and len(value) != length:
            raise self.error(key, f'expected {length} values, got {len(value)}')
        return [self.number(f'{key}[{i}]', v) for i, v in enumerate(value)]

    def scalar(self, key: str, default: float) -> float:
        return self.number(key, self.entry[key]) if self.has(key) else default

    def text(self, key: str, required: bool = True, default: str = '') -> str:
        if not self.has(key):
            if required:
                raise self.error(key, 'missing key')
            return default
        value = self.entry[key]
        if not isinstance(value, str):
            raise self.error(key, f'must be a string, got {show(value)}')
        return value

    def transform(self, key: str) -> np.ndarray | None:
        if not self.has(key):
            return None
        rows = self.entry[key]
        if not (isinstance(rows, list) and len(rows) == 4 and all(isinstance(r, list) and len(r) == 4 for r in rows)):
            raise self.error(key, f'must be a 4x4 matrix (4 rows of 4 numbers), got {show(rows)}')
        t = np.array([[self.number(f'{key}[{i}][{j}]', v) for j, v in enumerate(row)] for i, row in enumerate(rows)])
        for i in range(3):
            if abs(t[i, 3]) > MAX_TRANSLATION_M:
                raise self.error(f'{key}[{i}][3]', f'translation must be within +-{MAX_TRANSLATION_M:g} m, '
                                                   f'got {t[i, 3]:g}')
        rot = t[:3, :3]
        deviation = float(np.abs(rot.T @ rot - np.eye(3)).max())
        det = float(np.linalg.det(rot))
        if deviation > MAX_ORTHONORMALITY_ERROR or det < 0 or not np.allclose(t[3], [0, 0, 0, 1], rtol=0, atol=1e-9):
            raise self.error(key, f'not a rigid transform (|R^T R - I| = {deviation:.2g}, at most '
                                  f'{MAX_ORTHONORMALITY_ERROR:g}; det R = {det:.3f}; last row {t[3].tolist()})')
        # re-orthonormalize the printed rotation
        u, _, vt = np.linalg.svd(rot)
        t[:3, :3] = u @ vt
        return t


def _read_model(cam: _CamReader) -> CameraModel:
    camera_model = cam.text('camera_model')
    distortion_model = cam.text('distortion_model', required=False, default='none')
    intrinsics = cam.vector('intrinsics')
    distortion = cam.vector('distortion_coeffs', required=False) or []
    resolution = cam.vector('resolution', length=2)
    fov = cam.scalar('fov_deg', DEFAULT_FOV_DEG)
    try:
        return make_camera_model(camera_model, intrinsics, distortion_model, distortion, resolution, fov)
    except ValueError as exc:
        key, _, message = str(exc).partition(': ')
        raise cam.error(key, message) from None


def _read_mask(cam: _CamReader, base_dir: Path, model: CameraModel) -> np.ndarray | None:
    if not cam.has('mask'):
        return None
    path = base_dir / cam.text('mask')
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise cam.error('mask', f'cannot read mask image {path}')
    if image.shape != (model.height, model.width):
        raise cam.error('mask', f'mask {path} is {image.shape[1]}x{image.shape[0]}, '
                                f'resolution is {model.width}x{model.height}')
    return image > 0


def _read_flat_field(cam: _CamReader, base_dir: Path, model: CameraModel) -> FlatField | None:
    if not cam.has('vignetting'):
        return None
    try:
        return read_flat_field(base_dir / cam.text('vignetting'), model.width, model.height)
    except ValueError as exc:
        raise cam.error('vignetting', str(exc)) from None


def _read_rostopic(cam: _CamReader, required: bool) -> str:
    """The camera's `rostopic`, a valid ROS 2 topic name (`topic_names`), or '' when absent and optional."""
    topic = cam.text('rostopic', required=required)
    if cam.has('rostopic') and not topic.strip():
        raise cam.error('rostopic', 'empty topic name')
    if topic and (problem := topic_name_problem(topic)) is not None:
        raise cam.error('rostopic', problem)
    return topic


def _check_one_topic_per_camera(where: str, names: list[str], topics: list[str]) -> None:
    first: dict[str, str] = {}
    for name, topic in zip(names, topics):
        if topic and topic in first:
            raise CalibrationError(f'{where}: {name}.rostopic: {topic} is also the topic of {first[topic]}; '
                                   'each camera needs its own topic')
        first.setdefault(topic, name)


def rig_from_dict(data: object, where: str = '<camchain>', base_dir: Path | str = '.',
                  body_frame: str = 'auto', body_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
                  fingerprint: str = '', log_warnings: bool = True) -> Rig:
    """Build a rig from a parsed camchain (see module docstring for frames and keys)."""
    if not isinstance(data, dict):
        raise CalibrationError(f'{where}: top level must be a mapping of cam0, cam1, ...')
    if body_frame not in ('auto', 'imu', 'cam0'):
        raise CalibrationError(f'{where}: body_frame must be auto, imu or cam0, got {body_frame!r}')
    names = _camera_names(data, where)
    readers = [_CamReader(where, name, data[name]) for name in names]
    models = [_read_model(cam) for cam in readers]
    topics = [_read_rostopic(cam, required=False) for cam in readers]
    _check_one_topic_per_camera(where, names, topics)
    t_imu = [cam.transform('T_cam_imu') for cam in readers]
    warnings: list[str] = []
    disagreement: dict[str, tuple[float, float]] = {}

    t_ci_c0 = [np.eye(4)]
    for i, cam in enumerate(readers[1:], start=1):
        chain = cam.transform('T_cn_cnm1')
        if chain is not None:
            t_ci_c0.append(chain @ t_ci_c0[-1])
        elif t_imu[i] is not None and t_imu[0] is not None:
            t_ci_c0.append(t_imu[i] @ _invert(t_imu[0]))
        else:
            raise cam.error('T_cn_cnm1', 'missing key (and no T_cam_imu on this camera and cam0 to derive it)')
        if chain is not None and t_imu[i] is not None and t_imu[0] is not None:
            from_imu = t_imu[i] @ _invert(t_imu[0])
            rot_err = rotation_angle_deg(from_imu[:3, :3].T @ t_ci_c0[i][:3, :3])
            trans_err = float(np.linalg.norm(from_imu[:3, 3] - t_ci_c0[i][:3, 3]))
            disagreement[cam.name] = (rot_err, trans_err)
            if rot_err > MAX_ROTATION_DISAGREEMENT_DEG or trans_err > MAX_TRANSLATION_DISAGREEMENT_M:
                warnings.append(f'{where}: {cam.name}: T_cam_imu and the T_cn_cnm1 chain disagree by '
                                f'{rot_err:.2f} deg / {trans_err * 100:.1f} cm; using the chain')

    resolved = ('imu' if t_imu[0] is not None else 'cam0') if body_frame == 'auto' else body_frame
    if resolved == 'imu':
        if t_imu[0] is None:
            raise readers[0].error('T_cam_imu', 'missing key (needed for body_frame=imu)')
        r_body_c0 = R_BODY_FROM_IMU @ t_imu[0][:3, :3].T
    else:
        r_body_c0 = np.eye(3)
    r_body_c0 = body_rotation(*body_rpy_deg) @ r_body_c0
    t_c0_body = np.eye(4)
    t_c0_body[:3, :3] = r_body_c0.T

    cameras = []
    for cam, model, t_c, topic in zip(readers, models, t_ci_c0, topics):
        upside_down = cam.entry.get('upside_down', False)
        if not isinstance(upside_down, bool):
            raise cam.error('upside_down', f'must be true or false, got {show(upside_down)}')
        cameras.append(Camera(name=cam.name, model=model, T_cam_body=t_c @ t_c0_body,
                              rostopic=topic,
                              mask=_read_mask(cam, Path(base_dir), model), upside_down=upside_down,
                              flat_field=_read_flat_field(cam, Path(base_dir), model)))
    coverage = check_coverage(cameras, where)
    warnings.extend(coverage.warnings)
    for message in warnings if log_warnings else ():
        LOG.warning(message)
    if not fingerprint:
        fingerprint = hashlib.sha256(yaml.safe_dump(data, sort_keys=True).encode()).hexdigest()[:16]
    rpy = ','.join(f'{a:g}' for a in body_rpy_deg)
    return Rig(tuple(cameras), resolved, where, f'{fingerprint}:{resolved}:{rpy}', tuple(warnings), disagreement,
               coverage)


def load_camchain(path: str | Path, body_frame: str = 'auto',
                  body_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0), log_warnings: bool = True) -> Rig:
    """Load a Kalibr camchain file; every error is one line naming the file, camera and key."""
    path = Path(path)
    data, raw = load_yaml_file(path)
    digest = hashlib.sha256(raw).hexdigest()[:16]
    return rig_from_dict(data, str(path), path.parent, body_frame, body_rpy_deg, digest, log_warnings)


def camchain_rostopics(path: str | Path) -> list[str]:
    """`rostopic` of cam0, cam1, ... of a Kalibr camchain file (its other keys are not read)."""
    data, _ = load_yaml_file(path)
    where = str(path)
    if not isinstance(data, dict):
        raise CalibrationError(f'{where}: top level must be a mapping of cam0, cam1, ...')
    names = _camera_names(data, where)
    topics = [_read_rostopic(_CamReader(where, name, data[name]), required=True) for name in names]
    _check_one_topic_per_camera(where, names, topics)
    return topics
