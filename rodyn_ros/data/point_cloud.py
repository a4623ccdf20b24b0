"""Point clouds from 2.5D frames: back-projection into the world / robot-base frame, a workspace crop and
farthest-point sampling, in plain numpy (what the DP3 export and the point-cloud policy both use).

Conventions are the clip store's (docs/dataset_format.md): depth in metres (NaN / <= 0 = invalid),
intrinsics (fx, fy, cx, cy) at the stored resolution with pixel centres at integer coordinates, and the
camera pose camera-to-world in the optical convention (x right, y down, z forward), stored per frame as
`camera_pose` = x, y, z, qx, qy, qz, qw.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

IntrinsicsLike = Any   # msg_adapters.Intrinsics (fx, fy, cx, cy attributes) or a sequence (fx, fy, cx, cy)


def _fxfycxcy(intr: IntrinsicsLike) -> tuple[float, float, float, float]:
    if hasattr(intr, 'fx'):
        return float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy)
    k = np.asarray(intr, dtype=np.float64).ravel()
    if k.shape != (4,):
        raise ValueError(f'intrinsics must be (fx, fy, cx, cy) or an Intrinsics, got shape {k.shape}')
    return float(k[0]), float(k[1]), float(k[2]), float(k[3])


def quat_xyzw_to_rotation(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation matrix (the input is normalized first)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def camera_pose_from_row(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A stored `camera_pose` row (x, y, z, qx, qy, qz, qw) -> (position (3,), rotation (3, 3)) camera-to-world."""
    pose = np.asarray(pose, dtype=np.float64).ravel()
    if pose.shape != (7,) or not np.all(np.isfinite(pose)):
        raise ValueError(f'a camera pose is 7 finite values x, y, z, qx, qy, qz, qw; got {pose.tolist()}')
    if not 0.5 < np.linalg.norm(pose[3:]) < 2.0:
        raise ValueError(f'camera pose quaternion {pose[3:].tolist()} is far from unit length')
    return pose[:3], quat_xyzw_to_rotation(pose[3:])


def backproject(depth: np.ndarray, intr: IntrinsicsLike, cam_pos: np.ndarray, cam_rot: np.ndarray) -> np.ndarray:
    """(H, W) z-depth in metres -> (H, W, 3) world points (NaN where depth is NaN)."""
    fx, fy, cx, cy = _fxfycxcy(intr)
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = depth.astype(np.float64)
    pts = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)
    return pts @ np.asarray(cam_rot, np.float64).T + np.asarray(cam_pos, np.float64)


def backproject_cloud(depth_m: np.ndarray, rgb: np.ndarray, intrinsics: IntrinsicsLike, cam_pos: np.ndarray,
                      cam_rot: np.ndarray) -> np.ndarray:
    """(H, W) depth + (H, W, 3) uint8 colour -> (M, 6) float32 xyz (world frame) + rgb in [0, 1], one point
    per pixel with valid depth (finite and > 0), in row-major pixel order."""
    depth_m = np.asarray(depth_m)
    rgb = np.asarray(rgb)
    if depth_m.ndim != 2 or rgb.shape != (*depth_m.shape, 3):
        raise ValueError(f'need depth (H, W) and rgb (H, W, 3) of the same size, got {depth_m.shape} and {rgb.shape}')
    with np.errstate(invalid='ignore'):
        valid = np.isfinite(depth_m) & (depth_m > 0)
    fx, fy, cx, cy = _fxfycxcy(intrinsics)
    v, u = np.nonzero(valid)
    z = depth_m[v, u].astype(np.float64)
    cam = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)
    xyz = cam @ np.asarray(cam_rot, np.float64).T + np.asarray(cam_pos, np.float64)
    out = np.empty((len(z), 6), np.float32)
    out[:, :3] = xyz
    out[:, 3:] = rgb[v, u].astype(np.float32) / 255.0
    return out


@dataclass
class Workspace:
    """An axis-aligned box in the world / robot-base frame (metres); points outside are cropped.

    The defaults fit the Meta-World table as the sim's camera sees it (rodyn_ros/sim/camera.py, world frame
    = MuJoCo's, tabletop at z = 0): x and y keep the table's usable area (the raised table borders at
    x = -0.68, y = 0.2 and y = 0.98 are outside), z starts 1 cm above the tabletop (the table plane itself is
    dropped, as DP3 crops it; objects resting on it keep all but their lowest centimetre) and ends above the
    arm's highest reach (hand_high z = 0.7). Every task object of the sample store (push, pick-place, hammer,
    drawer-open) lies inside. A real robot needs its own box, in its base frame.
    """

    box_min: list[float] = field(default_factory=lambda: [-0.6, 0.25, 0.01])
    box_max: list[float] = field(default_factory=lambda: [0.6, 0.96, 0.8])

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.box_min, np.float64), np.asarray(self.box_max, np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f'workspace box_min / box_max must be 3 finite values each, got {self.box_min}, '
                             f'{self.box_max}')
        if np.any(lo >= hi):
            raise ValueError(f'workspace box_min {self.box_min} must be below box_max {self.box_max} on every axis')
        self.box_min, self.box_max = lo.tolist(), hi.tolist()

    @classmethod
    def parse(cls, text: str | Sequence[float]) -> Workspace:
        """'x0,y0,z0,x1,y1,z1' (or a sequence of six numbers) -> Workspace."""
        vals = [float(v) for v in text.replace(',', ' ').split()] if isinstance(text, str) else [float(v) for v in text]
        if len(vals) != 6:
            raise ValueError(f'a workspace is 6 numbers x_min,y_min,z_min,x_max,y_max,z_max; got {text!r}')
        return cls(vals[:3], vals[3:])


def crop_workspace(points: np.ndarray, box_min: Sequence[float], box_max: Sequence[float]) -> np.ndarray:
    """The rows of (M, >=3) `points` whose xyz lies inside [box_min, box_max] (inclusive)."""
    xyz = points[:, :3]
    inside = np.all((xyz >= np.asarray(box_min, points.dtype)) & (xyz <= np.asarray(box_max, points.dtype)), axis=1)
    return points[inside]


def farthest_point_sample(points: np.ndarray, n: int, rng_or_seed: np.random.Generator | int | None = 0
                          ) -> np.ndarray:
    """`n` rows of (M, D) `points` by farthest-point sampling on xyz (the first point drawn from the seed).

    With M <= n every point is kept and the rest is filled by repeating points drawn from the seed (DP3 pads
    with zeros, which would put a cluster at the origin; repeats leave the cloud's shape unchanged). With
    M = 0 the result is n zero rows. Deterministic for an int seed; O(n * M) in numpy."""
    if n < 1:
        raise ValueError(f'n must be >= 1, got {n}')
    points = np.asarray(points)
    rng = rng_or_seed if isinstance(rng_or_seed, np.random.Generator) else np.random.default_rng(rng_or_seed)
    m = len(points)
    if m == 0:
        return np.zeros((n, points.shape[1] if points.ndim == 2 else 6), points.dtype)
    if m <= n:
        extra = rng.integers(0, m, size=n - m)
        return np.concatenate([points, points[extra]], axis=0)
    # One contiguous array per axis and in-place ufuncs: ~12 us per selected point at M = 4000 (a (M, 3)
    # row-wise sum is ~10x slower).
    x, y, z = (np.ascontiguousarray(points[:, i], dtype=np.float32) for i in range(3))
    chosen = np.empty(n, np.int64)
    dist = np.full(m, np.inf, np.float32)
    acc, tmp = np.empty(m, np.float32), np.empty(m, np.float32)
    j = int(rng.integers(0, m))
    for i in range(n):
        chosen[i] = j
        np.subtract(x, x[j], out=acc)
        np.multiply(acc, acc, out=acc)
        for axis in (y, z):
            np.subtract(axis, axis[j], out=tmp)
            np.multiply(tmp, tmp, out=tmp)
            acc += tmp
        np.minimum(dist, acc, out=dist)
        j = int(dist.argmax())
    return points[chosen]


def observation_cloud(rgb: np.ndarray, depth: np.ndarray, intrinsics: IntrinsicsLike, cam_pos: np.ndarray,
                      cam_rot: np.ndarray, workspace: Workspace | None = None, n_points: int = 512,
                      seed: np.random.Generator | int | None = 0) -> np.ndarray:
    """One frame -> the (n_points, 6) float32 cloud a point-cloud policy sees: back-project the valid depth
    into the world frame, crop to `workspace` (default: the Meta-World table), farthest-point sample."""
    ws = workspace or Workspace()
    cloud = backproject_cloud(depth, rgb, intrinsics, cam_pos, cam_rot)
    cloud = crop_workspace(cloud, ws.box_min, ws.box_max)
    return farthest_point_sample(cloud, n_points, seed).astype(np.float32, copy=False)
