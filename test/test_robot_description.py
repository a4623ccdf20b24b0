"""robot/: URDF loading as a ROS user meets it (package:// meshes, visuals over collisions, mimic joints,
unsupported mesh formats), static TF chains walked in both directions, and the URDF export of the sim's arm
compiling back to the same kinematics."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from rodyn_ros.robot.description import RobotModel, RobotModelError, resolve_uri
from rodyn_ros.robot.tf_tree import TransformTree, quat_to_matrix
from rodyn_ros.robot.urdf_export import write_stl

os.environ.setdefault('MUJOCO_GL', 'egl')
pytest.importorskip('mujoco')

INERTIA = '<inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>'


def _tetra(path):
    path.parent.mkdir(parents=True, exist_ok=True)
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], np.float32)
    write_stl(path, v, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))


def _urdf(mesh_uri: str, visual_mesh: str | None = None) -> str:
    visual = f'<mesh filename="{visual_mesh}"/>' if visual_mesh else '<box size="0.02 0.02 0.02"/>'
    return f"""<robot name="arm">
  <link name="base_link"><visual><geometry><mesh filename="{mesh_uri}"/></geometry></visual>
    <collision><geometry><box size="1 1 1"/></geometry></collision></link>
  <link name="finger_a"><visual><geometry>{visual}</geometry></visual>
    <collision><geometry><box size="0.04 0.04 0.04"/></geometry></collision>{INERTIA}</link>
  <link name="finger_b"><visual><geometry><box size="0.02 0.02 0.02"/></geometry></visual>{INERTIA}</link>
  <joint name="a" type="prismatic"><parent link="base_link"/><child link="finger_a"/><origin xyz="0 0.1 0"/>
    <axis xyz="0 1 0"/><limit lower="0" upper="0.05" effort="1" velocity="1"/></joint>
  <joint name="b" type="prismatic"><parent link="base_link"/><child link="finger_b"/><origin xyz="0 -0.1 0"/>
    <axis xyz="0 1 0"/><limit lower="-0.05" upper="0" effort="1" velocity="1"/>
    <mimic joint="a" multiplier="-1"/></joint>
</robot>"""


def test_package_uris_resolve_against_the_search_path(tmp_path, monkeypatch):
    _tetra(tmp_path / 'share' / 'arm_description' / 'meshes' / 'base.stl')
    uri = 'package://arm_description/meshes/base.stl'
    with pytest.raises(RobotModelError, match=r"mesh 'package://arm_description/meshes/base.stl' not found "
                                              r"\(looked for .*elsewhere/arm_description/meshes/base.stl"):
        resolve_uri(uri, None, [tmp_path / 'elsewhere'])
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))      # an installed description package
    robot = RobotModel.from_urdf(_urdf(uri))
    assert robot.root_link == 'base_link' and robot.driven_joints == ['a']
    assert resolve_uri(f'file://{tmp_path}/share/arm_description/meshes/base.stl', None, []).is_file()
    with pytest.raises(RobotModelError, match="URI scheme 'http' is not supported"):
        resolve_uri('http://example.com/base.stl', None, [])


def test_visuals_replace_collisions_and_mimic_joints_follow(tmp_path):
    _tetra(tmp_path / 'meshes' / 'base.stl')
    robot = RobotModel.from_urdf(_urdf('meshes/base.stl'), base_dir=tmp_path)
    m = robot.model
    # the base's 1 m collision box is gone: only the visuals remain (MuJoCo's URDF import keeps both)
    assert not any(m.geom_type[g] == 6 and m.geom_size[g][0] > 0.4 for g in range(m.ngeom))
    robot.set_joints(['a'], [0.03])
    np.testing.assert_allclose(robot.link_pose('finger_a')[:3], [0, 0.13, 0], atol=1e-9)
    np.testing.assert_allclose(robot.link_pose('finger_b')[:3], [0, -0.13, 0], atol=1e-9)   # the mimic
    assert robot.missing_joints(['a', 'gripper']) == [] and robot.missing_joints(['x']) == ['a']
    with pytest.raises(RobotModelError, match=r"link 'hand' is not in the URDF \(links: world, base_link"):
        robot.link_pose('hand')


def test_unreadable_mesh_formats_fall_back_to_collision_or_fail_clearly(tmp_path):
    _tetra(tmp_path / 'meshes' / 'base.stl')
    # a COLLADA visual (MuJoCo cannot read it): the link's collision box stands in
    robot = RobotModel.from_urdf(_urdf('meshes/base.stl', visual_mesh='meshes/finger.dae'), base_dir=tmp_path)
    body = robot.body_names().index('finger_a')
    assert [round(float(s), 3) for g in range(robot.model.ngeom) if robot.model.geom_bodyid[g] == body
            for s in robot.model.geom_size[g]] == [0.02, 0.02, 0.02]
    text = _urdf('meshes/base.stl').replace('<collision><geometry><box size="1 1 1"/></geometry></collision>', '')
    with pytest.raises(RobotModelError, match=r"link base_link: mesh 'meshes/base.dae' is not a format MuJoCo reads "
                                              r"\(.stl, .obj, .msh\) and the link has no collision geometry"):
        RobotModel.from_urdf(text.replace('base.stl', 'base.dae'), base_dir=tmp_path)
    entities = ''.join(f'<!ENTITY e{i} "' + f'&e{i - 1};' * 10 + '">' for i in range(1, 10))
    bomb = (f'<?xml version="1.0"?><!DOCTYPE r [<!ENTITY e0 "lol">{entities}]>'
            '<robot name="x"><link name="&e9;"/></robot>')
    for bad, match in ((bomb, 'not valid XML: limit on input amplification'), ('<robot', 'not valid XML'),
                        ('<mujoco/>', r'not a URDF: the root element is <mujoco>'),
                       ('<robot name="x"/>', 'the URDF has no <link>')):
        with pytest.raises(RobotModelError, match=match):
            RobotModel.from_urdf(bad)


def test_static_tf_chains_walk_both_ways():
    tree = TransformTree()
    q90z = [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
    tree.add('/world', 'base', [1, 0, 0], q90z)             # leading '/' ignored (tf2)
    tree.add('world', 'camera_link', [0, 2, 1], [0, 0, 0, 1])
    tree.add('camera_link', 'camera_color_optical_frame', [0, 0, 0], [-0.5, 0.5, -0.5, 0.5])
    pos, rot = tree.pose('camera_color_optical_frame', 'base')
    # world point (0, 2, 1) in base: subtract (1, 0, 0), rotate by -90 deg about z -> (2, 1, 1)
    np.testing.assert_allclose(pos, [2, 1, 1], atol=1e-12)
    np.testing.assert_allclose(rot[:, 2], quat_to_matrix(q90z).T @ [1, 0, 0], atol=1e-12)   # optical z = link x
    with pytest.raises(RobotModelError, match=r"no static transform chain from 'base' to 'wrist'.*connected to "
                                              r"'base': base, camera_color_optical_frame, camera_link, world"):
        tree.pose('wrist', 'base')
    with pytest.raises(RobotModelError, match='is not a rotation'):
        tree.add('a', 'b', [0, 0, 0], [0, 0, 0, 0])
    tree.add('a', 'a', [0, 0, 0], [0, 0, 0, 1])              # a self edge never joins
    tree.add('a', 'b', [np.nan, 0, 0], [0, 0, 0, 1])
    assert tree.count == 3


def test_exported_sim_arm_has_the_same_kinematics(sim, tmp_path):
    from rodyn_ros.robot.urdf_export import export_urdf

    env = sim.make_env('push', 0)
    env.reset()
    exported = export_urdf(env.model, 'base', tmp_path, 'sawyer_description')
    assert (tmp_path / 'sawyer_description' / 'package.xml').is_file()
    robot = RobotModel.from_urdf(exported.urdf, package_path=[tmp_path])
    rng = np.random.default_rng(0)
    m, d = env.model, env.data
    for _ in range(3):
        for name in exported.joint_names:
            j = m.joint(name).id
            lo, hi = m.jnt_range[j]
            d.qpos[m.jnt_qposadr[j]] = rng.uniform(lo, hi)
        sim.sync_kinematics(env)
        robot.set_joints(exported.joint_names, [float(d.joint(n).qpos[0]) for n in exported.joint_names])
        for link in ('hand', 'right_l3', 'leftpad'):
            got = robot.link_pose(link)
            np.testing.assert_allclose(got[:3], d.body(link).xpos, atol=1e-6)
            assert abs(abs(np.dot(got[3:], np.r_[d.body(link).xquat[1:], d.body(link).xquat[:1]])) - 1) < 1e-6
    env.close()


PANDA = Path(__file__).parent / 'fixtures' / 'franka_panda' / 'panda.urdf'


def test_a_vendor_urdf_franka_panda(tmp_path):
    """Franka Emika Panda (franka_ros' description, Apache-2.0, as pybullet_data ships it; only its collision
    meshes are in the repository): its odd `package://meshes/...` URIs resolve beside the file, OBJ meshes
    load, the second finger mimics the first, FK at the zero pose is the published one, and the rendered mask
    follows joint 1."""
    from msg_adapters import Intrinsics
    from rodyn_ros.robot.mask import KinematicMask

    with pytest.raises(RobotModelError, match=r"mesh 'package://meshes/visual/link1.obj' not found"):
        RobotModel.from_file(PANDA)                      # the visual meshes are not shipped here
    robot = RobotModel.from_file(PANDA, geometry='collision')
    assert robot.root_link == 'panda_link0' and len(robot.driven_joints) == 8    # 7 arm joints + 1 finger
    np.testing.assert_allclose(robot.link_pose('panda_link8')[:3], [0.088, 0.0, 0.926], atol=1e-6)
    robot.set_joints(['panda_finger_joint1'], [0.03])
    left, right = robot.link_pose('panda_leftfinger')[:3], robot.link_pose('panda_rightfinger')[:3]
    assert abs(np.linalg.norm(left - right) - 0.06) < 1e-6          # the mimic finger moved too
    # a camera 1.3 m in front of the arm (+x), looking back at it (optical x = -y, y = -z, z = -x)
    rot = np.array([[0, 0, -1], [-1, 0, 0], [0, -1, 0]], np.float64)
    km = KinematicMask(robot, (np.array([1.3, 0.0, 0.5]), rot))
    intr = Intrinsics(64, 64, 60.0, 60.0, 31.5, 31.5)
    front = km.pose_and_render(['panda_joint1', 'panda_joint4'], [0.0, -1.5], intr)
    turned = km.pose_and_render(['panda_joint1', 'panda_joint4'], [1.2, -1.5], intr)
    assert 250 < front.sum() < 64 * 64 / 2 and front.sum() != turned.sum()
    assert front[:, :20].sum() + front[:, 44:].sum() < front[:, 20:44].sum()   # the arm is in the middle
