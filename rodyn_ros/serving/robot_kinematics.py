"""The node's view of the arm's own description: the robot model from a file or from the latched
/robot_description topic, the camera pose from a parameter or from /tf_static, and what is computed from
them (kinematic robot masks, the EE pose by forward kinematics, joint-space plans as EE poses).

The node's callbacks feed it (`set_description`, `add_static_transforms`); until the model and the camera
pose are known, `why_not_ready` says what is missing and masks are marked absent. One lock guards the posed
model: the worker renders masks while the callbacks compute forward kinematics. No rclpy.
"""
from __future__ import annotations

import threading
from typing import Any

import numpy as np

from msg_adapters import MessageFormatError

from ..robot.description import RobotModel, RobotModelError, parse_joint_map
from ..robot.mask import KinematicMask, parse_pose
from ..robot.tf_tree import TransformTree


def needs_kinematics(params: Any) -> bool:
    """Whether the node needs the arm's own model with these parameters."""
    return (params.mask_source == 'kinematic' or params.ee_pose_source == 'kinematic'
            or params.plan_type == 'joint_trajectory' or params.future_masks == 'rendered')


def needs_camera(params: Any) -> bool:
    """Whether the kinematics must see the arm from the camera (masks rendered in the image)."""
    return params.mask_source == 'kinematic' or params.future_masks == 'rendered'


class RobotKinematics:
    def __init__(self, params: Any, needs_camera: bool = True):
        p = params
        self.p = p
        self.lock = threading.Lock()
        self.joint_map = parse_joint_map(p.joint_name_map)
        self.package_path = [d for d in p.robot_package_path.split(':') if d]
        self.robot: RobotModel | None = None
        self.renderer: KinematicMask | None = None
        self.needs_camera = needs_camera
        self.camera = parse_pose(p.camera_pose) if p.camera_pose else None
        self.tree = TransformTree()
        self.model_source = ''
        self.error = ''
        if p.robot_model:           # a file: loaded now, a bad one is a start-up error
            self._install(RobotModel.from_file(p.robot_model, p.robot_mesh_dir or None, self.package_path,
                                               self.joint_map, p.robot_geometry), f'file {p.robot_model}')

    # -- inputs from the callbacks ---------------------------------------------------------------------------
    def set_description(self, text: str) -> str | None:
        """A /robot_description message; returns the reason it cannot be used (the previous model stays)."""
        if self.p.robot_model:
            return None          # the file parameter overrides the topic
        try:
            robot = RobotModel.from_urdf(text, mesh_dir=self.p.robot_mesh_dir or None, package_path=self.package_path,
                                         joint_map=self.joint_map, what=f'the URDF on {self.p.robot_description_topic}',
                                         geometry=self.p.robot_geometry)
            self._install(robot, f'topic {self.p.robot_description_topic}')
        except RobotModelError as exc:
            self.error = str(exc)
            return self.error
        return None

    def add_static_transforms(self, msg: Any) -> int:
        with self.lock:
            return self.tree.add_message(msg)

    def _install(self, robot: RobotModel, source: str) -> None:
        if self.p.ee_link:
            robot.link_pose(self.p.ee_link)      # an unknown link: the error names the links
        renderer = KinematicMask(robot, (np.zeros(3), np.eye(3)), root_body=self.p.robot_root_body) \
            if self.needs_camera else None
        with self.lock:
            self.robot, self.renderer, self.model_source, self.error = robot, renderer, source, ''

    # -- state -----------------------------------------------------------------------------------------------
    def why_not_ready(self, frame_id: str = '') -> str | None:
        if self.robot is None:
            return self.error or f'waiting for the robot model on {self.p.robot_description_topic}'
        if self.needs_camera and self._camera_pose(frame_id) is None:
            return self.error
        return None

    def status(self) -> str:
        if self.robot is None:
            return self.why_not_ready() or ''
        cam = ('camera pose from camera_pose' if self.p.camera_pose else
               f'camera pose from {self.p.tf_static_topic}' if self.camera is not None else
               f'camera pose: {self.error or "waiting for " + self.p.tf_static_topic}')
        return f'{self.model_source}, {len(self.robot.driven_joints)} joints; {cam}'

    def _camera_pose(self, frame_id: str):
        if self.camera is not None:
            return self.camera
        frame = self.p.camera_frame or frame_id
        if not frame:
            self.error = 'no camera frame yet (the colour images name it; or set camera_frame / camera_pose)'
            return None
        try:
            with self.lock:
                self.camera = self.tree.pose(frame, self.robot.root_link)
        except RobotModelError as exc:
            self.error = str(exc)
            return None
        return self.camera

    def missing_joints(self, names: list[str]) -> list[str]:
        return self.robot.missing_joints(names) if self.robot is not None else []

    # -- what is computed from them ---------------------------------------------------------------------------
    def pose_and_render(self, names: list[str], positions: list[float], intr: Any, depth: np.ndarray | None,
                        occlusion_m: float, frame_id: str = '') -> np.ndarray | None:
        """The kinematic robot mask at these joints, or None while the model or the camera pose is unknown."""
        if self.renderer is None or self._camera_pose(frame_id) is None:
            return None
        with self.lock:
            self.renderer.set_camera(self.camera)       # a no-op once the pose is the renderer's
            self.robot.set_joints(names, positions)
            return self.renderer.render(intr, depth, occlusion_m)[0]

    def ee_pose(self, names: list[str], positions: list[float]) -> np.ndarray:
        """(7,) pose of `ee_link` in the model's root frame (forward kinematics); MessageFormatError if the
        model is unknown or the joint state leaves model joints unset."""
        if self.robot is None:
            raise MessageFormatError('robot_description', self.why_not_ready() or 'no robot model')
        missing = self.robot.missing_joints(names)
        if missing:
            raise MessageFormatError('name', f'joints {", ".join(missing)} of the robot model are not in the '
                                     'joint state (joint_name_map maps names)')
        with self.lock:
            self.robot.set_joints(names, positions)
            return self.robot.link_pose(self.p.ee_link)

    def plan_from_trajectory(self, msg: Any, dt_s: float, horizon: int, gripper: float,
                             gripper_joint: str) -> tuple[np.ndarray, tuple[list[str], np.ndarray]]:
        """trajectory_msgs/JointTrajectory -> (H, 8) EE plan and the (names, (H, n) positions) it samples: the
        joint positions at time_from_start (j + 1) * dt_s for future frame j (linear between points, the last
        point held after the end), through forward kinematics of ee_link; the gripper from `gripper_joint` where
        the trajectory has it."""
        names = [str(n) for n in msg.joint_names]
        if not names or not msg.points:
            raise MessageFormatError('points', 'empty JointTrajectory (no joint_names or no points)')
        if len(set(names)) != len(names):
            raise MessageFormatError('joint_names', 'a joint is named twice')
        t, q = [], []
        for i, pt in enumerate(msg.points):
            pos = np.asarray(pt.positions, np.float64)
            if pos.shape != (len(names),):
                raise MessageFormatError('positions', f'point {i} has {pos.size} positions for {len(names)} joints')
            if not np.isfinite(pos).all():
                raise MessageFormatError('positions', f'point {i} has non-finite positions')
            t.append(pt.time_from_start.sec + pt.time_from_start.nanosec * 1e-9)
            q.append(pos)
        t = np.asarray(t)
        if np.any(np.diff(t) <= 0) or t[0] < 0:
            raise MessageFormatError('time_from_start', 'time_from_start must start >= 0 and increase')
        q = np.stack(q)
        when = (np.arange(horizon) + 1) * dt_s
        samples = np.stack([np.interp(when, t, q[:, k]) if len(t) > 1 else np.full(horizon, q[0, k])
                            for k in range(len(names))], 1)
        g = (samples[:, names.index(gripper_joint)] if gripper_joint in names else np.full(horizon, gripper))
        plan = np.asarray([np.r_[self.ee_pose(names, row), g[j]] for j, row in enumerate(samples)], np.float32)
        return plan, (names, samples)

    def future_masks(self, joints: tuple[list[str], np.ndarray], intr: Any, frame_id: str = '') -> np.ndarray | None:
        """(H, h, w) masks of the arm at a joint-space plan's positions (no depth to occlude them: the future
        is not observed), or None while the model or the camera pose is unknown."""
        names, rows = joints
        out = [self.pose_and_render(names, list(q), intr, None, 0.0, frame_id) for q in rows]
        return None if any(m is None for m in out) else np.stack(out)
