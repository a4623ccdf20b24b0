"""The predictor with the arm's own description, the ROS way, over real DDS: no robot_model parameter (the
URDF arrives on the latched /robot_description, published before the node starts), no EE pose topic (forward
kinematics of ee_link from the joint states), joint-space plans (trajectory_msgs/JointTrajectory), and the
context's robot masks rendered from the model. Bad trajectories are refused and counted."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
from test_nodes import Collector, next_domain, predictor_args, spawn, stop
from tiny_models import write_tiny_checkpoints

pytest.importorskip('mujoco')

URDF = """<?xml version="1.0"?>
<robot name="two_link">
  <link name="base_link"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
  <link name="arm">
    <visual><origin xyz="0.25 0 0"/><geometry><box size="0.5 0.05 0.05"/></geometry></visual>
    <inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="tip"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/><child link="arm"/><origin xyz="0 0 0.05"/><axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="3.14" effort="1" velocity="1"/>
  </joint>
  <joint name="tip_joint" type="fixed"><parent link="arm"/><child link="tip"/><origin xyz="0.5 0 0"/></joint>
</robot>
"""


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
    return write_tiny_checkpoints(tmp_path_factory.mktemp('models'))


def test_robot_description_topic_fk_poses_and_joint_trajectory_plans(tiny):
    from builtin_interfaces.msg import Duration, Time
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, JointState
    from std_msgs.msg import Header, String
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from msg_adapters import Intrinsics, intrinsics_to_camera_info, make_header, numpy_to_image

    domain = next_domain()
    col = Collector(domain)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    desc = col.node.create_publisher(String, '/robot_description', latched)
    desc.publish(String(data=URDF))          # before the node exists: it must get it as a late joiner
    pred = spawn(predictor_args(*tiny, '-p', 'mask_source:=kinematic', '-p', 'ee_pose_source:=kinematic',
                                '-p', 'ee_link:=tip', '-p', 'plan_type:=joint_trajectory', '-p', 'trigger:=plan',
                                '-p', 'plan_topic:=/arm/joint_plan', '-p', 'camera_pose:=0 0 1.5 1 0 0 0',
                                '-p', 'joint_name_map:=arm_joint1:joint1', '-p', 'future_masks:=rendered'), domain)
    color = col.publisher(Image, '/camera/camera/color/image_raw')
    depth = col.publisher(Image, '/camera/camera/aligned_depth_to_color/image_raw')
    info = col.publisher(CameraInfo, '/camera/camera/color/camera_info')
    joints = col.publisher(JointState, '/joint_states_host')
    plans = col.node.create_publisher(JointTrajectory, '/arm/joint_plan', 10)
    intr = Intrinsics(64, 64, 60.0, 60.0, 31.5, 31.5)

    def frame(t_ns: int, angle: float) -> None:
        h = make_header(Header, Time, t_ns, 'camera_color_optical_frame')
        color.publish(numpy_to_image(np.full((64, 64, 3), 120, np.uint8), 'rgb8', Image, h))
        depth.publish(numpy_to_image(np.full((64, 64), 1500, np.uint16), '16UC1', Image, h))
        info.publish(intrinsics_to_camera_info(intr, CameraInfo, h))
        joints.publish(JointState(header=make_header(Header, Time, t_ns, ''), name=['arm_joint1', 'gripper'],
                                  position=[angle, 0.5]))

    def trajectory(names, rows) -> JointTrajectory:
        return JointTrajectory(joint_names=names, points=[
            JointTrajectoryPoint(positions=list(r), time_from_start=Duration(sec=0, nanosec=int(0.1 * (i + 1) * 1e9)))
            for i, r in enumerate(rows)])

    try:
        assert col.wait(col.serving, 120), stop(pred)[1][-3000:]
        assert col.wait(lambda: all(p.get_subscription_count() > 0 for p in (color, depth, joints, plans)), 20)
        assert col.wait(lambda: col.diagnostics().get('robot model', '').startswith(
            'topic /robot_description, 1 joints; camera pose from camera_pose'), 20), col.diagnostics()

        def served() -> list[dict]:
            return [json.loads(m.data) for m in col.msgs['/rodyn/rollout_info']]

        end = time.time() + 60
        while time.time() < end and not served():
            for _ in range(4):
                frame(time.time_ns(), 0.3)
                time.sleep(0.05)
            plans.publish(trajectory(['arm_joint1', 'gripper'], [[0.3 + 0.1 * i, 0.5] for i in range(8)]))
        infos = served()
        assert infos, stop(pred)[1][-3000:]
        # every context frame had a mask: the kinematic source rendered it from the URDF the topic carried
        assert infos[0]['context_masks_valid'] >= 1
        assert infos[0]['future_masks'] == 'rendered'      # the plan's joint positions posed the arm's model
        masks = col.msgs['/rodyn/future_mask']
        assert masks and masks[0].encoding == 'mono8'
        # bad trajectories: refused and counted, never a crash
        plans.publish(trajectory(['elbow'], [[0.1]]))                      # a joint the model does not have
        plans.publish(trajectory(['arm_joint1'], [[float('nan')]]))
        plans.publish(JointTrajectory(joint_names=['arm_joint1'], points=[]))
        assert col.wait(lambda: int(col.diagnostics().get('bad input: plan: bad message', 0)) >= 3, 20), \
            col.diagnostics()
        assert pred.poll() is None
    finally:
        code, out = stop(pred)
        col.close()
    assert code == 0, out[-3000:]
    assert 'Traceback' not in out
    assert 'joints joint1 of the robot model are not in the joint state' in out


def test_kinematic_startup_checks_fail_clearly(tiny, tmp_path):
    from test_nodes import stop_after

    domain = next_domain()
    code, out = stop_after(spawn(predictor_args(*tiny, '-p', 'ee_pose_source:=kinematic'), domain))
    assert code == 2 and 'ee_pose_source kinematic needs ee_link' in out and 'Traceback' not in out, out
    bad = tmp_path / 'bad.urdf'
    bad.write_text(URDF.replace('<child link="arm"/>', '<child link="nowhere"/>'))
    code, out = stop_after(spawn(predictor_args(*tiny, '-p', 'mask_source:=kinematic', '-p', f'robot_model:={bad}',
                                                '-p', 'camera_pose:=0 0 1.5 1 0 0 0'), domain))
    assert code == 2 and f'cannot compile {bad}' in out and 'Traceback' not in out, out
    try:
        import tf2_msgs  # noqa: F401
    except ImportError:      # the PyPI wheels: /tf_static cannot be read, so the pose must be a parameter
        code, out = stop_after(spawn(predictor_args(*tiny, '-p', 'mask_source:=kinematic'), domain))
        assert code == 2 and 'camera_pose is empty and tf2_msgs is not installed here' in out, out


def test_joint_trajectory_is_sampled_at_the_frame_times(tmp_path):
    """Future frame j takes the positions at time_from_start (j + 1) * dt (linear between points, the last point
    held), through forward kinematics of ee_link; the gripper from the trajectory where it names it."""
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from msg_adapters import Intrinsics, MessageFormatError
    from rodyn_ros.serving.params import PredictorParams
    from rodyn_ros.serving.robot_kinematics import RobotKinematics

    urdf = tmp_path / 'arm.urdf'
    urdf.write_text(URDF)
    kin = RobotKinematics(PredictorParams(robot_model=str(urdf), ee_link='tip', camera_pose='0 0 1.5 1 0 0 0'))

    def traj(names, times, rows):
        return JointTrajectory(joint_names=names, points=[
            JointTrajectoryPoint(positions=list(r), time_from_start=Duration(sec=int(t), nanosec=int(t % 1 * 1e9)))
            for t, r in zip(times, rows)])

    # joint1 from 0 to pi/2 over 0.2 s; frames every 0.05 s: 1/4, 1/2, 3/4, 1 of the way, then held
    plan, (names, q) = kin.plan_from_trajectory(traj(['joint1', 'gripper'], [0.0, 0.2], [[0, 0.1], [np.pi / 2, 0.9]]),
                                                0.05, 6, 0.5, 'gripper')
    np.testing.assert_allclose(q[:, 0], np.pi / 2 * np.array([0.25, 0.5, 0.75, 1, 1, 1]), atol=1e-9)
    angles = np.arctan2(plan[:, 1], plan[:, 0])           # the 0.5 m link's tip turns about z
    np.testing.assert_allclose(angles, q[:, 0], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(plan[:, :2], axis=1), 0.5, atol=1e-5)
    np.testing.assert_allclose(plan[:, 7], [0.3, 0.5, 0.7, 0.9, 0.9, 0.9], atol=1e-6)
    held, joints = kin.plan_from_trajectory(traj(['joint1'], [0.1], [[0.0]]), 0.05, 2, 0.25, 'gripper')
    np.testing.assert_allclose(held[:, 7], 0.25)        # no gripper joint: the current value
    masks = kin.future_masks(joints, Intrinsics(64, 64, 60.0, 60.0, 31.5, 31.5))
    assert masks.shape == (2, 64, 64) and masks.any()
    for bad, match in ((traj(['joint1'], [0.2, 0.1], [[0], [1]]), 'time_from_start must start >= 0 and increase'),
                       (traj(['joint1', 'joint1'], [0.1], [[0, 0]]), 'named twice'),
                       (traj(['joint1'], [0.1], [[0, 1]]), 'point 0 has 2 positions for 1 joints'),
                       (traj(['elbow'], [0.1], [[0]]), 'joints joint1 of the robot model are not in the joint state')):
        with pytest.raises(MessageFormatError, match=match):
            kin.plan_from_trajectory(bad, 0.05, 4, 0.5, 'gripper')


def test_the_camera_pose_from_static_transforms(tmp_path, typestore):
    """camera_pose '' : the node's kinematics find the optical frame through /tf_static messages (here rosbags'
    TFMessage objects, the same fields as tf2_msgs'), from the colour images' frame_id; until the chain
    connects, masks are absent and the reason is shown."""
    from msg_adapters import Intrinsics
    from rodyn_ros.serving.params import PredictorParams
    from rodyn_ros.serving.robot_kinematics import RobotKinematics

    T = typestore.types
    urdf = tmp_path / 'arm.urdf'
    urdf.write_text(URDF)
    kin = RobotKinematics(PredictorParams(robot_model=str(urdf), mask_source='kinematic'))

    def tf(parent, child, xyz, q):
        return T['geometry_msgs/msg/TransformStamped'](
            header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=0, nanosec=0), frame_id=parent),
            child_frame_id=child, transform=T['geometry_msgs/msg/Transform'](
                translation=T['geometry_msgs/msg/Vector3'](x=xyz[0], y=xyz[1], z=xyz[2]),
                rotation=T['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3])))

    intr = Intrinsics(64, 64, 60.0, 60.0, 31.5, 31.5)
    assert kin.pose_and_render(['joint1'], [0.0], intr, None, 0.0, 'camera_color_optical_frame') is None
    assert "no static transform chain from 'base_link' to 'camera_color_optical_frame'" in kin.why_not_ready(
        'camera_color_optical_frame')
    # base_link -> camera_link 1.5 m up, pitched to look down; camera_link -> optical as realsense-ros
    kin.add_static_transforms(T['tf2_msgs/msg/TFMessage'](transforms=[
        tf('base_link', 'camera_link', (0, 0, 1.5), (0, np.sin(np.pi / 4), 0, np.cos(np.pi / 4)))]))
    kin.add_static_transforms(T['tf2_msgs/msg/TFMessage'](transforms=[
        tf('camera_link', 'camera_color_optical_frame', (0, 0, 0), (-0.5, 0.5, -0.5, 0.5))]))
    mask = kin.pose_and_render(['joint1'], [0.0], intr, None, 0.0, 'camera_color_optical_frame')
    assert mask is not None and kin.why_not_ready('camera_color_optical_frame') is None
    pos, rot = kin.camera
    np.testing.assert_allclose(pos, [0, 0, 1.5], atol=1e-9)
    # camera_link pitched 90 deg looks down; the optical frame: x = -link y, y = -link z, z = link x
    np.testing.assert_allclose(rot, np.array([[0, -1, 0], [-1, 0, 0], [0, 0, -1]], float).T, atol=1e-9)
    explicit = RobotKinematics(PredictorParams(robot_model=str(urdf), mask_source='kinematic',
                                               camera_pose='0 0 1.5 0.7071067811865476 -0.7071067811865476 0 0'))
    want = explicit.pose_and_render(['joint1'], [0.0], intr, None, 0.0, '')
    np.testing.assert_allclose(explicit.camera[1], rot, atol=1e-9)
    assert np.array_equal(mask, want) and mask[31:33, 31:33].all()    # the base under the camera
    assert 'camera pose from /tf_static' in kin.status()
