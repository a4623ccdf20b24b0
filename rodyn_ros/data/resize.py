"""Centre-crop + resize of RGB, metric depth and masks to the dataset resolution (pure functions).

RGB uses area interpolation; depth is averaged over valid pixels only (a block with too few valid pixels
becomes NaN, so holes never blend into fake surfaces); masks use nearest neighbour. The intrinsics that
go with the output come from `Intrinsics.center_crop_resize`, which uses the same crop window.
"""
from __future__ import annotations

import cv2
import numpy as np

from msg_adapters import center_crop_window


def _crop(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    h, w = img.shape[:2]
    x0, y0, cw, ch = center_crop_window(w, h, size[0], size[1])
    return img[y0:y0 + ch, x0:x0 + cw]


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (size[1], size[0], 3) uint8; size is (width, height)."""
    crop = _crop(rgb, size)
    if crop.shape[1] == size[0] and crop.shape[0] == size[1]:
        return np.ascontiguousarray(crop)
    return cv2.resize(crop, size, interpolation=cv2.INTER_AREA)


def resize_depth(depth: np.ndarray, size: tuple[int, int], min_valid_fraction: float = 0.5) -> np.ndarray:
    """(H, W) float32 metres with NaN invalid -> (size[1], size[0]) float32, averaging valid pixels only."""
    crop = _crop(depth, size)
    if crop.shape[1] == size[0] and crop.shape[0] == size[1]:
        return np.ascontiguousarray(crop, dtype=np.float32)
    valid = np.isfinite(crop)
    filled = np.where(valid, crop, 0.0).astype(np.float32)
    total = cv2.resize(filled, size, interpolation=cv2.INTER_AREA)
    frac = cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    out = np.full(frac.shape, np.nan, dtype=np.float32)
    ok = frac >= max(min_valid_fraction, 1e-6)
    out[ok] = total[ok] / frac[ok]
    return out


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 -> (size[1], size[0]) uint8 by nearest neighbour (labels never blend)."""
    crop = _crop(mask, size)
    if crop.shape[1] == size[0] and crop.shape[0] == size[1]:
        return np.ascontiguousarray(crop)
    return cv2.resize(crop, size, interpolation=cv2.INTER_NEAREST)


def sample_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) metres -> (size[1], size[0]): the source pixel under each output pixel's centre, unaveraged.
    The kinematic mask's occlusion test reads this: an averaged edge pixel mixes the arm with what is
    behind or in front of it, a point sample says which surface the pixel's centre ray meets."""
    crop = _crop(depth, size)
    ch, cw = crop.shape[:2]
    cols = np.minimum(((np.arange(size[0]) + 0.5) * cw / size[0]).astype(np.int64), cw - 1)
    rows = np.minimum(((np.arange(size[1]) + 0.5) * ch / size[1]).astype(np.int64), ch - 1)
    return np.ascontiguousarray(crop[np.ix_(rows, cols)], dtype=np.float32)
