"""The fixed third-person camera of the simulated demos: where it is, and its pinhole model.

A MuJoCo free camera (lookat / distance / azimuth / elevation) rather than one of Meta-World's `corner*`
cameras, which are rolled by 180 degrees. MuJoCo's scene camera is a stereo pair; the pose we report is
their average (`mjv_averageCamera`), converted to the OpenCV optical convention used by ROS camera frames
(x right, y down, z forward).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from msg_adapters import Intrinsics

# Moved to the point-cloud module (the DP3 export and the policy use them too); imported here for old callers.
from ..data.point_cloud import backproject, quat_xyzw_to_rotation  # noqa: F401


@dataclass
class CameraConfig:
    lookat: list[float] = field(default_factory=lambda: [0.0, 0.62, 0.1])
    distance: float = 1.05
    azimuth: float = 145.0
    elevation: float = -35.0
    fovy: float = 45.0          # vertical field of view, degrees


def intrinsics(width: int, height: int, fovy_deg: float) -> Intrinsics:
    """MuJoCo renders a symmetric frustum: square pixels, principal point at the image centre."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return Intrinsics(width, height, f, f, width / 2 - 0.5, height / 2 - 0.5, 'plumb_bob', (0.0,) * 5)


def optical_pose(pos: np.ndarray, forward: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world (position, rotation matrix) in the optical convention from an OpenGL camera."""
    forward = forward / np.linalg.norm(forward)
    up = up / np.linalg.norm(up)
    right = np.cross(forward, up)
    rot = np.stack([right, -up, forward], axis=1)   # columns: optical x, y, z in world coordinates
    return np.asarray(pos, dtype=np.float64), rot


def rotation_to_quat_xyzw(rot: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion (x, y, z, w) with w >= 0."""
    m = rot
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.asarray(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q
