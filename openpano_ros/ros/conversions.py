"""numpy <-> ROS message conversions, in one place.

The field-level functions (`image_from_fields`, `decode_compressed`, `encode_pixels`,
`encode_jpeg`, `camera_info_fields`) need no ROS installation, so bag replay (rosbags message
objects carry the same field names) and ROS-free tests use them too; the `*_msg` functions import
the sensor_msgs classes when called.

The serialized (CDR) messages of the nodes' raw publish and subscriptions are in ``ros.cdr``.

Images in the core are uint8 RGB (H, W, 3) or mono (H, W).
"""
from __future__ import annotations

import array
import struct
from typing import Any

import cv2
import numpy as np

from openpano_ros.core.geometry.equidistant_fit import fit_equidistant

# ROS Bayer names give the 2x2 pattern from the top-left pixel; OpenCV's codes name the pattern of
# the second row's second and third pixels, hence the shift (as in cv_bridge).
BAYER_TO_RGB = {
    'bayer_rggb8': cv2.COLOR_BayerBG2RGB,
    'bayer_bggr8': cv2.COLOR_BayerRG2RGB,
    'bayer_gbrg8': cv2.COLOR_BayerGR2RGB,
    'bayer_grbg8': cv2.COLOR_BayerGB2RGB,
}
# (row, col) of R, G1, G2, B in the 2x2 cell of each pattern
BAYER_CELLS = {
    'bayer_rggb8': {'R': (0, 0), 'G': ((0, 1), (1, 0)), 'B': (1, 1)},
    'bayer_bggr8': {'R': (1, 1), 'G': ((0, 1), (1, 0)), 'B': (0, 0)},
    'bayer_gbrg8': {'R': (1, 0), 'G': ((0, 0), (1, 1)), 'B': (0, 1)},
    'bayer_grbg8': {'R': (0, 1), 'G': ((0, 0), (1, 1)), 'B': (1, 0)},
}
CHANNELS = {'rgb8': 3, 'bgr8': 3, 'rgba8': 4, 'bgra8': 4, 'mono8': 1, **dict.fromkeys(BAYER_TO_RGB, 1)}
INPUT_ENCODINGS = tuple(CHANNELS)
OUTPUT_ENCODINGS = ('rgb8', 'bgr8', 'mono8', *BAYER_TO_RGB)


def stamp_to_ns(stamp: Any) -> int:
    if isinstance(stamp, (int, np.integer)):
        return int(stamp)
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_ns(msg_or_header: Any) -> int:
    """Header stamp (ns) of a message or header."""
    header = getattr(msg_or_header, 'header', msg_or_header)
    return stamp_to_ns(header.stamp)


def _set_stamp(header: Any, stamp: Any) -> None:
    if isinstance(stamp, (int, np.integer)):
        header.stamp.sec, header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
    else:
        header.stamp = stamp


def _pixel_rows(encoding: str, height: int, width: int, step: int, data: Any) -> np.ndarray:
    channels = CHANNELS[encoding]
    row = width * channels
    step = int(step) or row
    buffer = np.frombuffer(data, np.uint8)
    if step < row or buffer.size < step * (height - 1) + row:
        raise ValueError(f'{encoding} image {width}x{height}: {buffer.size} bytes of data with step {step} '
                         f'(need at least {step * (height - 1) + row})')
    if buffer.size < step * height:  # last row without padding
        buffer = np.concatenate([buffer, np.zeros(step * height - buffer.size, np.uint8)])
    rows = buffer[:step * height].reshape(height, step)[:, :row]
    return rows.reshape(height, width, channels) if channels > 1 else rows


def image_from_fields(encoding: str, height: int, width: int, step: int, data: Any) -> np.ndarray:
    """Image message fields -> uint8 RGB (H, W, 3) or mono (H, W); ValueError for other encodings.

    rgb8 and mono8 come back as views of `data` (no copy) when the rows are not padded.
    """
    name, encoding = str(encoding), str(encoding).lower()
    if encoding not in CHANNELS:
        raise ValueError(f'unsupported image encoding {name!r} (supported: {", ".join(INPUT_ENCODINGS)})')
    height, width = int(height), int(width)
    if height <= 0 or width <= 0:
        raise ValueError(f'{encoding} image has size {width}x{height}')
    pixels = _pixel_rows(encoding, height, width, step, data)
    if encoding in ('rgb8', 'mono8'):
        return pixels
    if encoding == 'bgr8':
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
    if encoding == 'rgba8':
        return cv2.cvtColor(pixels, cv2.COLOR_RGBA2RGB)
    if encoding == 'bgra8':
        return cv2.cvtColor(pixels, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(np.ascontiguousarray(pixels), BAYER_TO_RGB[encoding])


MAX_DECODE_SIDE = 16384  # larger sides are refused before decoding when no expected size is given
_PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def compressed_size(data: Any) -> tuple[int, int]:
    """(width, height) declared by a PNG (IHDR) or JPEG (SOF) header; ValueError for other or broken data."""
    head = memoryview(data).cast('B')
    if bytes(head[:8]) == _PNG_MAGIC:
        if len(head) < 24 or bytes(head[12:16]) != b'IHDR':
            raise ValueError(f'cannot decode compressed image: PNG without an IHDR header ({len(head)} bytes)')
        width, height = struct.unpack('>II', head[16:24])
        return int(width), int(height)
    if bytes(head[:2]) != b'\xff\xd8':
        start = bytes(head[:4]).hex(' ') or 'empty'
        raise ValueError(f'cannot decode compressed image: neither PNG nor JPEG (starts {start})')
    pos = 2
    while pos + 4 <= len(head):
        if head[pos] != 0xFF:
            raise ValueError(f'cannot decode compressed image: JPEG marker expected at byte {pos}')
        marker = head[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            pos += 2
            continue
        if marker in (0xD9, 0xDA):
            break  # end of image / start of scan before a frame header
        length = struct.unpack('>H', head[pos + 2:pos + 4])[0]
        if marker in _JPEG_SOF:
            if length < 7 or pos + 9 > len(head):
                break
            height, width = struct.unpack('>HH', head[pos + 5:pos + 9])
            return int(width), int(height)
        pos += 2 + length
    raise ValueError(f'cannot decode compressed image: JPEG without a frame header ({len(head)} bytes)')


def decode_compressed(format: str, data: Any,  # noqa: A002 (message field name)
                      max_size: tuple[int, int] | None = None) -> np.ndarray:
    """CompressedImage fields (JPEG / PNG) -> uint8 RGB (H, W, 3) or mono (H, W); ValueError if undecodable.

    The size in the PNG/JPEG header is checked before anything is decoded: an image wider or taller
    than ``max_size`` (width, height; default `MAX_DECODE_SIDE` on each side) is refused.
    """
    fmt = str(format or '').lower()
    if 'compresseddepth' in fmt:
        raise ValueError(f'compressed depth images are not supported (format {format!r})')
    buffer = np.frombuffer(data, np.uint8)
    width, height = compressed_size(buffer)
    limit_w, limit_h = max_size or (MAX_DECODE_SIDE, MAX_DECODE_SIDE)
    if not (0 < width <= limit_w and 0 < height <= limit_h):
        raise ValueError(f'compressed image declares {width}x{height}, expected at most {limit_w}x{limit_h} '
                         f'(format {format!r}, {buffer.size} bytes); not decoded')
    image = cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f'cannot decode compressed image (format {format!r}, {buffer.size} bytes)')
    if image.dtype != np.uint8:
        raise ValueError(f'compressed image decodes to {image.dtype}, expected 8-bit (format {format!r})')
    if image.ndim == 2:
        # a mono JPEG of a Bayer stream ("bayer_rggb8; jpeg compressed mono8")
        for name, code in BAYER_TO_RGB.items():
            if fmt.startswith(name):
                return cv2.cvtColor(image, code)
        return image
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def mosaic(rgb: np.ndarray, encoding: str) -> np.ndarray:
    """RGB (H, W, 3) -> single-channel Bayer mosaic of `encoding` (e.g. for simulated raw sensors)."""
    cells = BAYER_CELLS[encoding]
    out = np.empty(rgb.shape[:2], np.uint8)
    r, b = cells['R'], cells['B']
    out[r[0]::2, r[1]::2] = rgb[r[0]::2, r[1]::2, 0]
    out[b[0]::2, b[1]::2] = rgb[b[0]::2, b[1]::2, 2]
    for g in cells['G']:
        out[g[0]::2, g[1]::2] = rgb[g[0]::2, g[1]::2, 1]
    return out


def encode_pixels(image: np.ndarray, encoding: str = 'rgb8') -> np.ndarray:
    """Core image (RGB or mono) -> contiguous uint8 pixels of `encoding`."""
    if image.dtype != np.uint8:
        raise ValueError(f'images must be uint8, got {image.dtype}')
    mono = image.ndim == 2
    if encoding == 'rgb8':
        out = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if mono else image
    elif encoding == 'bgr8':
        out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR if mono else cv2.COLOR_RGB2BGR)
    elif encoding == 'mono8':
        out = image if mono else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    elif encoding in BAYER_CELLS:
        out = mosaic(cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if mono else image, encoding)
    else:
        raise ValueError(f'cannot publish encoding {encoding!r} (supported: {", ".join(OUTPUT_ENCODINGS)})')
    return np.ascontiguousarray(out)


def _byte_array(pixels: np.ndarray) -> array.array:
    """One copy of the pixel buffer into the array.array that message classes store."""
    data = array.array('B')
    data.frombytes(np.ascontiguousarray(pixels).data)
    return data


def image_to_msg(image: np.ndarray, stamp: Any, frame_id: str, encoding: str = 'rgb8'):
    """Core image -> sensor_msgs/Image of `encoding`; stamp as ns int or builtin_interfaces/Time."""
    from sensor_msgs.msg import Image
    pixels = encode_pixels(image, encoding)
    msg = Image()
    _set_stamp(msg.header, stamp)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(pixels.shape[0]), int(pixels.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(pixels.strides[0])
    msg.data = _byte_array(pixels)
    return msg


def msg_to_image(msg: Any) -> np.ndarray:
    """sensor_msgs/Image (rclpy or rosbags) -> RGB or mono numpy image (step padding removed)."""
    return image_from_fields(msg.encoding, msg.height, msg.width, msg.step, msg.data)


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """Core image -> JPEG bytes."""
    bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buffer = cv2.imencode('.jpg', bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError('JPEG encoding failed')
    return buffer.tobytes()


def jpeg_format(image: np.ndarray) -> str:
    return 'mono8; jpeg compressed mono8' if image.ndim == 2 else 'rgb8; jpeg compressed bgr8'


def compressed_to_msg(image: np.ndarray, stamp: Any, frame_id: str, quality: int = 90):
    """Core image -> sensor_msgs/CompressedImage (JPEG; image_transport's format string)."""
    from sensor_msgs.msg import CompressedImage
    msg = CompressedImage()
    _set_stamp(msg.header, stamp)
    msg.header.frame_id = frame_id
    msg.format = jpeg_format(image)
    msg.data = _byte_array(np.frombuffer(encode_jpeg(image, quality), np.uint8))
    return msg


def compressed_msg_to_image(msg: Any) -> np.ndarray:
    return decode_compressed(msg.format, msg.data)


def camera_info_fields(camera: Any) -> dict:
    """CameraInfo fields of a rig camera, in models image_geometry supports.

    pinhole-equidistant -> 'equidistant', D = k1..k4; pinhole-radtan / pinhole-none -> 'plumb_bob',
    D = k1, k2, p1, p2, 0; omni, ds and eucm -> 'equidistant' fitted over the camera's field of view
    (`equidistant_fit`: fx, fy, cx, cy and D = k1..k4 refitted; the exact model is in the camchain).
    K holds fx, fy, cx, cy; R is identity; P = [K | 0].
    """
    model = camera.model
    fu, fv, cu, cv = (float(v) for v in model.intrinsics[-4:])
    coeffs = [float(v) for v in model.distortion]
    if model.kalibr_model != 'pinhole':
        fit = fit_equidistant(model)
        name, d, (fu, fv, cu, cv) = 'equidistant', list(fit.k), (fit.fx, fit.fy, fit.cx, fit.cy)
    elif model.kalibr_distortion == 'equidistant':
        name, d = 'equidistant', coeffs[:4]
    else:
        name, d = 'plumb_bob', (coeffs + [0.0] * 4)[:4] + [0.0]
    return dict(width=int(model.width), height=int(model.height), distortion_model=name, d=d,
                k=[fu, 0.0, cu, 0.0, fv, cv, 0.0, 0.0, 1.0],
                r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p=[fu, 0.0, cu, 0.0, 0.0, fv, cv, 0.0, 0.0, 0.0, 1.0, 0.0])


def camera_info_from_camera(camera: Any, stamp: Any, frame_id: str):
    """sensor_msgs/CameraInfo of a rig camera (see `camera_info_fields`)."""
    return camera_info_msg(camera_info_fields(camera), stamp, frame_id)


def camera_info_msg(fields: dict, stamp: Any, frame_id: str):
    """sensor_msgs/CameraInfo from `camera_info_fields` (computed once per camera by publishers)."""
    from sensor_msgs.msg import CameraInfo
    msg = CameraInfo()
    _set_stamp(msg.header, stamp)
    msg.header.frame_id = frame_id
    msg.width, msg.height = fields['width'], fields['height']
    msg.distortion_model = fields['distortion_model']
    msg.d = fields['d']
    msg.k, msg.r, msg.p = fields['k'], fields['r'], fields['p']
    return msg


def pinhole_info_fields(width: int, height: int, k: np.ndarray) -> dict:
    """CameraInfo fields of an undistorted pinhole view (perspective sectors): plumb_bob, D = 0, P = [K | 0]."""
    kk = [float(v) for v in np.asarray(k, float).ravel()]
    return dict(width=int(width), height=int(height), distortion_model='plumb_bob', d=[0.0] * 5, k=kk,
                r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p=[kk[0], 0.0, kk[2], 0.0, 0.0, kk[4], kk[5], 0.0, 0.0, 0.0, 1.0, 0.0])


def pinhole_info_msg(width: int, height: int, k: np.ndarray, stamp: Any, frame_id: str):
    """CameraInfo of an undistorted pinhole view (perspective sectors)."""
    return camera_info_msg(pinhole_info_fields(width, height, k), stamp, frame_id)
