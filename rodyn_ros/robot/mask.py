"""The kinematic robot mask: the arm's own model (URDF or MJCF, compiled by MuJoCo), its joint states and the
camera's pose and intrinsics give the robot's silhouette exactly, with no learning. No rclpy, no GL context.

Each pixel's ray (pinhole model: the stored intrinsics at the model resolution, pixel centres at integer
coordinates) is cast from the camera's optical frame into the posed model (`mujoco.mj_multiRay`); a pixel is
robot where its ray first hits a visible geom of a robot body (the subtree of `root_body`). Other bodies of the
model (a table, a scene) neither count nor occlude. With an observed depth image, robot pixels where the scene
is nearer than the robot by more than `occlusion_m` are dropped (something is in front of the arm).
"""
from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from msg_adapters import Intrinsics

from .description import RobotModel, RobotModelError, parse_joint_map  # noqa: F401 - parse_joint_map re-exported
from .tf_tree import quat_to_matrix

log = logging.getLogger(__name__)

VISIBLE_GROUPS = (0, 1, 2)     # MuJoCo's default visible geom groups (group 3+: collision-only by convention)


KinematicMaskError = RobotModelError    # the name the node's mask source reports under


def parse_pose(text: str | Iterable[float]) -> tuple[np.ndarray, np.ndarray]:
    """'x y z qx qy qz qw' (the numbers of a static transform from the model's root frame to the camera's optical
    frame: x right, y down, z forward) -> camera-to-model (position, 3x3 rotation)."""
    vals = [float(v) for v in (re.split(r'[\s,]+', text.strip()) if isinstance(text, str) else text) if v != '']
    if len(vals) != 7:
        raise KinematicMaskError(f'camera pose: expected 7 numbers "x y z qx qy qz qw", got {len(vals)}: {text!r}')
    q = np.asarray(vals[3:], np.float64)
    n = float(np.linalg.norm(q))
    if not np.isfinite(vals).all() or abs(n - 1.0) > 0.01:
        raise KinematicMaskError(f'camera pose: the quaternion (qx qy qz qw) must be unit, got norm {n:.4f}')
    rot = quat_to_matrix(q)
    return np.asarray(vals[:3], np.float64), rot


class KinematicMask:
    """One robot model loaded once; `set_joints` from joint states, `render` a mask for given intrinsics."""

    def __init__(self, model: RobotModel | str | Path, camera_pose: tuple[np.ndarray, np.ndarray],
                 joint_map: Mapping[str, str] | None = None, root_body: str = '', mesh_dir: str | Path | None = None,
                 max_range_m: float = 20.0, package_path: Iterable[str | Path] = ()):
        if not isinstance(model, RobotModel):
            model = RobotModel.from_file(model, mesh_dir, package_path, joint_map)
        self.robot = model
        self.mj = model.mj
        m = self.model = model.model
        self.data = model.data
        bodies = model.body_names()
        if root_body and root_body not in bodies:
            raise KinematicMaskError(f'root_body {root_body!r} is not a body of {model.what} (bodies: '
                                     f'{", ".join(b for b in bodies if b)})')
        root = bodies.index(root_body) if root_body else 0

        def is_robot(b: int) -> bool:      # root == 0 (no root_body): every body but the world
            while b not in (0, root):
                b = int(m.body_parentid[b])
            return b == root and (b != 0 or root == 0)

        robot_body = np.array([b != 0 and is_robot(b) for b in range(m.nbody)])
        visible = np.isin(m.geom_group, VISIBLE_GROUPS) & (m.geom_rgba[:, 3] > 0)
        self.robot_geom = robot_body[m.geom_bodyid] & visible
        if not self.robot_geom.any():
            raise KinematicMaskError(f'{model.what}: no visible geom under body {root_body or "world"!r}')
        # cast rays at the robot's geoms only: they go to group 0, everything else to group 5 (masked out)
        m.geom_group[:] = np.where(self.robot_geom, 0, 5)
        self.geomgroup = np.array([1, 0, 0, 0, 0, 0], np.uint8)
        self.joint_names = model.joint_names
        self.cam_pos, self.cam_rot = (np.asarray(camera_pose[0], np.float64), np.asarray(camera_pose[1], np.float64))
        self.max_range_m = max_range_m
        self._rays: tuple[tuple, np.ndarray] | None = None

    def set_camera(self, camera_pose: tuple[np.ndarray, np.ndarray]) -> None:
        """A new camera pose (camera-to-model position, rotation); the cached rays follow it."""
        pos, rot = (np.asarray(camera_pose[0], np.float64), np.asarray(camera_pose[1], np.float64))
        if not (np.array_equal(pos, self.cam_pos) and np.array_equal(rot, self.cam_rot)):
            self.cam_pos, self.cam_rot, self._rays = pos, rot, None

    def set_joints(self, names: Iterable[str], positions: Iterable[float]) -> int:
        """Pose the arm from a JointState (see RobotModel.set_joints); returns how many joints were set."""
        return self.robot.set_joints(names, positions)

    def pose_and_render(self, names: Iterable[str], positions: Iterable[float], intr: Intrinsics,
                        depth: np.ndarray | None = None, occlusion_m: float = 0.0, frame_id: str = '') -> np.ndarray:
        """set_joints then render: the mask alone (the interface serving.masks.KinematicMaskSource uses)."""
        self.set_joints(names, positions)
        return self.render(intr, depth, occlusion_m)[0]

    def _directions(self, intr: Intrinsics) -> np.ndarray:
        key = (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
        if self._rays is None or self._rays[0] != key:
            v, u = np.mgrid[0:intr.height, 0:intr.width].astype(np.float64)
            cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
            self._rays = key, np.ascontiguousarray(cam.reshape(-1, 3) @ self.cam_rot.T)   # z = 1 in the camera
        return self._rays[1]

    def render(self, intr: Intrinsics, depth: np.ndarray | None = None,
               occlusion_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(h, w) uint8 {0, 1} robot mask and (h, w) float32 z-depth of the robot (NaN elsewhere), from the
        current joints. With `depth` (observed metres, NaN invalid) and occlusion_m > 0, robot pixels whose
        observed depth is nearer than the robot's by more than occlusion_m are dropped."""
        vec = self._directions(intr)
        n = len(vec)
        geom = np.full(n, -1, np.int32)
        dist = np.full(n, -1.0, np.float64)
        self.mj.mj_multiRay(self.model, self.data, self.cam_pos, vec.reshape(-1), self.geomgroup, 1, -1, geom,
                            dist, n, self.max_range_m)
        hit = geom >= 0
        z = np.where(hit, dist, np.nan).astype(np.float32).reshape(intr.height, intr.width)  # |vec| z-component 1
        mask = hit.reshape(intr.height, intr.width)
        if depth is not None and occlusion_m > 0:
            mask &= ~(np.isfinite(depth) & (depth < z - occlusion_m))
        return mask.astype(np.uint8), np.where(mask, z, np.nan).astype(np.float32)
