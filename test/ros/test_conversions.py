"""numpy <-> message conversions: encodings, step padding, Bayer, JPEG/PNG, CameraInfo, CDR bytes."""
import subprocess
import sys

import cv2
import numpy as np
import pytest

from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.paths import default_calib
from openpano_ros.ros import cdr
from openpano_ros.ros import conversions as conv


def _rgb(h=6, w=8, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'rgba8', 'bgra8'])
def test_colour_encodings_round_trip_to_rgb(encoding):
    rgb = _rgb()
    pixels = {'rgb8': rgb, 'bgr8': rgb[..., ::-1],
              'rgba8': np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)]),
              'bgra8': np.dstack([rgb[..., ::-1], np.full(rgb.shape[:2], 7, np.uint8)])}[encoding]
    pixels = np.ascontiguousarray(pixels)
    out = conv.image_from_fields(encoding, 6, 8, pixels.strides[0], pixels.tobytes())
    np.testing.assert_array_equal(out, rgb)


def test_step_padding_is_removed():
    rgb = _rgb(5, 7)
    padded = np.zeros((5, 7 * 3 + 11), np.uint8)
    padded[:, :21] = rgb.reshape(5, 21)
    out = conv.image_from_fields('rgb8', 5, 7, 32, padded.tobytes())
    np.testing.assert_array_equal(out, rgb)
    mono = np.arange(5 * 7, dtype=np.uint8).reshape(5, 7)
    buf = np.zeros((5, 9), np.uint8)
    buf[:, :7] = mono
    np.testing.assert_array_equal(conv.image_from_fields('mono8', 5, 7, 9, buf.tobytes()), mono)


def test_short_data_and_unknown_encoding_raise():
    with pytest.raises(ValueError, match='16UC1'):
        conv.image_from_fields('16UC1', 2, 2, 4, bytes(8))
    with pytest.raises(ValueError, match='bytes'):
        conv.image_from_fields('rgb8', 4, 4, 12, bytes(10))


@pytest.mark.parametrize('encoding', sorted(conv.BAYER_TO_RGB))
def test_bayer_patterns_give_the_true_colour(encoding):
    colour = np.array([200, 120, 40], np.uint8)
    rgb = np.broadcast_to(colour, (16, 16, 3)).copy()
    raw = conv.mosaic(rgb, encoding)
    out = conv.image_from_fields(encoding, 16, 16, 16, raw.tobytes())
    # interior pixels of a flat image demosaic exactly
    np.testing.assert_allclose(out[4:-4, 4:-4].reshape(-1, 3).mean(axis=0), colour, atol=1.0)
    assert np.abs(out[4:-4, 4:-4].astype(int) - colour).max() <= 2


def test_compressed_png_is_lossless_and_jpeg_close():
    rgb = cv2.GaussianBlur(_rgb(32, 48), (7, 7), 2)
    ok, png = cv2.imencode('.png', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    np.testing.assert_array_equal(conv.decode_compressed('png', png.tobytes()), rgb)
    out = conv.decode_compressed('rgb8; jpeg compressed bgr8', conv.encode_jpeg(rgb, 95))
    assert out.shape == rgb.shape and np.abs(out.astype(int) - rgb).mean() < 4
    with pytest.raises(ValueError, match='cannot decode compressed image: neither PNG nor JPEG'):
        conv.decode_compressed('jpeg', b'not an image')
    with pytest.raises(ValueError, match='cannot decode compressed image'):  # a valid header, no scan data
        jpeg = conv.encode_jpeg(rgb, 95)
        conv.decode_compressed('jpeg', jpeg[:jpeg.find(b'\xff\xda')])


def _declare(encoded: bytes, width: int, height: int) -> bytes:
    """The PNG (IHDR) or JPEG (SOF0) bytes with the header's size replaced."""
    data = bytearray(encoded)
    if data.startswith(b'\x89PNG'):
        data[16:24] = width.to_bytes(4, 'big') + height.to_bytes(4, 'big')
    else:
        sof = data.find(b'\xff\xc0')
        data[sof + 5:sof + 9] = height.to_bytes(2, 'big') + width.to_bytes(2, 'big')
    return bytes(data)


def test_header_sizes_are_read_and_checked_before_decoding():
    rgb = _rgb(24, 40)
    png = cv2.imencode('.png', rgb)[1].tobytes()
    jpeg = conv.encode_jpeg(rgb)
    assert conv.compressed_size(png) == (40, 24) and conv.compressed_size(jpeg) == (40, 24)
    for data in (png, jpeg):
        assert conv.decode_compressed('x', data, max_size=(40, 24)).shape == (24, 40, 3)
        with pytest.raises(ValueError, match='declares 40x24, expected at most 39x24'):
            conv.decode_compressed('x', data, max_size=(39, 24))
        with pytest.raises(ValueError, match=f'declares 20000x20000, expected at most {conv.MAX_DECODE_SIDE}x'):
            conv.decode_compressed('x', _declare(data, 20000, 20000))
        with pytest.raises(ValueError, match='declares 0x24'):
            conv.decode_compressed('x', _declare(data, 0, 24))


def test_field_functions_work_without_ros():
    code = ('import sys; sys.modules["rclpy"] = None; sys.modules["sensor_msgs"] = None\n'
            'import numpy as np\n'
            'from openpano_ros.ros.conversions import image_from_fields, decode_compressed, encode_jpeg\n'
            'im = image_from_fields("bgr8", 2, 2, 6, bytes(range(12)))\n'
            'assert im[0, 0].tolist() == [2, 1, 0]\n'
            'assert decode_compressed("jpeg", encode_jpeg(np.zeros((8, 8, 3), np.uint8))).shape == (8, 8, 3)\n')
    subprocess.run([sys.executable, '-c', code], check=True)


def test_image_msg_round_trip():
    rgb = _rgb(10, 12)
    msg = conv.image_to_msg(rgb, 1_700_000_000_123_456_789, 'pano_cam0')
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert msg.header.frame_id == 'pano_cam0' and msg.step == 36 and msg.encoding == 'rgb8'
    assert conv.stamp_ns(msg) == 1_700_000_000_123_456_789
    np.testing.assert_array_equal(conv.msg_to_image(msg), rgb)
    bgr = conv.image_to_msg(rgb, 5, 'f', 'bgr8')
    assert bytes(bgr.data[:3]) == bytes(rgb[0, 0, ::-1])
    np.testing.assert_array_equal(conv.msg_to_image(bgr), rgb)
    mono = conv.image_to_msg(rgb, 5, 'f', 'mono8')
    np.testing.assert_array_equal(conv.msg_to_image(mono), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    comp = conv.compressed_to_msg(rgb, 7, 'f', 95)
    assert comp.format.startswith('rgb8; jpeg') and conv.compressed_msg_to_image(comp).shape == rgb.shape


@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'mono8', 'bayer_grbg8'])
@pytest.mark.parametrize('frame_id', ['', 'c', 'cam', 'pano_cam0'])  # every string padding
def test_serialized_image_matches_rclpy_both_ways(encoding, frame_id):
    serialization = pytest.importorskip('rclpy.serialization')
    from sensor_msgs.msg import Image
    rgb, stamp = _rgb(5, 7), 1_700_000_000_123_456_789
    ours = cdr.serialize_image(rgb, stamp, frame_id, encoding)
    theirs = serialization.serialize_message(conv.image_to_msg(rgb, stamp, frame_id, encoding))
    assert len(ours) == len(theirs)
    msg = serialization.deserialize_message(ours, Image)
    assert (conv.stamp_ns(msg), msg.header.frame_id, msg.encoding) == (stamp, frame_id, encoding)
    fields = cdr.parse_image(theirs)
    assert (conv.stamp_ns(fields), fields.frame_id, fields.encoding, fields.height, fields.width) == \
        (stamp, frame_id, encoding, 5, 7)
    np.testing.assert_array_equal(conv.msg_to_image(fields), conv.msg_to_image(msg))


def test_serialized_compressed_matches_rclpy_both_ways():
    serialization = pytest.importorskip('rclpy.serialization')
    from sensor_msgs.msg import CompressedImage
    rgb = cv2.GaussianBlur(_rgb(16, 24), (5, 5), 2)
    msg = serialization.deserialize_message(cdr.serialize_compressed(rgb, 42, 'cam', 95), CompressedImage)
    assert (conv.stamp_ns(msg), msg.header.frame_id, msg.format) == (42, 'cam', 'rgb8; jpeg compressed bgr8')
    fields = cdr.parse_compressed(serialization.serialize_message(msg))
    assert (fields.stamp, fields.format) == (42, msg.format)
    assert np.abs(conv.decode_compressed(fields.format, fields.data).astype(int) - rgb).mean() < 4


@pytest.mark.parametrize('options', [b'\x00\x00', b'\x00\x03', b'\x01\x02'])
def test_any_cdr_options_bytes_parse(options):
    """XTypes keeps the end padding in the options bytes: ``00 01 00 03`` is plain little-endian CDR."""
    rgb = _rgb(3, 5)
    image = cdr.serialize_image(rgb, 1_700_000_000_123_456_789, 'cam0')
    fields = cdr.parse_image(image[:2] + options + image[4:] + b'\0' * options[1])
    assert (fields.stamp, fields.frame_id, fields.height, fields.width) == (1_700_000_000_123_456_789, 'cam0', 3, 5)
    np.testing.assert_array_equal(conv.msg_to_image(fields), rgb)
    jpeg = cdr.serialize_compressed(rgb, 7, 'cam1')
    assert cdr.parse_compressed(jpeg[:2] + options + jpeg[4:]).stamp == 7


def test_big_endian_cdr_parses():
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    msg = ts.deserialize_cdr(cdr.serialize_image(_rgb(2, 3), 5_000_000_001, 'c'), 'sensor_msgs/msg/Image')
    fields = cdr.parse_image(bytes(ts.serialize_cdr(msg, 'sensor_msgs/msg/Image', little_endian=False)))
    assert (fields.stamp, fields.height, fields.width, fields.step) == (5_000_000_001, 2, 3, 9)


def test_serializers_match_rosbags_byte_for_byte():
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    k = np.array([[500.0, 0, 320], [0, 501.0, 240], [0, 0, 1]])
    cases = {
        'sensor_msgs/msg/CameraInfo': cdr.serialize_camera_info(conv.pinhole_info_fields(640, 480, k), 12, 's0'),
        'geometry_msgs/msg/PoseStamped': cdr.serialize_pose_stamped(13, 'map', (1.5, -2, 3), (0, 0, 0.6, 0.8)),
        'sensor_msgs/msg/NavSatFix': cdr.serialize_nav_sat_fix(14, 'body', 2, 1, (47.5, 8.25, 401.0),
                                                                [4.0, 0, 0, 0, 4.0, 0, 0, 0, 9.0], 2),
    }
    for msgtype, raw in cases.items():
        msg = ts.deserialize_cdr(raw, msgtype)
        assert bytes(ts.serialize_cdr(msg, msgtype)) == raw, msgtype
    info = ts.deserialize_cdr(cases['sensor_msgs/msg/CameraInfo'], 'sensor_msgs/msg/CameraInfo')
    assert (info.width, info.height, info.distortion_model, info.header.frame_id) == (640, 480, 'plumb_bob', 's0')
    np.testing.assert_array_equal(info.k, k.ravel())
    assert list(info.p) == [500, 0, 320, 0, 0, 501, 240, 0, 0, 0, 1, 0] and list(info.d) == [0] * 5
    pose = ts.deserialize_cdr(cases['geometry_msgs/msg/PoseStamped'], 'geometry_msgs/msg/PoseStamped')
    assert (pose.pose.position.y, pose.pose.orientation.w, pose.header.stamp.nanosec) == (-2, 0.8, 13)
    fix = ts.deserialize_cdr(cases['sensor_msgs/msg/NavSatFix'], 'sensor_msgs/msg/NavSatFix')
    assert (fix.status.status, fix.status.service, fix.latitude, fix.altitude) == (2, 1, 47.5, 401.0)
    assert fix.position_covariance[8] == 9.0 and fix.position_covariance_type == 2


def test_malformed_serialized_messages_raise():
    good = cdr.serialize_image(_rgb(4, 4), 1, 'cam0')
    with pytest.raises(ValueError, match='truncated'):
        cdr.parse_image(good[:-5])
    with pytest.raises(ValueError, match='not a plain-CDR'):
        cdr.parse_image(b'\x01\x02' + good[2:])
    with pytest.raises(ValueError, match='sensor_msgs/CompressedImage'):
        cdr.parse_compressed(b'\x00\x01\x00\x00\x01')
    with pytest.raises(ValueError, match='need at least'):  # fields parse, data too short for the size
        bad = bytearray(good)
        bad[bad.find(b'rgb8') - 8:bad.find(b'rgb8') - 4] = (9).to_bytes(4, 'little')  # height 4 -> 9
        conv.msg_to_image(cdr.parse_image(bytes(bad)))


def test_camera_info_equidistant():
    rig = load_camchain(default_calib())
    msg = conv.camera_info_from_camera(rig.cameras[0], 42, 'pano_cam0')
    assert msg.distortion_model == 'equidistant'
    np.testing.assert_allclose(msg.d, [-0.012, 0.003, -0.0005, 0.00002])
    np.testing.assert_allclose(msg.k, [300, 0, 639.5, 0, 300, 543.5, 0, 0, 1])
    assert (msg.width, msg.height) == (1280, 1088) and msg.header.frame_id == 'pano_cam0'
    assert msg.p[0] == 300 and msg.p[10] == 1


def test_camera_info_other_kalibr_models():
    from openpano_ros.core.geometry.camera_models import make_camera_model

    class Cam:
        pass
    cam = Cam()
    cam.model = make_camera_model('ds', [0.1, 0.6, 300, 300, 640, 544], 'none', [], [1280, 1088])
    fields = conv.camera_info_fields(cam)
    assert fields['distortion_model'] == 'equidistant' and len(fields['d']) == 4  # fitted: image_geometry reads it
    cam.model = make_camera_model('omni', [1.2, 300, 300, 640, 544], 'radtan', [0.1, 0.01, 0.001, 0.002],
                                  [1280, 1088])
    fields = conv.camera_info_fields(cam)
    assert fields['distortion_model'] == 'equidistant' and len(fields['d']) == 4
    cam.model = make_camera_model('pinhole', [300, 300, 640, 544], 'radtan', [0.1, 0.01, 0.001, 0.002],
                                  [1280, 1088])
    assert conv.camera_info_fields(cam)['distortion_model'] == 'plumb_bob'
