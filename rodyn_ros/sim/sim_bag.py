"""Write a simulated episode as a rosbag2 (mcap) with the real robot's topics, types and rates.

RealSense colour (rgb8), aligned depth (16UC1 mm, 0 = no data) and camera_info at the camera rate; the A1's
`/end_effector_pose` (PoseStamped) and `/joint_states_host` (JointState with a `gripper` joint) at the
80 Hz control rate; `/arm_target_trajectory` (PoseArray, the next `plan_horizon` EE poses at the dataset
rate, taken from the recorded future) at every dataset frame. bag2dataset and the predictor node read these.
"""
from __future__ import annotations

import heapq
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from msg_adapters import intrinsics_to_camera_info, make_header, numpy_to_image

from .. import conventions as C
from ..data.synthetic_bag import TOPICS
from .record import BagConfig

PLAN_TOPIC = C.PLAN_TOPIC
LATENCY_NS = 3_000_000   # receive time = capture time + a few ms, as on a real system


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

    def state():
        names = [f'right_j{i}' for i in range(7)] + ['gripper']
        for k, ee, grip, joints in zip(samples['state_steps'], samples['ee'], samples['gripper'], samples['joints']):
            stamp = start + k * step
            hdr = make_header(Header, Time, stamp, 'base_link')
            yield stamp + 500_000, 'ee_pose', PoseStamped(header=hdr, pose=pose_msg(ee))
            yield stamp + 600_000, 'gripper', Joint(header=hdr, name=names, position=np.r_[joints, grip],
                                                    velocity=np.zeros(0), effort=np.zeros(0))

    def plans():
        plan, steps = samples['plan'], samples['plan_steps']
        for i, k in enumerate(steps):
            future = plan[i + 1:i + 1 + cfg.plan_horizon]
            if len(future) == 0:
                continue
            stamp = start + int(k) * step
            hdr = make_header(Header, Time, stamp, 'base_link')
            yield stamp + 700_000, 'plan', PoseArray(header=hdr, poses=[pose_msg(p) for p in future])

    topics = {**TOPICS, 'plan': PLAN_TOPIC}
    types = {'color': Image, 'depth': Image, 'camera_info': Info, 'robot_mask': Image, 'ee_pose': PoseStamped,
             'gripper': Joint, 'plan': PoseArray}
    roles = ['color', 'depth', 'camera_info', 'ee_pose', 'gripper', 'plan']
    roles += ['robot_mask'] if cfg.with_masks else []
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if cfg.compress:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        conns = {r: writer.add_connection(topics[r], types[r].__msgtype__, typestore=ts) for r in roles}
        for stamp, role, msg in heapq.merge(camera(), state(), plans(), key=lambda e: e[0]):
            writer.write(conns[role], stamp, ts.serialize_cdr(msg, types[role].__msgtype__))
    return path
