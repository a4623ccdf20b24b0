"""Image messages -> arrays at the model resolution; shared by bag2dataset and the predictor node.

Colour -> (H, W, 3) uint8 RGB; depth (16UC1 mm / 32FC1 m / compressedDepth) -> (H, W) float32 metres with NaN
invalid; masks (mono8) -> (H, W) uint8 {0, 1}. Every function also returns the source (width, height), so
callers can check alignment and pick the matching camera_info. Malformed input raises MessageFormatError.

CompressedImage payloads are bounded before decoding (decompression bombs): the size their PNG / JPEG header
declares must be at most `max_pixels` (default `msg_adapters.compressed.MAX_PIXELS`, 4096 x 4096) and, when
the caller passes `expected_size` (width, height; e.g. the latest camera_info), equal to it. Raw Images need
no such bound (their pixels are already in the message, whose length is checked); `expected_size` applies to
them too.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from msg_adapters import (
    MessageFormatError,
    check_image,
    compressed_to_numpy,
    image_to_numpy,
    to_depth_m,
    to_mask,
    to_rgb,
)
from msg_adapters.compressed import MAX_PIXELS

from .resize import resize_depth, resize_mask, resize_rgb

Size = tuple[int, int]   # (width, height)


def _raw(msg: Any, max_pixels: int = MAX_PIXELS, expected_size: Size | None = None) -> tuple[np.ndarray, str]:
    if hasattr(msg, 'encoding'):
        if expected_size is not None:
            _, height, width, _ = check_image(msg)
            if (width, height) != tuple(expected_size):
                raise MessageFormatError('height/width', f'image is {width}x{height}, camera_info says '
                                         f'{expected_size[0]}x{expected_size[1]}')
        return image_to_numpy(msg), str(msg.encoding)
    return compressed_to_numpy(msg, max_pixels, expected_size)


def decode_color(msg: Any, size: Size, max_pixels: int = MAX_PIXELS, expected_size: Size | None = None
                 ) -> tuple[np.ndarray, Size]:
    arr, enc = _raw(msg, max_pixels, expected_size)
    return resize_rgb(to_rgb(arr, enc), size), (arr.shape[1], arr.shape[0])


def decode_depth(msg: Any, size: Size, depth_scale_m: float = 1e-3, min_valid_fraction: float = 0.5,
                 max_pixels: int = MAX_PIXELS, expected_size: Size | None = None) -> tuple[np.ndarray, Size]:
    arr, enc = _raw(msg, max_pixels, expected_size)
    depth = to_depth_m(arr, enc, depth_scale_m)
    return resize_depth(depth, size, min_valid_fraction), (arr.shape[1], arr.shape[0])


def decode_mask(msg: Any, size: Size, max_pixels: int = MAX_PIXELS, expected_size: Size | None = None
                ) -> tuple[np.ndarray, Size]:
    arr, enc = _raw(msg, max_pixels, expected_size)
    return resize_mask(to_mask(arr, enc), size), (arr.shape[1], arr.shape[0])


def decode_image(role: str, msg: Any, size: Size, depth_scale_m: float = 1e-3, min_valid_fraction: float = 0.5,
                 max_pixels: int = MAX_PIXELS, expected_size: Size | None = None) -> tuple[np.ndarray, Size]:
    """By role: 'color', 'depth', or a mask role."""
    if role == 'color':
        return decode_color(msg, size, max_pixels, expected_size)
    if role == 'depth':
        return decode_depth(msg, size, depth_scale_m, min_valid_fraction, max_pixels, expected_size)
    return decode_mask(msg, size, max_pixels, expected_size)
