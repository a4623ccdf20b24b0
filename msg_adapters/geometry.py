"""Pose-carrying messages (Pose, PoseStamped, Transform, TransformStamped) -> position + unit quaternion.

Quaternions are (x, y, z, w), ROS order. A quaternion whose norm is off by more than `tol` is rejected
rather than silently normalised: it usually means a wrong field mapping upstream.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import MessageFormatError

QUAT_NORM_TOL = 1e-3


def pose_to_numpy(msg: Any, tol: float = QUAT_NORM_TOL) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), quaternion xyzw (4,)) as float64 from any pose-carrying message."""
    if hasattr(msg, 'pose') and hasattr(msg.pose, 'position'):      # PoseStamped
        msg = msg.pose
    if hasattr(msg, 'transform'):                                   # TransformStamped
        msg = msg.transform
    if hasattr(msg, 'position') and hasattr(msg, 'orientation'):    # Pose
        p, q = msg.position, msg.orientation
    elif hasattr(msg, 'translation') and hasattr(msg, 'rotation'):  # Transform
        p, q = msg.translation, msg.rotation
    else:
        raise MessageFormatError('msg', f'{type(msg).__name__} carries no pose (position/orientation or '
                                 'translation/rotation)')
    pos = np.array([p.x, p.y, p.z], dtype=np.float64)
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    if not np.all(np.isfinite(pos)):
        raise MessageFormatError('position', f'non-finite values {pos.tolist()}')
    if not np.all(np.isfinite(quat)):
        raise MessageFormatError('orientation', f'non-finite quaternion {quat.tolist()}')
    norm = float(np.linalg.norm(quat))
    if not math.isclose(norm, 1.0, abs_tol=tol):
        raise MessageFormatError('orientation', f'quaternion {quat.tolist()} has norm {norm:.6f}, expected 1 '
                                 f'(tolerance {tol})')
    return pos, quat / norm
