"""Image messages -> arrays at the model resolution; shared by bag2dataset and the predictor node.

Colour -> (H, W, 3) uint8 RGB; depth (16UC1 mm / 32FC1 m / compressedDepth) -> (H, W) float32 metres with NaN
invalid; masks (mono8) -> (H, W) uint8 {0, 1}. Every function also returns the source (width, height), so
callers can check alignment and pick the matching camera_info. Malformed input raises MessageFormatError.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from msg_adapters import compressed_to_numpy, image_to_numpy, to_depth_m, to_mask, to_rgb

from .resize import resize_depth, resize_mask, resize_rgb


def _raw(msg: Any) -> tuple[np.ndarray, str]:
    if hasattr(msg, 'encoding'):
        return image_to_numpy(msg), str(msg.encoding)
    return compressed_to_numpy(msg)


def decode_color(msg: Any, size: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    arr, enc = _raw(msg)
    return resize_rgb(to_rgb(arr, enc), size), (arr.shape[1], arr.shape[0])


def decode_depth(msg: Any, size: tuple[int, int], depth_scale_m: float = 1e-3, min_valid_fraction: float = 0.5
                 ) -> tuple[np.ndarray, tuple[int, int]]:
    arr, enc = _raw(msg)
    depth = to_depth_m(arr, enc, depth_scale_m)
    return resize_depth(depth, size, min_valid_fraction), (arr.shape[1], arr.shape[0])


def decode_mask(msg: Any, size: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    arr, enc = _raw(msg)
    return resize_mask(to_mask(arr, enc), size), (arr.shape[1], arr.shape[0])


def decode_image(role: str, msg: Any, size: tuple[int, int], depth_scale_m: float = 1e-3,
                 min_valid_fraction: float = 0.5) -> tuple[np.ndarray, tuple[int, int]]:
    """By role: 'color', 'depth', or a mask role."""
    if role == 'color':
        return decode_color(msg, size)
    if role == 'depth':
        return decode_depth(msg, size, depth_scale_m, min_valid_fraction)
    return decode_mask(msg, size)
