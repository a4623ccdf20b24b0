"""Static transforms (what /tf_static carries) as a graph, and the pose of one frame in another.

tf2 keeps a tree of parent -> child transforms; a lookup walks it in either direction. The converter and the
node only need the fixed part (the camera's mounting: a hand-eye calibration published by
static_transform_publisher, realsense-ros' camera_link -> optical frame, robot_state_publisher's fixed
joints), so this is a plain breadth-first search over those edges, no time, no buffer. Frame ids are
compared without a leading '/' (tf2's convention since ROS 2).
"""
from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from typing import Any

import numpy as np

from ..data.point_cloud import quat_xyzw_to_rotation
from .description import RobotModelError


def quat_to_matrix(q: Iterable[float]) -> np.ndarray:
    """(qx, qy, qz, qw) -> 3x3 rotation; a zero or non-finite quaternion is an error, not a NaN matrix."""
    q = np.asarray(list(q), np.float64)
    n = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
    if not np.isfinite(n) or n < 1e-9:
        raise RobotModelError(f'transform: the quaternion {tuple(q.tolist())} is not a rotation')
    return quat_xyzw_to_rotation(q)


def _frame(name: str) -> str:
    return str(name).lstrip('/')


class TransformTree:
    """Edges parent -> child with the child's pose in the parent (translation, rotation matrix)."""

    def __init__(self) -> None:
        self.edges: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}
        self.count = 0

    def add(self, parent: str, child: str, translation: Iterable[float], quat_xyzw: Iterable[float]) -> None:
        p, c = _frame(parent), _frame(child)
        t = np.asarray(list(translation), np.float64)
        if not p or not c or p == c or t.shape != (3,) or not np.isfinite(t).all():
            return      # an unusable edge (empty / self frame, bad numbers) never joins the graph
        r = quat_to_matrix(quat_xyzw)
        self.edges.setdefault(p, []).append((c, t, r))
        self.edges.setdefault(c, []).append((p, -r.T @ t, r.T))     # the inverse, for walking up
        self.count += 1

    def add_message(self, msg: Any) -> int:
        """A tf2_msgs/TFMessage (or any object with .transforms of TransformStamped); returns edges added."""
        n = 0
        for ts in getattr(msg, 'transforms', []) or []:
            tr, rot = ts.transform.translation, ts.transform.rotation
            try:
                self.add(ts.header.frame_id, ts.child_frame_id, (tr.x, tr.y, tr.z), (rot.x, rot.y, rot.z, rot.w))
                n += 1
            except RobotModelError:
                continue
        return n

    @property
    def frames(self) -> list[str]:
        return sorted(self.edges)

    def pose(self, frame: str, in_frame: str) -> tuple[np.ndarray, np.ndarray]:
        """`frame`'s pose in `in_frame`: (position (3,), rotation (3, 3)) mapping frame coordinates to in_frame's.
        RobotModelError when the two are not connected, naming what is."""
        src, dst = _frame(in_frame), _frame(frame)
        if src == dst:
            return np.zeros(3), np.eye(3)
        seen = {src: (np.zeros(3), np.eye(3))}
        todo = deque([src])
        while todo:
            f = todo.popleft()
            t0, r0 = seen[f]
            for child, t, r in self.edges.get(f, []):
                if child not in seen:
                    seen[child] = (t0 + r0 @ t, r0 @ r)
                    if child == dst:
                        return seen[child]
                    todo.append(child)
        known = ', '.join(self.frames[:20]) or 'none'
        reach = ', '.join(sorted(seen)[:10])
        raise RobotModelError(f'no static transform chain from {src!r} to {dst!r} (frames on /tf_static: {known}; '
                              f'connected to {src!r}: {reach}). A camera on a moving link (a wrist camera) is not '
                              'supported; give camera_pose instead')


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """3x3 rotation -> (qx, qy, qz, qw) with qw >= 0."""
    from ..sim.camera import rotation_to_quat_xyzw  # numpy only; the one implementation in the package
    return rotation_to_quat_xyzw(np.asarray(rot, np.float64))
