"""sensor_msgs/CompressedImage decoding (jpeg/png and image_transport's `compressedDepth`) and builders.

`format` follows image_transport: "jpeg", "png", "rgb8; jpeg compressed bgr8", "16UC1; compressedDepth png".
compressedDepth payloads are a 12-byte header (int32 format, float32 depthQuantA, depthQuantB) then a PNG;
16UC1 stores millimetres directly, 32FC1 stores quantized inverse depth: depth = A / (v - B).
"""
from __future__ import annotations

import struct
from typing import Any

import cv2
import numpy as np

from ._fields import as_uint8, uint8_field
from .errors import MessageFormatError

PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
DEPTH_HEADER = struct.Struct('<iff')  # compressionFormat enum, depthQuantA, depthQuantB
_INV_DEPTH, _PNG, _RVL = 0, 1, 2


def _parse_format(fmt: str) -> tuple[str, str, bool]:
    """(original encoding or '', codec, is_compressed_depth) from a CompressedImage `format`."""
    text = fmt.strip()
    original = ''
    if ';' in text:
        original, rest = (s.strip() for s in text.split(';', 1))
    else:
        rest = text
    low = rest.lower()
    if 'compresseddepth' in low:
        return original or '16UC1', 'png', True
    for codec in ('jpeg', 'jpg', 'png'):
        if codec in low:
            return original, 'jpeg' if codec == 'jpg' else codec, False
    raise MessageFormatError('format', f'unsupported CompressedImage format {fmt!r}; expected jpeg, png or '
                             '"<enc>; compressedDepth png"')


def compressed_to_numpy(msg: Any) -> tuple[np.ndarray, str]:
    """Decode a CompressedImage into (array, encoding of the array).

    Color images come back as rgb8 (H, W, 3), grey as mono8 (H, W); compressedDepth as 16UC1 millimetres
    or 32FC1 metres (NaN invalid), whichever the message carried.
    """
    fmt = str(msg.format)
    original, _codec, is_depth = _parse_format(fmt)
    data = as_uint8(msg.data)
    if data.size == 0:
        raise MessageFormatError('data', f'empty payload for format {fmt!r}')
    if is_depth:
        return _decode_compressed_depth(data, original, fmt)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MessageFormatError('data', f'cannot decode {data.size} bytes as {fmt!r}')
    if img.ndim == 2:
        return img, ('mono16' if img.dtype == np.uint16 else 'mono8')
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB), 'rgb8'
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB), 'rgb8'


def _decode_compressed_depth(data: np.ndarray, original: str, fmt: str) -> tuple[np.ndarray, str]:
    raw = data.tobytes()
    if raw[:8] == PNG_MAGIC:  # pre-Jazzy publishers sent the PNG without the config header
        header, payload = (_PNG, 0.0, 0.0), data
    else:
        if len(raw) < DEPTH_HEADER.size + 8:
            raise MessageFormatError('data', f'compressedDepth payload of {len(raw)} bytes is shorter than its '
                                     f'{DEPTH_HEADER.size}-byte header plus a PNG')
        header = DEPTH_HEADER.unpack_from(raw)
        payload = data[DEPTH_HEADER.size:]
        if header[0] == _RVL:
            raise MessageFormatError('format', f'compressedDepth RVL payloads are not supported ({fmt!r})')
    img = cv2.imdecode(payload, cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise MessageFormatError('data', f'compressedDepth payload is not a 16-bit single-channel PNG ({fmt!r})')
    if original in ('16UC1', 'mono16'):
        return img, '16UC1'
    if original == '32FC1':
        quant_a, quant_b = header[1], header[2]
        depth = np.full(img.shape, np.nan, np.float32)
        valid = img != 0
        depth[valid] = quant_a / (img[valid].astype(np.float32) - quant_b)
        return depth, '32FC1'
    raise MessageFormatError('format', f'compressedDepth of encoding {original!r} is not supported; '
                             'expected 16UC1 or 32FC1')


def numpy_to_compressed(arr: np.ndarray, codec: str, msg_cls: type, header: Any, quality: int = 90) -> Any:
    """Build a CompressedImage (jpeg/png) from rgb8 (H, W, 3) or mono8 (H, W) as image_transport would."""
    if codec not in ('jpeg', 'png'):
        raise MessageFormatError('codec', f'expected jpeg or png, got {codec!r}')
    color = arr.ndim == 3
    img = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR) if color else arr
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if codec == 'jpeg' else []
    ok, buf = cv2.imencode('.jpg' if codec == 'jpeg' else '.png', img, params)
    if not ok:
        raise MessageFormatError('array', f'cv2 could not encode shape {arr.shape} as {codec}')
    fmt = f'rgb8; {codec} compressed bgr8' if color else f'mono8; {codec} compressed mono8'
    return msg_cls(header=header, format=fmt, data=uint8_field(msg_cls, buf.reshape(-1)))


def numpy_to_compressed_depth(depth_mm: np.ndarray, msg_cls: type, header: Any) -> Any:
    """Build a `16UC1; compressedDepth png` CompressedImage from uint16 millimetres."""
    if depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
        raise MessageFormatError('array', f'expected (H, W) uint16 millimetres, got {depth_mm.shape} {depth_mm.dtype}')
    ok, buf = cv2.imencode('.png', depth_mm)
    if not ok:
        raise MessageFormatError('array', 'cv2 could not encode the depth PNG')
    payload = DEPTH_HEADER.pack(_PNG, 0.0, 0.0) + buf.tobytes()
    return msg_cls(header=header, format='16UC1; compressedDepth png', data=uint8_field(msg_cls, payload))
