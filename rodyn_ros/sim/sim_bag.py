"""Write a simulated episode as a rosbag2 (mcap) with the real robot's topics, types and rates.

RealSense colour (rgb8), aligned depth (16UC1 mm, 0 = no data) and camera_info at the camera rate; the A1's
`/end_effector_pose` (PoseStamped) and `/joint_states_host` (JointState: the arm's joints, its two fingers
and a `gripper` joint) at the 80 Hz control rate; `/arm_target_trajectory` (PoseArray, the next
`plan_horizon` EE poses at the dataset rate, taken from the recorded future) at every dataset frame. Like a
real robot's recording it also holds what robot_state_publisher and the camera driver publish:
`/robot_description` (the arm's URDF, once, as a latched topic is recorded), `/tf_static` (the URDF's fixed
joints, the arm's mounting `world -> base`, the camera's `world -> camera_link -> camera_color_optical_frame`)
and `/tf` (every moving link at the joint-state rate). bag2dataset and the predictor node read these.
"""
from __future__ import annotations

import heapq
from pathlib import Path

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from msg_adapters import intrinsics_to_camera_info, make_header, numpy_to_image

from .. import conventions as C
from ..data.point_cloud import quat_xyzw_to_rotation
from ..data.synthetic_bag import TOPICS
from .camera import rotation_to_quat_xyzw
from .record import BagConfig

PLAN_TOPIC = C.PLAN_TOPIC
# camera_link (x forward, y left, z up) -> its optical frame (x right, y down, z forward), as realsense-ros
OPTICAL_IN_LINK = np.array([0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5])
_FOREVER = QosTime(sec=2147483647, nsec=4294967295)
LATCHED_QOS = [Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
                   durability=QosDurability.TRANSIENT_LOCAL, deadline=_FOREVER, lifespan=_FOREVER,
                   liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=_FOREVER,
                   avoid_ros_namespace_conventions=False)]
LATENCY_NS = 3_000_000   # receive time = capture time + a few ms, as on a real system


def camera_link_pose(opt_pos: np.ndarray, opt_rot: np.ndarray) -> np.ndarray:
    """The camera_link pose (x, y, z, qx, qy, qz, qw) whose optical frame has this pose (same origin)."""
    link_rot = np.asarray(opt_rot) @ quat_xyzw_to_rotation(OPTICAL_IN_LINK[3:]).T
    return np.r_[opt_pos, rotation_to_quat_xyzw(link_rot)]


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    mm = np.nan_to_num(depth_m * 1000.0, nan=0.0)
    return np.clip(np.round(mm), 0, 65535).astype(np.uint16)


def write_sim_bag(path: str | Path, samples: dict, cfg: BagConfig) -> Path:
    path = Path(path)
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Image, Info = T['sensor_msgs/msg/Image'], T['sensor_msgs/msg/CameraInfo']
    Roi, Header = T['sensor_msgs/msg/RegionOfInterest'], T['std_msgs/msg/Header']
    Time = T['builtin_interfaces/msg/Time']
    Pose, PoseStamped, PoseArray = (T[f'geometry_msgs/msg/{n}'] for n in ('Pose', 'PoseStamped', 'PoseArray'))
    Point, Quat = T['geometry_msgs/msg/Point'], T['geometry_msgs/msg/Quaternion']
    Joint = T['sensor_msgs/msg/JointState']
    String, TFMessage = T['std_msgs/msg/String'], T['tf2_msgs/msg/TFMessage']
    TransformStamped, Transform = T['geometry_msgs/msg/TransformStamped'], T['geometry_msgs/msg/Transform']
    Vector3 = T['geometry_msgs/msg/Vector3']
    start, step = samples['start_ns'], samples['step_ns']
    roi = Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)

    def pose_msg(p):
        return Pose(position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    orientation=Quat(x=float(p[3]), y=float(p[4]), z=float(p[5]), w=float(p[6])))

    def camera():
        for k, f in zip(samples['frame_steps'], samples['frames']):
            stamp = start + k * step
            hdr = make_header(Header, Time, stamp, 'camera_color_optical_frame')
            yield stamp + LATENCY_NS, 'color', numpy_to_image(f.rgb, 'rgb8', Image, hdr)
            yield stamp + LATENCY_NS + 1, 'depth', numpy_to_image(depth_to_mm(f.depth), '16UC1', Image, hdr)
            info = intrinsics_to_camera_info(samples['intrinsics'], Info, hdr, roi)
            yield stamp + LATENCY_NS + 2, 'camera_info', info
            if cfg.with_masks:
                yield stamp + LATENCY_NS + 3, 'robot_mask', numpy_to_image(f.robot_mask * 255, 'mono8', Image, hdr)

    def transform(stamp, parent, child, p):
        return TransformStamped(header=make_header(Header, Time, stamp, parent), child_frame_id=child,
                                transform=Transform(translation=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                                    rotation=Quat(x=float(p[3]), y=float(p[4]), z=float(p[5]),
                                                                  w=float(p[6]))))

    def description():
        """What a recording started after robot_state_publisher and the camera driver gets first."""
        if 'urdf' not in samples:
            return
        stamp = start - 1_000_000
        yield stamp, 'robot_description', String(data=samples['urdf'])
        links = samples['links']
        fixed = [transform(stamp, parent, child, pose) for parent, child, pose in samples['fixed_tf']]
        fixed.append(transform(stamp, C.WORLD_FRAME, links[0].name, samples['root_pose']))
        cam_link = camera_link_pose(*samples['camera'])
        fixed.append(transform(stamp, C.WORLD_FRAME, C.CAMERA_LINK_FRAME, cam_link))
        fixed.append(transform(stamp, C.CAMERA_LINK_FRAME, C.CAMERA_OPTICAL_FRAME, OPTICAL_IN_LINK))
        yield stamp + 1, 'tf_static', TFMessage(transforms=fixed)

    def state():
        names = list(samples.get('joint_names', [f'right_j{i}' for i in range(7)])) + ['gripper']
        moving = [lk for lk in samples.get('links', []) if lk.joint >= 0]
        for i, (k, ee, grip, joints) in enumerate(zip(samples['state_steps'], samples['ee'], samples['gripper'],
                                                      samples['joints'])):
            stamp = start + k * step
            hdr = make_header(Header, Time, stamp, 'base_link')
            yield stamp + 500_000, 'ee_pose', PoseStamped(header=hdr, pose=pose_msg(ee))
            yield stamp + 600_000, 'gripper', Joint(header=hdr, name=names, position=np.r_[joints, grip],
                                                    velocity=np.zeros(0), effort=np.zeros(0))
            if moving:
                yield stamp + 650_000, 'tf', TFMessage(transforms=[
                    transform(stamp, lk.parent, lk.name, p) for lk, p in zip(moving, samples['link_tf'][i])])

    def plans():
        plan, steps = samples['plan'], samples['plan_steps']
        for i, k in enumerate(steps):
            future = plan[i + 1:i + 1 + cfg.plan_horizon]
            if len(future) == 0:
                continue
            stamp = start + int(k) * step
            hdr = make_header(Header, Time, stamp, 'base_link')
            yield stamp + 700_000, 'plan', PoseArray(header=hdr, poses=[pose_msg(p) for p in future])

    topics = {**TOPICS, 'plan': PLAN_TOPIC, 'robot_description': C.ROBOT_DESCRIPTION_TOPIC,
              'tf_static': C.TF_STATIC_TOPIC, 'tf': C.TF_TOPIC}
    types = {'color': Image, 'depth': Image, 'camera_info': Info, 'robot_mask': Image, 'ee_pose': PoseStamped,
             'gripper': Joint, 'plan': PoseArray, 'robot_description': String, 'tf_static': TFMessage,
             'tf': TFMessage}
    roles = ['color', 'depth', 'camera_info', 'ee_pose', 'gripper', 'plan']
    roles += ['robot_mask'] if cfg.with_masks else []
    roles += ['robot_description', 'tf_static', 'tf'] if 'urdf' in samples else []
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if cfg.compress:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        latched = ('robot_description', 'tf_static')   # transient local, as their publishers offer them
        conns = {r: writer.add_connection(topics[r], types[r].__msgtype__, typestore=ts,
                                          offered_qos_profiles=LATCHED_QOS if r in latched else ())
                 for r in roles}
        for stamp, role, msg in heapq.merge(description(), camera(), state(), plans(), key=lambda e: e[0]):
            writer.write(conns[role], stamp, ts.serialize_cdr(msg, types[role].__msgtype__))
    return path
