"""sensor_msgs/CompressedImage decoding (jpeg/png and image_transport's `compressedDepth`) and builders.

`format` follows image_transport: "jpeg", "png", "rgb8; jpeg compressed bgr8", "16UC1; compressedDepth png".
compressedDepth payloads are a 12-byte header (int32 format, float32 depthQuantA, depthQuantB) then a PNG;
16UC1 stores millimetres directly, 32FC1 stores quantized inverse depth: depth = A / (v - B).

Decompression bombs: a few hundred KB of PNG can declare 20000 x 20000 pixels. Before anything is decoded,
the size the payload declares (PNG: the IHDR chunk; JPEG: the SOF frame header) is read from its first bytes
and checked against `max_pixels` (default `MAX_PIXELS`) and, where the caller knows it, the `expected_size`
from camera_info; a payload that is neither PNG nor JPEG is refused (cv2 would sniff and decode other codecs).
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
MAX_PIXELS = 4096 * 4096   # default bound on a compressed frame's declared width * height (16.8 Mpx; a D435i
#                            colour stream is at most 1920 x 1080 = 2.1 Mpx). 4096 x 4096 rgb8 decodes to 50 MB.
JPEG_SOI = b'\xff\xd8'
# JPEG start-of-frame markers (baseline, extended, progressive, lossless, arithmetic ...): C0..CF except DHT (C4),
# JPG (C8) and DAC (CC)
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _png_size(raw: memoryview) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk: bytes 8..16 are its length (13) and type, 16..24 the size."""
    if len(raw) < 24 or raw[12:16] != b'IHDR':
        raise MessageFormatError('data', 'PNG without an IHDR chunk at its start')
    width, height = struct.unpack_from('>II', raw, 16)
    return width, height


def _jpeg_size(raw: memoryview) -> tuple[int, int]:
    """(width, height) from a JPEG's first SOF segment, walking the marker segments that precede it."""
    i, n = 2, len(raw)
    while i + 4 <= n:
        if raw[i] != 0xFF:
            raise MessageFormatError('data', f'JPEG: expected a marker at byte {i}')
        marker = raw[i + 1]
        if marker == 0xFF:                               # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:     # TEM, RSTn: no length
            i += 2
            continue
        if marker in (0xD9, 0xDA):                       # EOI / start of scan before any frame header
            break
        length = int.from_bytes(raw[i + 2:i + 4], 'big')
        if length < 2:
            raise MessageFormatError('data', f'JPEG: segment length {length} at byte {i}')
        if marker in _JPEG_SOF:
            if i + 9 > n or length < 7:
                raise MessageFormatError('data', 'JPEG: truncated frame header')
            height, width = struct.unpack_from('>HH', raw, i + 5)
            return width, height
        i += 2 + length
    raise MessageFormatError('data', 'JPEG without a frame header (SOF) before its scan data')


def declared_size(data: Any) -> tuple[str, int, int]:
    """('png' | 'jpeg', width, height) a PNG / JPEG payload declares in its header, without decoding it.

    MessageFormatError when the payload is neither, or its header is truncated or malformed."""
    raw = memoryview(data) if isinstance(data, bytes) else memoryview(np.ascontiguousarray(as_uint8(data)))
    if raw[:8] == PNG_MAGIC:
        return ('png', *_png_size(raw))
    if raw[:2] == JPEG_SOI:
        return ('jpeg', *_jpeg_size(raw))
    raise MessageFormatError('data', f'neither a PNG nor a JPEG (starts with {raw[:8].hex()})')


def check_declared_size(data: Any, what: str, max_pixels: int = MAX_PIXELS,
                        expected_size: tuple[int, int] | None = None) -> tuple[int, int]:
    """The (width, height) the payload declares, after checking it is non-empty, at most `max_pixels` and,
    when given, equal to `expected_size` (width, height; e.g. from camera_info). Nothing is decoded."""
    try:
        _codec, width, height = declared_size(data)
    except MessageFormatError as exc:
        raise MessageFormatError('data', f'cannot decode {as_uint8(data).size} bytes as {what!r}: '
                                 f'{exc.problem}') from None
    if width <= 0 or height <= 0:
        raise MessageFormatError('data', f'{what!r} payload declares an empty image ({width}x{height})')
    if width * height > max_pixels:
        raise MessageFormatError('data', f'{what!r} payload declares {width}x{height} = {width * height:,} pixels, '
                                 f'more than the limit of {max_pixels:,} (max_pixels): refused before decoding '
                                 f'({as_uint8(data).size:,} bytes; a decompression bomb?)')
    if expected_size is not None and (width, height) != tuple(expected_size):
        raise MessageFormatError('data', f'{what!r} payload declares {width}x{height}, camera_info says '
                                 f'{expected_size[0]}x{expected_size[1]}')
    return width, height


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


def compressed_to_numpy(msg: Any, max_pixels: int = MAX_PIXELS, expected_size: tuple[int, int] | None = None
                        ) -> tuple[np.ndarray, str]:
    """Decode a CompressedImage into (array, encoding of the array).

    Color images come back as rgb8 (H, W, 3), grey as mono8 (H, W); compressedDepth as 16UC1 millimetres
    or 32FC1 metres (NaN invalid), whichever the message carried. The size the payload declares must be at
    most `max_pixels` and, when given, equal `expected_size` (width, height), else MessageFormatError before
    any pixel is decoded.
    """
    fmt = str(msg.format)
    original, _codec, is_depth = _parse_format(fmt)
    data = as_uint8(msg.data)
    if data.size == 0:
        raise MessageFormatError('data', f'empty payload for format {fmt!r}')
    if is_depth:
        return _decode_compressed_depth(data, original, fmt, max_pixels, expected_size)
    width, height = check_declared_size(data, fmt, max_pixels, expected_size)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MessageFormatError('data', f'cannot decode {data.size} bytes as {fmt!r}')
    if img.shape[:2] != (height, width):
        raise MessageFormatError('data', f'{fmt!r} payload declares {width}x{height} but decodes to '
                                 f'{img.shape[1]}x{img.shape[0]}')
    if img.ndim == 2:
        return img, ('mono16' if img.dtype == np.uint16 else 'mono8')
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB), 'rgb8'
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB), 'rgb8'


def _decode_compressed_depth(data: np.ndarray, original: str, fmt: str, max_pixels: int = MAX_PIXELS,
                             expected_size: tuple[int, int] | None = None) -> tuple[np.ndarray, str]:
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
    if bytes(payload[:8]) != PNG_MAGIC:
        raise MessageFormatError('data', f'compressedDepth payload is not a PNG after its {DEPTH_HEADER.size}-byte '
                                 f'header ({fmt!r})')
    width, height = check_declared_size(payload, fmt, max_pixels, expected_size)
    img = cv2.imdecode(payload, cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise MessageFormatError('data', f'compressedDepth payload is not a 16-bit single-channel PNG ({fmt!r})')
    if img.shape != (height, width):
        raise MessageFormatError('data', f'compressedDepth PNG declares {width}x{height} but decodes to '
                                 f'{img.shape[1]}x{img.shape[0]}')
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
