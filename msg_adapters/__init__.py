"""Conversions between ROS 2 messages and numpy, shared by the live node and the bag converter.

No rclpy import anywhere in here: the functions duck-type on field names, so they accept rclpy messages and
messages deserialized by `rosbags` alike. Every malformed input raises `MessageFormatError`.
"""
from ._fields import make_header, stamp_to_ns
from .camera_info import Intrinsics, camera_info_to_intrinsics, center_crop_window, intrinsics_to_camera_info
from .compressed import compressed_to_numpy, numpy_to_compressed, numpy_to_compressed_depth
from .errors import MessageFormatError
from .geometry import pose_to_numpy
from .image import ENCODINGS, check_image, image_to_numpy, numpy_to_image, to_depth_m, to_mask, to_rgb
from .joint_state import joint_value

__all__ = [
    'ENCODINGS', 'Intrinsics', 'MessageFormatError', 'camera_info_to_intrinsics', 'center_crop_window', 'check_image',
    'compressed_to_numpy', 'image_to_numpy', 'intrinsics_to_camera_info', 'joint_value', 'make_header',
    'numpy_to_compressed', 'numpy_to_compressed_depth', 'numpy_to_image', 'pose_to_numpy', 'stamp_to_ns',
    'to_depth_m', 'to_mask', 'to_rgb',
]
