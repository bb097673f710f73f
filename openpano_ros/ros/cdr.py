"""Serialized (CDR) ROS 2 messages, read and written directly for rclpy's raw publish and raw
subscriptions: the pixels are copied once into a serialized sensor_msgs/Image and parsed back as a
view, where message classes copy them into and out of Python objects. Also the PoseStamped,
CameraInfo and NavSatFix messages the nodes and the bags use (one wire format, one set of byte-level
tests).
"""
from __future__ import annotations

import struct
from typing import Any, NamedTuple

import numpy as np

from openpano_ros.core.navigation.rig_poses import Mounting, Pose
from openpano_ros.ros.conversions import encode_jpeg, encode_pixels, jpeg_format, stamp_to_ns

_CDR_LE = b'\x00\x01\x00\x00'  # encapsulation: plain CDR, little endian
_CDR_BE = b'\x00\x00\x00\x00'


class ImageFields(NamedTuple):
    """sensor_msgs/Image parsed from CDR; `stamp` in ns, `data` a view of the serialized bytes."""

    stamp: int
    frame_id: str
    height: int
    width: int
    encoding: str
    step: int
    data: memoryview


class CompressedFields(NamedTuple):
    """sensor_msgs/CompressedImage parsed from CDR; `stamp` in ns, `data` a view."""

    stamp: int
    frame_id: str
    format: str
    data: memoryview


def _pad(body: bytearray, align: int) -> bytearray:
    body += b'\0' * (-len(body) % align)
    return body


def _put_string(body: bytearray, text: str) -> None:
    raw = text.encode() + b'\0'
    _pad(body, 4).extend(struct.pack('<I', len(raw)) + raw)


def _cdr_header(stamp: Any, frame_id: str) -> bytearray:
    body = bytearray(struct.pack('<iI', *divmod(stamp_to_ns(stamp), 1_000_000_000)))
    _put_string(body, frame_id)
    return body


def serialize_image(image: np.ndarray, stamp: Any, frame_id: str, encoding: str = 'rgb8') -> bytes:
    """Core image -> CDR bytes of sensor_msgs/Image of `encoding` (for `Publisher.publish(bytes)`)."""
    pixels = encode_pixels(image, encoding)
    body = _pad(_cdr_header(stamp, frame_id), 4)
    body += struct.pack('<II', pixels.shape[0], pixels.shape[1])
    _put_string(body, encoding)
    body.append(0)  # is_bigendian
    _pad(body, 4).extend(struct.pack('<II', pixels.strides[0], pixels.nbytes))
    return b''.join((_CDR_LE, body, pixels.data))


def serialize_compressed(image: np.ndarray, stamp: Any, frame_id: str, quality: int = 90) -> bytes:
    """Core image -> CDR bytes of a JPEG sensor_msgs/CompressedImage (see `compressed_to_msg`)."""
    body = _cdr_header(stamp, frame_id)
    _put_string(body, jpeg_format(image))
    jpeg = encode_jpeg(image, quality)
    _pad(body, 4).extend(struct.pack('<I', len(jpeg)))
    return b''.join((_CDR_LE, body, jpeg))


def _put_float64s(body: bytearray, values: Any) -> None:
    values = [float(v) for v in values]
    _pad(body, 8).extend(struct.pack(f'<{len(values)}d', *values))


def serialize_camera_info(fields: dict, stamp: Any, frame_id: str) -> bytes:
    """CDR bytes of sensor_msgs/CameraInfo from `camera_info_fields` / `pinhole_info_fields` (no binning, no ROI)."""
    body = _pad(_cdr_header(stamp, frame_id), 4)
    body += struct.pack('<II', int(fields['height']), int(fields['width']))
    _put_string(body, fields['distortion_model'])
    _pad(body, 4).extend(struct.pack('<I', len(fields['d'])))
    for name in ('d', 'k', 'r', 'p'):
        _put_float64s(body, fields[name])
    _pad(body, 4).extend(struct.pack('<6I', 0, 0, 0, 0, 0, 0))  # binning_x, binning_y, roi offsets and size
    body.append(0)  # roi.do_rectify
    return _CDR_LE + bytes(body)


def serialize_pose_stamped(stamp: Any, frame_id: str, position: Any, orientation_xyzw: Any) -> bytes:
    """CDR bytes of geometry_msgs/PoseStamped (position in m, quaternion x, y, z, w)."""
    body = _cdr_header(stamp, frame_id)
    _put_float64s(body, [*position, *orientation_xyzw])
    return _CDR_LE + bytes(body)


def serialize_rig_pose(stamp: Any, pose: Pose) -> bytes:
    """CDR bytes of the PoseStamped (frame 'map') of the FLU body that a rig pose has through the
    default mounting: nav_bridge's /pano/nav/pose convention."""
    quaternion, position = Mounting().flu_pose(pose)
    return serialize_pose_stamped(stamp, 'map', position, quaternion)


def pose_fields(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion x, y, z, w) of a geometry_msgs/PoseStamped."""
    o, q = msg.pose.position, msg.pose.orientation
    return np.array([o.x, o.y, o.z]), np.array([q.x, q.y, q.z, q.w])


def serialize_nav_sat_fix(stamp: Any, frame_id: str, status: int, service: int, lat_lon_alt: Any,
                          covariance: Any = (0.0,) * 9, covariance_type: int = 0) -> bytes:
    """CDR bytes of sensor_msgs/NavSatFix (deg, deg, m; covariance in m^2, row-major ENU)."""
    body = _cdr_header(stamp, frame_id)
    body.extend(struct.pack('<b', int(status)))
    _pad(body, 2).extend(struct.pack('<H', int(service)))
    _put_float64s(body, [*lat_lon_alt, *covariance])
    body.append(int(covariance_type))
    return _CDR_LE + bytes(body)


class _CdrReader:
    """Sequential reader of a CDR message body with bounds checks.

    The encapsulation header is a 2-byte representation (plain CDR, big or little endian) and 2
    option bytes, which are ignored (XTypes keeps the end padding there, e.g. ``00 01 00 03``).
    """

    def __init__(self, raw: Any, what: str) -> None:
        self.view = memoryview(raw).cast('B')
        self.what = what
        if len(self.view) < 4 or bytes(self.view[:2]) not in (_CDR_LE[:2], _CDR_BE[:2]):
            kind = bytes(self.view[:2]).hex(' ') if len(self.view) >= 2 else 'none'
            raise ValueError(f'{what}: not a plain-CDR serialized message (representation {kind}, '
                             f'{len(self.view)} bytes)')
        self.order = '<' if self.view[1] else '>'
        self.pos = 0  # in the body, after the 4-byte encapsulation

    def take(self, size: int, align: int = 1) -> memoryview:
        self.pos += -self.pos % align
        start = 4 + self.pos
        if size < 0 or start + size > len(self.view):
            raise ValueError(f'{self.what}: serialized message truncated ({len(self.view)} bytes)')
        self.pos += size
        return self.view[start:start + size]

    def uint32(self) -> int:
        return struct.unpack(self.order + 'I', self.take(4, 4))[0]

    def string(self) -> str:
        return bytes(self.take(self.uint32())).rstrip(b'\0').decode(errors='replace')

    def stamp(self) -> int:
        sec, nanosec = struct.unpack(self.order + 'iI', self.take(8, 4))
        return sec * 1_000_000_000 + nanosec


def parse_image(raw: Any) -> ImageFields:
    """CDR bytes of sensor_msgs/Image -> `ImageFields` (no pixel copy); ValueError if malformed."""
    r = _CdrReader(raw, 'sensor_msgs/Image')
    stamp, frame_id = r.stamp(), r.string()
    height, width = r.uint32(), r.uint32()
    encoding = r.string()
    r.take(1)  # is_bigendian: irrelevant for 8-bit encodings
    step = r.uint32()
    data = r.take(r.uint32())
    return ImageFields(stamp, frame_id, height, width, encoding, step, data)


def parse_compressed(raw: Any) -> CompressedFields:
    """CDR bytes of sensor_msgs/CompressedImage -> `CompressedFields`; ValueError if malformed."""
    r = _CdrReader(raw, 'sensor_msgs/CompressedImage')
    stamp, frame_id = r.stamp(), r.string()
    fmt = r.string()
    return CompressedFields(stamp, frame_id, fmt, r.take(r.uint32()))
