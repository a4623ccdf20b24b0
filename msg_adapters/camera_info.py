"""sensor_msgs/CameraInfo -> pinhole intrinsics, and how intrinsics change under crop and resize.

Pixel convention: pixel (u, v) covers [u, u+1) and its centre is at u + 0.5, which makes a resize by factor
s map a principal point cx to (cx + 0.5) * s - 0.5 (what cv2.resize with INTER_AREA does to image content).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ._fields import float_array_field
from .errors import MessageFormatError


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = 'plumb_bob'
    d: tuple[float, ...] = field(default_factory=tuple)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def as_array(self) -> np.ndarray:
        """(fx, fy, cx, cy) as float32, the per-frame layout of the clip dataset."""
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float32)

    def crop(self, x0: int, y0: int, width: int, height: int) -> Intrinsics:
        if x0 < 0 or y0 < 0 or width <= 0 or height <= 0 or x0 + width > self.width or y0 + height > self.height:
            raise MessageFormatError('crop', f'window x0={x0} y0={y0} {width}x{height} is outside the '
                                     f'{self.width}x{self.height} image')
        return replace(self, width=width, height=height, cx=self.cx - x0, cy=self.cy - y0)

    def resize(self, width: int, height: int) -> Intrinsics:
        sx, sy = width / self.width, height / self.height
        return replace(self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy,
                       cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)

    def center_crop_resize(self, width: int, height: int) -> Intrinsics:
        x0, y0, cw, ch = center_crop_window(self.width, self.height, width, height)
        return self.crop(x0, y0, cw, ch).resize(width, height)


def center_crop_window(src_w: int, src_h: int, dst_w: int, dst_h: int) -> tuple[int, int, int, int]:
    """The largest centred (x0, y0, w, h) window of the source with the destination's aspect ratio."""
    if min(src_w, src_h, dst_w, dst_h) <= 0:
        raise MessageFormatError('size', f'sizes must be positive, got source {src_w}x{src_h}, '
                                 f'target {dst_w}x{dst_h}')
    if src_w * dst_h > src_h * dst_w:  # source is wider: crop columns
        cw, ch = round(src_h * dst_w / dst_h), src_h
    else:
        cw, ch = src_w, round(src_w * dst_h / dst_w)
    return (src_w - cw) // 2, (src_h - ch) // 2, cw, ch


def camera_info_to_intrinsics(msg: Any) -> Intrinsics:
    k = np.asarray(msg.k, dtype=np.float64).reshape(-1)
    if k.size != 9:
        raise MessageFormatError('k', f'expected 9 values, got {k.size}')
    width, height = int(msg.width), int(msg.height)
    fx, fy, cx, cy = float(k[0]), float(k[4]), float(k[2]), float(k[5])
    if width <= 0 or height <= 0:
        raise MessageFormatError('width/height', f'must be positive, got width={width} height={height}')
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise MessageFormatError('k', f'expected finite fx, fy > 0, got fx={fx} fy={fy} cx={cx} cy={cy}')
    d = tuple(float(v) for v in np.asarray(msg.d, dtype=np.float64).reshape(-1))
    return Intrinsics(width, height, fx, fy, cx, cy, str(msg.distortion_model), d)


def intrinsics_to_camera_info(intr: Intrinsics, msg_cls: type, header: Any, roi: Any = None) -> Any:
    """Build a CameraInfo of class `msg_cls`; rosbags classes also need the RegionOfInterest instance."""
    k = intr.matrix().reshape(-1)
    p = np.array([intr.fx, 0, intr.cx, 0, 0, intr.fy, intr.cy, 0, 0, 0, 1, 0], dtype=np.float64)
    kwargs = dict(header=header, height=intr.height, width=intr.width, distortion_model=intr.distortion_model,
                  d=float_array_field(msg_cls, intr.d), k=float_array_field(msg_cls, k),
                  r=float_array_field(msg_cls, np.eye(3).reshape(-1)), p=float_array_field(msg_cls, p),
                  binning_x=0, binning_y=0)
    if roi is not None:
        kwargs['roi'] = roi
    return msg_cls(**kwargs)
