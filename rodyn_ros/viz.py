"""Picture grids of 2.5D frames (RGB | depth colormap | mask), for previews, reconstructions and rollouts."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def depth_to_color(depth: np.ndarray, d_min: float | None = None, d_max: float | None = None) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB (turbo colormap, near = red), NaN drawn black."""
    valid = np.isfinite(depth)
    if d_min is None or d_max is None:
        vals = depth[valid]
        d_min, d_max = (float(np.percentile(vals, 1)), float(np.percentile(vals, 99))) if vals.size else (0.0, 1.0)
    norm = np.clip((np.nan_to_num(depth, nan=d_max) - d_min) / max(d_max - d_min, 1e-6), 0, 1)
    bgr = cv2.applyColorMap(((1 - norm) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    return rgb


def frame_tile(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray | None,
               depth_range: tuple[float, float] | None = None) -> np.ndarray:
    """One frame as [RGB | depth | mask] side by side."""
    h, w = rgb.shape[:2]
    d = depth_to_color(depth, *(depth_range or (None, None)))
    m = np.zeros((h, w, 3), np.uint8) if mask is None else np.repeat((mask > 0).astype(np.uint8)[..., None] * 255, 3, 2)
    return np.concatenate([rgb, d, m], axis=1)


def grid(rows: list[np.ndarray], pad: int = 2) -> np.ndarray:
    """Stack equally wide row images vertically with a white separator."""
    width = max(r.shape[1] for r in rows)
    out = []
    for r in rows:
        if r.shape[1] < width:
            r = np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255)
        out.extend([r, np.full((pad, width, 3), 255, np.uint8)])
    return np.concatenate(out[:-1], axis=0)


def save_png(path: str | Path, rgb: np.ndarray, scale: int = 1) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if scale > 1:
        rgb = cv2.resize(rgb, (rgb.shape[1] * scale, rgb.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f'could not write {path}')
    return path
