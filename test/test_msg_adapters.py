"""msg_adapters on rclpy messages and rosbags messages: pixel-exact round trips and every malformed input."""
from __future__ import annotations

import struct
import sys

import cv2
import numpy as np
import pytest

from msg_adapters import (
    ENCODINGS,
    Intrinsics,
    MessageFormatError,
    camera_info_to_intrinsics,
    compressed_to_numpy,
    image_to_numpy,
    intrinsics_to_camera_info,
    joint_value,
    make_header,
    numpy_to_compressed,
    numpy_to_compressed_depth,
    numpy_to_image,
    pose_to_numpy,
    to_depth_m,
    to_rgb,
)
from rodyn_ros.data.resize import resize_depth, resize_rgb


class Flavour:
    """Message classes and header construction for one of the two message implementations."""

    def __init__(self, name, typestore):
        self.name = name
        if name == 'rclpy':
            from builtin_interfaces.msg import Time
            from geometry_msgs.msg import Pose, PoseStamped, Transform, TransformStamped
            from sensor_msgs.msg import CameraInfo, CompressedImage, Image, JointState, RegionOfInterest
            from std_msgs.msg import Header
        else:
            t = typestore.types
            Time, Header = t['builtin_interfaces/msg/Time'], t['std_msgs/msg/Header']
            Image, CompressedImage = t['sensor_msgs/msg/Image'], t['sensor_msgs/msg/CompressedImage']
            CameraInfo, RegionOfInterest = t['sensor_msgs/msg/CameraInfo'], t['sensor_msgs/msg/RegionOfInterest']
            JointState, Pose = t['sensor_msgs/msg/JointState'], t['geometry_msgs/msg/Pose']
            PoseStamped, Transform = t['geometry_msgs/msg/PoseStamped'], t['geometry_msgs/msg/Transform']
            TransformStamped = t['geometry_msgs/msg/TransformStamped']
        self.Time, self.Header, self.Image, self.CompressedImage = Time, Header, Image, CompressedImage
        self.CameraInfo, self.Roi, self.JointState = CameraInfo, RegionOfInterest, JointState
        self.Pose, self.PoseStamped = Pose, PoseStamped
        self.Transform, self.TransformStamped = Transform, TransformStamped
        self.typestore = typestore

    def header(self, ns=123_456_789_012):
        return make_header(self.Header, self.Time, ns, 'camera_color_optical_frame')

    def roi(self):
        return self.Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)

    def through_wire(self, msg):
        """rosbags messages go through CDR and back, as they do in a bag; rclpy messages stay as they are."""
        if self.name == 'rclpy':
            return msg
        raw = self.typestore.serialize_cdr(msg, msg.__msgtype__)
        return self.typestore.deserialize_cdr(raw, msg.__msgtype__)


@pytest.fixture(params=['rclpy', 'rosbags'])
def fl(request, typestore):
    return Flavour(request.param, typestore)


def sample(encoding, h=5, w=7, seed=0):
    enc = ENCODINGS[encoding]
    rng = np.random.default_rng(seed)
    shape = (h, w) if enc.channels == 1 else (h, w, enc.channels)
    if enc.dtype == np.float32:
        return rng.uniform(0.1, 9.0, shape).astype(np.float32)
    return rng.integers(0, np.iinfo(enc.dtype).max, shape, dtype=enc.dtype, endpoint=True)


@pytest.mark.parametrize('encoding', sorted(ENCODINGS))
def test_image_round_trip_is_pixel_exact(fl, encoding):
    arr = sample(encoding)
    msg = fl.through_wire(numpy_to_image(arr, encoding, fl.Image, fl.header()))
    assert (msg.height, msg.width, msg.encoding) == (5, 7, encoding)
    out = image_to_numpy(msg)
    assert out.dtype == arr.dtype and out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)


@pytest.mark.parametrize('encoding', ['mono16', '16UC1', '32FC1', 'rgb8', 'bgra8'])
@pytest.mark.parametrize('bigendian', [0, 1])
def test_row_padding_and_endianness_are_honoured(fl, encoding, bigendian):
    arr = sample(encoding, seed=3)
    enc = ENCODINGS[encoding]
    h, w = arr.shape[:2]
    pad = 5
    step = w * enc.bytes_per_pixel + pad
    order = '>' if bigendian else '<'
    body = arr.astype(arr.dtype.newbyteorder(order)).reshape(h, -1).view(np.uint8)
    rows = np.concatenate([body, np.full((h, pad), 0xAB, np.uint8)], axis=1)   # junk in the padding
    ref = numpy_to_image(arr, encoding, fl.Image, fl.header())
    ref.step, ref.is_bigendian = step, bigendian
    ref.data = numpy_to_image(rows.reshape(h, step, 1), 'mono8', fl.Image, fl.header()).data
    out = image_to_numpy(fl.through_wire(ref))
    np.testing.assert_array_equal(out, arr)
    assert out.dtype.byteorder in ('=', '|') or out.dtype.byteorder == ('<' if sys.byteorder == 'little' else '>')


def _image(fl, **fields):
    base = dict(header=fl.header(), height=4, width=4, encoding='rgb8', is_bigendian=0, step=12)
    base.update(fields)
    n = fields.pop('n_bytes', None)
    data = np.zeros(n if n is not None else base['step'] * base['height'], np.uint8)
    base.pop('n_bytes', None)
    msg = numpy_to_image(np.zeros((1, 1, 3), np.uint8), 'rgb8', fl.Image, base['header'])
    for k, v in base.items():
        setattr(msg, k, v)
    msg.data = numpy_to_image(data.reshape(-1, 1), 'mono8', fl.Image, fl.header()).data
    return msg


def test_data_length_mismatch_names_field_and_values(fl):
    msg = _image(fl, n_bytes=47)
    with pytest.raises(MessageFormatError) as e:
        image_to_numpy(msg)
    assert e.value.field == 'data' and '47' in str(e.value) and 'step*height=12*4=48' in str(e.value)


def test_step_smaller_than_row_names_step(fl):
    msg = _image(fl, step=10, n_bytes=40)
    with pytest.raises(MessageFormatError, match=r'step: step=10 < width\*bytes_per_pixel=4\*3=12'):
        image_to_numpy(msg)


def test_unknown_encoding_lists_supported(fl):
    msg = _image(fl, encoding='yuv422')
    with pytest.raises(MessageFormatError, match=r"encoding: unsupported encoding 'yuv422'; supported: rgb8"):
        image_to_numpy(msg)


def test_builder_rejects_array_that_does_not_fit(fl):
    with pytest.raises(MessageFormatError, match='dtype float64'):
        numpy_to_image(np.zeros((2, 2)), 'mono8', fl.Image, fl.header())
    with pytest.raises(MessageFormatError, match='shape'):
        numpy_to_image(np.zeros((2, 2, 2), np.uint8), 'rgb8', fl.Image, fl.header())


def test_color_and_depth_conversions():
    bgr = sample('bgr8')
    np.testing.assert_array_equal(to_rgb(bgr, 'bgr8'), bgr[:, :, ::-1])
    np.testing.assert_array_equal(to_rgb(sample('rgba8'), 'rgba8'), sample('rgba8')[:, :, :3])
    mm = np.array([[0, 1000], [1500, 65535]], np.uint16)
    m = to_depth_m(mm, '16UC1')
    assert np.isnan(m[0, 0]) and m[0, 1] == pytest.approx(1.0) and m[1, 0] == pytest.approx(1.5)
    f = to_depth_m(np.array([[0.0, np.inf], [-1.0, 2.5]], np.float32), '32FC1')
    assert np.isnan(f[0, 0]) and np.isnan(f[0, 1]) and np.isnan(f[1, 0]) and f[1, 1] == 2.5
    with pytest.raises(MessageFormatError, match='not a depth encoding'):
        to_depth_m(mm, 'rgb8')


def test_compressed_png_exact_and_jpeg_close(fl):
    rgb = cv2.resize(sample('rgb8', 8, 8), (64, 48), interpolation=cv2.INTER_LINEAR)
    png = fl.through_wire(numpy_to_compressed(rgb, 'png', fl.CompressedImage, fl.header()))
    out, enc = compressed_to_numpy(png)
    assert enc == 'rgb8'
    np.testing.assert_array_equal(out, rgb)
    jpg = fl.through_wire(numpy_to_compressed(rgb, 'jpeg', fl.CompressedImage, fl.header(), quality=95))
    out, _ = compressed_to_numpy(jpg)
    assert np.abs(out.astype(int) - rgb).mean() < 4
    mono = sample('mono8', 16, 16)
    out, enc = compressed_to_numpy(numpy_to_compressed(mono, 'png', fl.CompressedImage, fl.header()))
    assert enc == 'mono8'
    np.testing.assert_array_equal(out, mono)


def test_compressed_depth_16uc1_round_trip(fl):
    mm = sample('16UC1', 12, 10)
    mm[0, 0] = 0
    msg = fl.through_wire(numpy_to_compressed_depth(mm, fl.CompressedImage, fl.header()))
    assert msg.format == '16UC1; compressedDepth png'
    out, enc = compressed_to_numpy(msg)
    assert enc == '16UC1'
    np.testing.assert_array_equal(out, mm)


def test_compressed_depth_32fc1_inverse_depth(fl):
    # image_transport's encoding: v = A / depth + B with A = depth_max*depth_min/(depth_max-depth_min)
    depth = np.array([[0.5, 1.0], [2.0, np.nan]], np.float32)
    dmin, dmax = 0.3, 10.0
    a = dmax * dmin / (dmax - dmin)
    b = -a / dmax
    v = np.zeros(depth.shape, np.uint16)
    ok = np.isfinite(depth)
    scale = 65534.0   # quantized into the 16-bit range like the plugin does
    quant_a, quant_b = a * scale, b * scale
    v[ok] = np.round(quant_a / depth[ok] + quant_b).astype(np.uint16)
    _, png = cv2.imencode('.png', v)
    payload = struct.pack('<iff', 0, quant_a, quant_b) + png.tobytes()
    msg = numpy_to_compressed_depth(np.zeros((1, 1), np.uint16), fl.CompressedImage, fl.header())
    msg.format = '32FC1; compressedDepth'
    msg.data = numpy_to_image(np.frombuffer(payload, np.uint8).reshape(-1, 1), 'mono8', fl.Image, fl.header()).data
    out, enc = compressed_to_numpy(fl.through_wire(msg))
    assert enc == '32FC1'
    np.testing.assert_allclose(out[ok], depth[ok], rtol=1e-3)
    assert np.isnan(out[1, 1])


def test_compressed_errors(fl):
    msg = numpy_to_compressed(sample('rgb8', 8, 8), 'png', fl.CompressedImage, fl.header())
    msg.format = 'theora'
    with pytest.raises(MessageFormatError, match="format: unsupported CompressedImage format 'theora'"):
        compressed_to_numpy(msg)
    msg.format = 'png'
    msg.data = numpy_to_image(np.arange(40, dtype=np.uint8).reshape(-1, 1), 'mono8', fl.Image, fl.header()).data
    with pytest.raises(MessageFormatError, match='cannot decode 40 bytes'):
        compressed_to_numpy(msg)


def test_camera_info_round_trip(fl):
    intr = Intrinsics(640, 480, 615.2, 614.9, 322.1, 238.7, 'plumb_bob', (0.1, -0.2, 0.0, 0.0, 0.03))
    roi = fl.roi() if fl.name == 'rosbags' else None
    msg = fl.through_wire(intrinsics_to_camera_info(intr, fl.CameraInfo, fl.header(), roi))
    assert camera_info_to_intrinsics(msg) == intr
    msg.k = np.zeros(9)
    with pytest.raises(MessageFormatError, match='fx, fy > 0'):
        camera_info_to_intrinsics(msg)


@pytest.mark.parametrize('size', [(64, 64), (256, 256), (80, 60), (50, 70)])
def test_intrinsics_follow_crop_and_resize(size):
    """Project a 3-D point with the original and with the adjusted intrinsics: the adjusted projection
    must land where the resized image shows the point (centroid of a rendered disc)."""
    intr = Intrinsics(640, 480, 600.0, 590.0, 330.0, 235.0)
    for point in ([0.05, -0.03, 0.8], [-0.1, 0.08, 1.0], [0.0, 0.0, 0.6]):
        x, y, z = point
        u, v = intr.fx * x / z + intr.cx, intr.fy * y / z + intr.cy
        img = np.zeros((480, 640), np.float32)
        yy, xx = np.mgrid[0:480, 0:640]
        img[(xx - u) ** 2 + (yy - v) ** 2 <= 20 ** 2] = 1.0   # a disc centred on the projection
        weight = resize_depth(img, size)                        # all valid: a plain area average
        ys, xs = np.mgrid[0:size[1], 0:size[0]]
        cu, cv_ = (weight * xs).sum() / weight.sum(), (weight * ys).sum() / weight.sum()
        new = intr.center_crop_resize(*size)
        assert (new.width, new.height) == size
        pu, pv = new.fx * x / z + new.cx, new.fy * y / z + new.cy
        assert abs(pu - cu) < 0.1 and abs(pv - cv_) < 0.1, (size, point, (pu, pv), (cu, cv_))


def test_resize_rgb_and_depth_invalid_aware():
    rgb = np.full((480, 640, 3), 7, np.uint8)
    assert resize_rgb(rgb, (64, 64)).shape == (64, 64, 3)
    depth = np.full((480, 640), 1.0, np.float32)
    depth[:, :320] = np.nan          # left half invalid
    depth[:240, 320:] = 3.0          # top-right farther
    out = resize_depth(depth, (64, 48))
    assert np.isnan(out[:, :31]).all()
    valid = out[np.isfinite(out)]
    assert set(np.round(np.unique(valid), 4)) <= {1.0, 3.0, 2.0}  # holes never blend in as zeros


def test_pose_messages(fl):
    from types import SimpleNamespace as N

    p = N(x=0.1, y=-0.2, z=0.3)
    q = N(x=0.0, y=0.0, z=np.sin(0.25), w=np.cos(0.25))
    for msg in (N(pose=N(position=p, orientation=q)), N(position=p, orientation=q),
                N(transform=N(translation=p, rotation=q)), N(translation=p, rotation=q)):
        pos, quat = pose_to_numpy(msg)
        np.testing.assert_allclose(pos, [0.1, -0.2, 0.3])
        np.testing.assert_allclose(quat, [0, 0, np.sin(0.25), np.cos(0.25)])
    # real message classes of both flavours
    if fl.name == 'rclpy':
        from geometry_msgs.msg import Point, Quaternion
    else:
        types = fl.typestore.types
        Point, Quaternion = types['geometry_msgs/msg/Point'], types['geometry_msgs/msg/Quaternion']
    msg = fl.PoseStamped(header=fl.header(), pose=fl.Pose(position=Point(x=1.0, y=2.0, z=3.0),
                                                         orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))
    pos, quat = pose_to_numpy(fl.through_wire(msg))
    np.testing.assert_allclose(np.r_[pos, quat], [1, 2, 3, 0, 0, 0, 1])
    msg.pose.orientation.w = 0.5
    with pytest.raises(MessageFormatError, match=r'orientation: quaternion \[0.0, 0.0, 0.0, 0.5\] has norm 0.5'):
        pose_to_numpy(msg)
    msg.pose.orientation.w = float('nan')
    with pytest.raises(MessageFormatError, match='non-finite quaternion'):
        pose_to_numpy(msg)


def test_joint_state(fl):
    names = [f'arm_joint{i}' for i in range(1, 7)] + ['gripper']
    msg = fl.JointState(header=fl.header(), name=names, position=np.arange(7, dtype=np.float64) * 0.1,
                        velocity=np.zeros(0), effort=np.zeros(0))
    msg = fl.through_wire(msg)
    assert joint_value(msg, 'gripper') == pytest.approx(0.6)
    with pytest.raises(MessageFormatError, match=r"name: joint 'finger' not in JointState names \['arm_joint1'"):
        joint_value(msg, 'finger')
    with pytest.raises(MessageFormatError, match='velocity: 0 values for 7 names'):
        joint_value(msg, 'gripper', 'velocity')
