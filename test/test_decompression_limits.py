"""Decompression bombs (issue 11 item 6): a CompressedImage whose PNG / JPEG header declares a huge frame is
refused from its header, before cv2 allocates anything, in msg_adapters and in the shared decode path that
both bag2dataset and the predictor node use. Normal frames still decode."""
from __future__ import annotations

import resource
import struct
import time
import zlib
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from msg_adapters import MessageFormatError, compressed_to_numpy
from msg_adapters.compressed import DEPTH_HEADER, MAX_PIXELS, declared_size
from rodyn_ros.data.decode import decode_color, decode_depth, decode_image, decode_mask

BOMB_SIDE = 20000              # 20000 x 20000 mono8 = 400 MB decoded (rgb: 1.2 GB)
MAX_SECONDS = 1.0              # CPU seconds of this process: a loaded machine stretches wall time, not this
MAX_RSS_GROWTH_MB = 100


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack('>I', len(body)) + kind + body + struct.pack('>I', zlib.crc32(kind + body) & 0xFFFFFFFF)


def png_bomb(side: int = BOMB_SIDE, bit_depth: int = 8) -> bytes:
    """A *valid* PNG of side x side grey zeros: IDAT is a zlib stream of zero rows (a few hundred KB)."""
    row = b'\x00' * (1 + side * bit_depth // 8)         # filter byte + pixels
    z = zlib.compressobj(9)
    idat = b''.join(z.compress(row) for _ in range(side)) + z.flush()
    ihdr = struct.pack('>IIBBBBB', side, side, bit_depth, 0, 0, 0, 0)
    return b'\x89PNG\r\n\x1a\n' + _chunk(b'IHDR', ihdr) + _chunk(b'IDAT', idat) + _chunk(b'IEND', b'')


def forged_png(width: int, height: int, bit_depth: int = 8) -> bytes:
    """A small real PNG whose IHDR (CRC fixed up) claims width x height."""
    img = np.zeros((8, 8), np.uint16 if bit_depth == 16 else np.uint8)
    raw = bytearray(cv2.imencode('.png', img)[1].tobytes())
    body = struct.pack('>II', width, height) + bytes(raw[24:29])
    raw[16:29] = body
    raw[29:33] = struct.pack('>I', zlib.crc32(b'IHDR' + body) & 0xFFFFFFFF)
    return bytes(raw)


def forged_jpeg(width: int, height: int) -> bytes:
    """A small real JPEG whose SOF0 frame header claims width x height."""
    raw = bytearray(cv2.imencode('.jpg', np.full((16, 16, 3), 128, np.uint8))[1].tobytes())
    i = raw.index(b'\xff\xc0')
    raw[i + 5:i + 9] = struct.pack('>HH', height, width)
    return bytes(raw)


def msg(payload: bytes, fmt: str) -> SimpleNamespace:
    return SimpleNamespace(format=fmt, data=np.frombuffer(payload, np.uint8))


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def assert_refused_fast(fn, match: str = 'pixels') -> None:
    before, t0 = _maxrss_mb(), time.process_time()
    with pytest.raises(MessageFormatError, match=match):
        fn()
    elapsed, grown = time.process_time() - t0, _maxrss_mb() - before
    assert elapsed < MAX_SECONDS, f'refusal took {elapsed:.2f} s of CPU'
    assert grown < MAX_RSS_GROWTH_MB, f'peak RSS grew by {grown:.0f} MB'


@pytest.fixture(scope='module')
def bomb() -> bytes:
    data = png_bomb()
    assert len(data) < 1 << 20       # under 1 MB on the wire ...
    assert declared_size(data) == ('png', BOMB_SIDE, BOMB_SIDE)   # ... 400 MB once decoded
    return data


def test_png_bomb_refused_before_decoding(bomb):
    for fmt in ('png', 'rgb8; png compressed bgr8', 'mono8; png compressed mono8'):
        assert_refused_fast(lambda f=fmt: compressed_to_numpy(msg(bomb, f)))


def test_png_bomb_refused_in_the_shared_decode_path(bomb):
    m = msg(bomb, 'rgb8; png compressed bgr8')
    assert_refused_fast(lambda: decode_color(m, (64, 64)))
    assert_refused_fast(lambda: decode_mask(msg(bomb, 'mono8; png compressed mono8'), (64, 64)))
    assert_refused_fast(lambda: decode_image('color', m, (64, 64)))    # what bag2dataset pass 2 calls


def test_forged_png_and_jpeg_headers_refused():
    cases = ((forged_png(BOMB_SIDE, BOMB_SIDE), 'png'), (forged_jpeg(BOMB_SIDE, BOMB_SIDE), 'jpeg'),
             (forged_jpeg(65535, 65535), 'rgb8; jpeg compressed bgr8'), (forged_png(2 ** 31 - 1, 1), 'png'))
    for payload, fmt in cases:
        assert_refused_fast(lambda p=payload, f=fmt: compressed_to_numpy(msg(p, f)))
        assert_refused_fast(lambda p=payload, f=fmt: decode_color(msg(p, f), (64, 64)))


def test_compressed_depth_bomb_refused():
    fmt = '16UC1; compressedDepth png'
    with_header = DEPTH_HEADER.pack(1, 0.0, 0.0) + forged_png(BOMB_SIDE, BOMB_SIDE, 16)
    assert_refused_fast(lambda: compressed_to_numpy(msg(with_header, fmt)))
    assert_refused_fast(lambda: decode_depth(msg(with_header, fmt), (64, 64)))
    bare = forged_png(BOMB_SIDE, BOMB_SIDE, 16)      # pre-Jazzy publishers: no 12-byte header
    assert_refused_fast(lambda: compressed_to_numpy(msg(bare, fmt)))


def test_empty_declared_size_and_junk_refused():
    assert_refused_fast(lambda: compressed_to_numpy(msg(forged_png(0, 10), 'png')), 'empty')
    assert_refused_fast(lambda: compressed_to_numpy(msg(forged_jpeg(10, 0), 'jpeg')), 'empty')
    no_sof = b'\xff\xd8\xff\xe0\x00\x10' + b'J' * 14 + b'\xff\xda\x00\x02' + b'\x00' * 32
    assert_refused_fast(lambda: compressed_to_numpy(msg(no_sof, 'jpeg')), 'frame header')
    assert_refused_fast(lambda: compressed_to_numpy(msg(b'BM' + b'\x00' * 60, 'png')), 'neither a PNG nor a JPEG')
    assert_refused_fast(lambda: compressed_to_numpy(msg(b'\x89PNG\r\n\x1a\n\x00', 'png')), 'IHDR')


def test_max_pixels_and_expected_size_parameters():
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)
    png = cv2.imencode('.png', rgb)[1].tobytes()
    m = msg(png, 'rgb8; png compressed bgr8')
    assert compressed_to_numpy(m, max_pixels=64 * 48)[0].shape == (48, 64, 3)
    assert_refused_fast(lambda: compressed_to_numpy(m, max_pixels=64 * 48 - 1))
    assert compressed_to_numpy(m, expected_size=(64, 48))[0].shape == (48, 64, 3)
    assert_refused_fast(lambda: compressed_to_numpy(m, expected_size=(640, 480)), 'camera_info says 640x480')
    assert_refused_fast(lambda: decode_color(m, (32, 32), expected_size=(48, 64)), 'camera_info')
    out, src = decode_color(m, (32, 32), expected_size=(64, 48))
    assert out.shape == (32, 32, 3) and src == (64, 48)


def test_normal_frames_still_decode():
    rgb = np.random.default_rng(1).integers(0, 255, (480, 640, 3), np.uint8)
    for ext, fmt in (('.png', 'rgb8; png compressed bgr8'), ('.jpg', 'rgb8; jpeg compressed bgr8')):
        out, enc = compressed_to_numpy(msg(cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes(), fmt))
        assert enc == 'rgb8' and out.shape == (480, 640, 3)
        if ext == '.png':
            np.testing.assert_array_equal(out, rgb)
    # a progressive JPEG (SOF2) with an EXIF-like APP1 segment before its frame header
    prog = cv2.imencode('.jpg', rgb, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    assert b'\xff\xc2' in prog
    app1 = b'\xff\xe1' + struct.pack('>H', 2 + 30000) + b'\x00' * 30000
    prog = prog[:2] + app1 + prog[2:]
    assert declared_size(prog) == ('jpeg', 640, 480)
    assert compressed_to_numpy(msg(prog, 'jpeg'))[0].shape == (480, 640, 3)
    mm = np.random.default_rng(2).integers(0, 5000, (480, 640), np.uint16)
    payload = DEPTH_HEADER.pack(1, 0.0, 0.0) + cv2.imencode('.png', mm)[1].tobytes()
    depth_msg = msg(payload, '16UC1; compressedDepth png')
    out, enc = compressed_to_numpy(depth_msg)
    assert enc == '16UC1'
    np.testing.assert_array_equal(out, mm)
    depth, src = decode_depth(depth_msg, (64, 64), expected_size=(640, 480))
    assert depth.shape == (64, 64) and src == (640, 480)
    # a full-HD RealSense colour frame is far inside the default limit
    assert 1920 * 1080 < MAX_PIXELS
