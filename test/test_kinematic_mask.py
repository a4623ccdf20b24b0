"""The kinematic robot mask (mask_source: kinematic) against the simulator's exact robot mask, and on a URDF.

Sawyer: the MJCF that metaworld ships (robot = the subtree of `base`), posed with the joint positions of a
scripted push episode and seen from the demos' camera (its intrinsics and optical-frame extrinsics, the numbers a
user gives as camera_pose), through the node's mask source (joint states + camera_info + observations), must
match the segmentation-id mask the simulator renders (IoU >= 0.95 at 64x64).
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from msg_adapters import Intrinsics
from rodyn_ros.robot.mask import KinematicMask, KinematicMaskError, parse_joint_map, parse_pose
from rodyn_ros.serving.history import Observation
from rodyn_ros.serving.masks import KinematicMaskSource

os.environ.setdefault('MUJOCO_GL', 'egl')   # before mujoco is imported: the simulator renders offscreen
pytest.importorskip('mujoco')


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.astype(bool), b.astype(bool)
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope='module')
def episode():
    """Six frames of a scripted push episode at 64x64: (stamp, joint names, qpos, rgb, depth, exact mask),
    the camera pose string and the intrinsics."""
    from rodyn_ros.sim import scene
    from rodyn_ros.sim.camera import CameraConfig, rotation_to_quat_xyzw

    try:
        env = scene.make_env('push', 0)
        r = scene.SceneRenderer(env, 64, 64, CameraConfig())
    except scene.SimUnavailable as exc:
        if os.environ.get('CI', '').strip().lower() in ('true', '1', 'yes'):
            pytest.fail(f'CI=true but the simulator cannot start: {exc}')
        pytest.skip(f'simulator cannot start here: {exc}')
    policy = scene.make_policy('push')
    obs, _ = env.reset()
    m = env.model
    names = [m.joint(i).name for i in range(m.njnt) if m.joint(i).name != 'objjoint']
    frames = []
    for step in range(90):
        obs, *_ = env.step(np.clip(policy.get_action(obs), -1, 1))
        if step % 15 == 0:
            f = r.render()
            q = [float(env.data.qpos[m.jnt_qposadr[m.joint(n).id]]) for n in names]
            frames.append((step * 12_500_000, names, q, f.rgb, f.depth, f.robot_mask))
    pos, rot = r.camera_pose()
    pose = ' '.join(f'{v:.9f}' for v in [*pos, *rotation_to_quat_xyzw(rot)])
    intr = r.intrinsics
    r.close()
    env.close()
    model = Path(scene._import()[0].__file__).parent / 'assets' / 'sawyer_xyz' / 'sawyer_push_v3.xml'
    return frames, pose, intr, model


def test_sawyer_kinematic_mask_matches_the_simulator(episode, capsys):
    frames, pose, intr, model = episode
    # the A1-style setup: the JointState says arm_joint1.., the model right_j0..; the map connects them
    jmap = {f'arm_joint{i + 1}': f'right_j{i}' for i in range(7)}
    renderer = KinematicMask(model, parse_pose(pose), jmap, root_body='base')
    source = KinematicMaskSource(renderer, tolerance_s=0.005, occlusion_m=0.03)
    source.add_intrinsics(intr)
    inverse = {v: k for k, v in jmap.items()}
    for stamp, names, q, *_ in frames:
        source.add_joint_state(stamp + 1_000_000, [inverse.get(n, n) for n in names], q)   # 1 ms later
    obs = [Observation(stamp, rgb, depth, np.zeros(7), 0.0, None, (64, 64), 'cam')
           for stamp, _, _, rgb, depth, _ in frames]
    t0 = time.perf_counter()
    masks, valid = source.masks(obs)
    per_frame_ms = (time.perf_counter() - t0) / len(obs) * 1e3
    assert valid.all()
    ious = [_iou(mk, f[5]) for mk, f in zip(masks, frames)]
    # without the observed depth nothing occludes the arm: the table hides part of the pedestal in the sim
    bare = []
    for _stamp, names, q, _, _, exact in frames:
        renderer.set_joints([inverse.get(n, n) for n in names], q)
        bare.append(_iou(renderer.render(intr)[0], exact))
    with capsys.disabled():
        print(f'\nkinematic mask (Sawyer, 64x64): IoU min {min(ious):.4f} mean {np.mean(ious):.4f} with depth '
              f'occlusion, {np.mean(bare):.4f} without; {per_frame_ms:.1f} ms per context frame')
    assert min(ious) >= 0.95, ious
    assert all(m.sum() > 200 for m in masks)


def test_frames_without_joint_state_or_camera_info_are_marked_invalid(episode):
    frames, pose, intr, model = episode
    source = KinematicMaskSource(KinematicMask(model, parse_pose(pose), root_body='base'), tolerance_s=0.005)
    stamp, names, q, rgb, depth, _ = frames[0]
    o = Observation(stamp, rgb, depth, np.zeros(7), 0.0, None, (64, 64), 'cam')
    assert not source.masks([o])[1].any()            # no camera_info, no joints
    source.add_intrinsics(intr)
    source.add_joint_state(stamp + 10 ** 9, names, q)  # 1 s away: beyond the tolerance
    assert not source.masks([o])[1].any()
    source.add_joint_state(stamp, names, q)
    assert source.masks([o])[1].all()


URDF = """<?xml version="1.0"?>
<robot name="two_link">
  <link name="base_link">
    <visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual>
    <inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="arm">
    <visual><origin xyz="0.25 0 0"/><geometry><box size="0.5 0.05 0.05"/></geometry></visual>
    <inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/><child link="arm"/><origin xyz="0 0 0.05"/><axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="3.14" effort="1" velocity="1"/>
  </joint>
</robot>
"""


def test_urdf_arm_follows_its_joint_state(tmp_path):
    path = tmp_path / 'two_link.urdf'
    path.write_text(URDF)
    # camera 1.5 m above the base looking straight down: optical z = -world z, x = world x, y = -world y
    pose = parse_pose('0 0 1.5 1 0 0 0')
    km = KinematicMask(path, pose, parse_joint_map('arm_joint1:joint1'))
    intr = Intrinsics(64, 64, 60.0, 60.0, 31.5, 31.5)
    assert km.set_joints(['arm_joint1', 'gripper'], [0.0, 5.0]) == 1
    east = km.render(intr)[0]
    km.set_joints(['arm_joint1'], [np.pi / 2])
    north = km.render(intr)[0]
    # the arm's tip at 0.45 m projects 0.45 / 1.45 * 60 = 18.6 px from the centre: +u (east), then -v (north)
    assert east[32, 31 + 17] and not east[31 - 17, 32]
    assert north[31 - 17, 32] and not north[32, 31 + 17]
    assert east[31:33, 31:33].all() and north[31:33, 31:33].all()    # the base stays


def test_bad_configuration_is_refused_with_the_reason(tmp_path):
    path = tmp_path / 'two_link.urdf'
    path.write_text(URDF)
    pose = parse_pose('0 0 1.5 1 0 0 0')
    with pytest.raises(KinematicMaskError, match='7 numbers'):
        parse_pose('0 0 1.5')
    with pytest.raises(KinematicMaskError, match='unit'):
        parse_pose('0 0 1.5 0 0 0 0')
    with pytest.raises(KinematicMaskError, match='state_name:model_joint'):
        parse_joint_map('arm_joint1')
    with pytest.raises(KinematicMaskError, match='do not exist'):
        KinematicMask(path, pose, {'a': 'nope'})
    with pytest.raises(KinematicMaskError, match='root_body'):
        KinematicMask(path, pose, root_body='nope')
    with pytest.raises(KinematicMaskError, match='does not exist'):
        KinematicMask(tmp_path / 'missing.urdf', pose)
