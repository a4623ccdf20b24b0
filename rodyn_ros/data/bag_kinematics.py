"""bag2dataset's use of the arm's own description: robot masks rendered from the joint states for bags
without a mask topic, and the EE pose by forward kinematics for bags without a pose topic.

Where each part comes from (each is recorded in the bag's report):
- the model: `robot.model` (a URDF or MJCF file) if set, else the bag's `/robot_description` (the URDF text
  robot_state_publisher latches); package:// meshes are looked up in `robot.package_path`, then the bag's
  own `description/` folder, the bag folder and its parent, then $AMENT_PREFIX_PATH / $ROS_PACKAGE_PATH;
- the camera pose: `robot.camera_pose` if set, else the `/tf_static` chain from the model's root link to the
  colour image's frame (`robot.camera_frame` overrides the header's frame_id);
- the joints: the JointState nearest each frame on `robot.joint_states` (null: the gripper topic), within
  sync.state_tolerance_s.
The masks use the node's renderer (robot.mask.KinematicMask) and its occlusion test against the observed
depth, at the stored resolution with the stored (cropped, resized) intrinsics.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..robot.description import RobotModel, RobotModelError, parse_joint_map
from ..robot.tf_tree import TransformTree, matrix_to_quat


@dataclass
class RobotConfig:
    masks: Literal['auto', 'always', 'never'] = 'auto'
    model: str | None = None
    description_topic: str | None = '/robot_description'
    tf_static_topic: str | None = '/tf_static'
    joint_states: str | None = None
    joint_name_map: str = ''
    root_body: str = ''
    package_path: list[str] = field(default_factory=list)
    mesh_dir: str | None = None
    geometry: Literal['visual', 'collision'] = 'visual'
    camera_frame: str | None = None
    camera_pose: str | None = None
    ee_link: str | None = None
    occlusion_m: float = 0.03

    def __post_init__(self) -> None:
        if self.masks not in ('auto', 'always', 'never'):
            raise ValueError(f"robot.masks must be auto, always or never, got {self.masks!r}")
        if not (isinstance(self.occlusion_m, (int, float)) and 0 <= self.occlusion_m < 10):
            raise ValueError(f'robot.occlusion_m must be in [0, 10) m, got {self.occlusion_m!r}')
        parse_joint_map(self.joint_name_map)     # a malformed map is a config error, before any bag is read


class BagKinematics:
    """The posed model and the camera pose of one bag; `pose_at` (FK) and `mask` per frame."""

    def __init__(self, robot: RobotModel, camera_pose: tuple[np.ndarray, np.ndarray], cfg: RobotConfig,
                 sources: dict[str, str]):
        from ..robot.mask import KinematicMask

        self.robot, self.cfg, self.sources = robot, cfg, sources
        self.camera_pose = camera_pose
        self.renderer = KinematicMask(robot, camera_pose, root_body=cfg.root_body) if cfg.masks != 'never' \
            else None
        if cfg.ee_link:
            robot.link_pose(cfg.ee_link)          # an unknown link fails here, with the list of links

    @property
    def camera_pose_row(self) -> np.ndarray:
        pos, rot = self.camera_pose
        return np.r_[pos, matrix_to_quat(rot)].astype(np.float32)

    def check_joints(self, names: list[str]) -> None:
        missing = self.robot.missing_joints(names)
        if missing:
            raise RobotModelError(f'joints {", ".join(missing)} of the robot model are not in the joint states '
                                  f'(names there: {", ".join(names) or "none"}); map them with '
                                  'robot.joint_name_map "state_name:model_joint"')

    def pose_at(self, joints: tuple[list[str], np.ndarray]) -> np.ndarray:
        self.robot.set_joints(*joints)
        return self.robot.link_pose(self.cfg.ee_link)

    def mask(self, joints: tuple[list[str], np.ndarray], intr: Any, depth: np.ndarray) -> np.ndarray:
        self.robot.set_joints(*joints)
        return self.renderer.render(intr, depth, self.cfg.occlusion_m)[0]


def load_kinematics(cfg: RobotConfig, bag: Path, description: str | None, tf_static: list[Any],
                    camera_frame: str | None) -> BagKinematics:
    """Build the bag's kinematics or raise RobotModelError with the one reason it cannot be built."""
    sources: dict[str, str] = {}
    search = [*cfg.package_path, bag / 'description', bag, bag.parent]
    jmap = parse_joint_map(cfg.joint_name_map)
    if cfg.model:
        robot = RobotModel.from_file(cfg.model, cfg.mesh_dir, search, jmap, cfg.geometry)
        sources['robot_model'] = f'file {cfg.model}'
    elif description:
        robot = RobotModel.from_urdf(description, base_dir=bag, mesh_dir=cfg.mesh_dir, package_path=search,
                                     joint_map=jmap, what=f'the URDF on {cfg.description_topic}',
                                     geometry=cfg.geometry)
        sources['robot_model'] = f'topic {cfg.description_topic}'
    else:
        raise RobotModelError(f'no robot model: the bag has no {cfg.description_topic or "description"} topic '
                              'and robot.model is not set')
    if cfg.camera_pose:
        from ..robot.mask import parse_pose
        pose = parse_pose(cfg.camera_pose)
        sources['camera_pose'] = 'robot.camera_pose'
    else:
        frame = cfg.camera_frame or camera_frame
        if not frame:
            raise RobotModelError('the colour images carry no header.frame_id: set robot.camera_frame or '
                                  'robot.camera_pose')
        tree = TransformTree()
        for msg in tf_static:
            tree.add_message(msg)
        if not tree.count:
            raise RobotModelError(f'no camera pose: the bag has no transforms on {cfg.tf_static_topic} and '
                                  'robot.camera_pose is not set')
        pose = tree.pose(frame, robot.root_link)
        sources['camera_pose'] = f'{cfg.tf_static_topic} {robot.root_link} -> {frame}'
    return BagKinematics(robot, pose, cfg, sources)
