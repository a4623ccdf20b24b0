"""sensor_msgs/Image <-> numpy for the encodings a RealSense + segmentation stack publishes.

Works on rclpy messages and rosbags-deserialized messages alike (duck typing on field names).
Decoded arrays are copies in native byte order: (H, W) for one channel, (H, W, C) otherwise.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._fields import as_uint8, uint8_field
from .errors import MessageFormatError


@dataclass(frozen=True)
class Encoding:
    dtype: np.dtype
    channels: int

    @property
    def bytes_per_pixel(self) -> int:
        return self.dtype.itemsize * self.channels


ENCODINGS: dict[str, Encoding] = {
    'rgb8': Encoding(np.dtype(np.uint8), 3),
    'bgr8': Encoding(np.dtype(np.uint8), 3),
    'rgba8': Encoding(np.dtype(np.uint8), 4),
    'bgra8': Encoding(np.dtype(np.uint8), 4),
    'mono8': Encoding(np.dtype(np.uint8), 1),
    '8UC1': Encoding(np.dtype(np.uint8), 1),
    'mono16': Encoding(np.dtype(np.uint16), 1),
    '16UC1': Encoding(np.dtype(np.uint16), 1),
    '32FC1': Encoding(np.dtype(np.float32), 1),
}
COLOR_ENCODINGS = ('rgb8', 'bgr8', 'rgba8', 'bgra8', 'mono8', '8UC1')
DEPTH_ENCODINGS = ('16UC1', 'mono16', '32FC1')
MASK_ENCODINGS = ('mono8', '8UC1')


def encoding_info(encoding: str) -> Encoding:
    try:
        return ENCODINGS[encoding]
    except KeyError:
        raise MessageFormatError(
            'encoding', f'unsupported encoding {encoding!r}; supported: {", ".join(ENCODINGS)}') from None


def check_image(msg: Any) -> tuple[Encoding, int, int, int]:
    """Validate an Image's layout without touching pixels: (encoding, height, width, step)."""
    enc = encoding_info(str(msg.encoding))
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise MessageFormatError('height/width', f'image must be non-empty, got height={height} width={width}')
    row_bytes = width * enc.bytes_per_pixel
    if step < row_bytes:
        raise MessageFormatError(
            'step', f'step={step} < width*bytes_per_pixel={width}*{enc.bytes_per_pixel}={row_bytes} '
            f'for encoding {msg.encoding!r}')
    size = as_uint8(msg.data).size
    if size != step * height:
        raise MessageFormatError('data', f'len(data)={size} != step*height={step}*{height}={step * height}')
    return enc, height, width, step


def image_to_numpy(msg: Any) -> np.ndarray:
    """Decode an Image into a native-endian array, honouring `step` row padding and `is_bigendian`."""
    enc, height, width, step = check_image(msg)
    row_bytes = width * enc.bytes_per_pixel
    data = as_uint8(msg.data)
    rows = data.reshape(height, step)[:, :row_bytes]
    dtype = enc.dtype
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder('>' if int(msg.is_bigendian) else '<')
    arr = np.ascontiguousarray(rows).view(dtype).reshape(height, width, enc.channels)
    arr = arr.astype(enc.dtype, copy=True)  # native order, owns its memory
    return arr[:, :, 0] if enc.channels == 1 else arr


def numpy_to_image(arr: np.ndarray, encoding: str, msg_cls: type, header: Any) -> Any:
    """Build an Image of class `msg_cls` (rclpy or rosbags) from an array matching `encoding`."""
    enc = encoding_info(encoding)
    arr = np.asarray(arr)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] != enc.channels:
        raise MessageFormatError('array', f'shape {arr.shape} does not fit encoding {encoding!r} '
                                 f'({enc.channels} channel(s))')
    if arr.dtype != enc.dtype:
        raise MessageFormatError('array', f'dtype {arr.dtype} does not fit encoding {encoding!r} ({enc.dtype})')
    height, width = arr.shape[:2]
    buf = np.ascontiguousarray(arr).reshape(-1).view(np.uint8)
    return msg_cls(header=header, height=height, width=width, encoding=encoding,
                   is_bigendian=int(sys.byteorder == 'big'), step=width * enc.bytes_per_pixel,
                   data=uint8_field(msg_cls, buf))


def to_rgb(arr: np.ndarray, encoding: str) -> np.ndarray:
    """A decoded color/mono image as (H, W, 3) uint8 RGB."""
    if encoding not in COLOR_ENCODINGS:
        raise MessageFormatError('encoding', f'{encoding!r} is not a color encoding; expected one of '
                                 f'{", ".join(COLOR_ENCODINGS)}')
    if arr.ndim == 2:
        return np.repeat(arr[:, :, None], 3, axis=2)
    if encoding.startswith('bgr'):
        arr = arr[:, :, 2::-1]
    return np.ascontiguousarray(arr[:, :, :3])


def to_depth_m(arr: np.ndarray, encoding: str, depth_scale_m: float = 1e-3) -> np.ndarray:
    """A decoded depth image as float32 metres with NaN for invalid (REP 118: 16UC1 in mm, 0 = no data)."""
    if encoding in ('16UC1', 'mono16'):
        depth = arr.astype(np.float32) * np.float32(depth_scale_m)
        depth[arr == 0] = np.nan
        return depth
    if encoding == '32FC1':
        depth = arr.astype(np.float32, copy=True)
        depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
        return depth
    raise MessageFormatError('encoding', f'{encoding!r} is not a depth encoding; expected one of '
                             f'{", ".join(DEPTH_ENCODINGS)}')


def to_mask(arr: np.ndarray, encoding: str) -> np.ndarray:
    """A decoded mask image as (H, W) uint8 in {0, 1} (any non-zero pixel is foreground)."""
    if encoding not in MASK_ENCODINGS:
        raise MessageFormatError('encoding', f'{encoding!r} is not a mask encoding; expected one of '
                                 f'{", ".join(MASK_ENCODINGS)}')
    return (arr != 0).astype(np.uint8)
