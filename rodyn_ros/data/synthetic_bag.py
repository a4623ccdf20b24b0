"""A procedural D435i + A1-style recording written as a real rosbag2, for tests, benchmarks and the demo.

The scene is simple on purpose (a textured table seen from above, a two-link "arm" whose tip follows the
recorded end-effector pose), but every message is what the real drivers publish: rgb8 colour, 16UC1
millimetre aligned depth with holes, plumb_bob camera_info, PoseStamped EE pose, JointState with a
`gripper` joint. Faults (jitter, drops, malformed frames, duplicated stamps, clock jumps) are opt-in, so
tests can check how the converter reports each of them. This is not a simulator: `rodyn sim` is.
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from msg_adapters import Intrinsics, intrinsics_to_camera_info, make_header, numpy_to_compressed, numpy_to_image

from .. import conventions as C
from ..conventions import NS

TOPICS = {
    'color': C.COLOR_TOPIC,
    'depth': C.DEPTH_TOPIC,
    'camera_info': C.CAMERA_INFO_TOPIC,
    'ee_pose': C.EE_POSE_TOPIC,
    'gripper': C.JOINT_STATE_TOPIC,
    'robot_mask': '/rodyn/robot_mask',
}


@dataclass
class SyntheticSpec:
    duration_s: float = 4.0
    fps: float = 30.0
    pose_hz: float = 100.0
    width: int = 640
    height: int = 480
    start_ns: int = 1_700_000_000 * NS
    storage: str = 'mcap'                 # mcap | sqlite3
    with_mask: bool = False               # publish a mono8 robot mask topic
    compressed_color: bool = False        # publish CompressedImage (jpeg) on <color>/compressed instead
    stamp_jitter_ms: float = 0.0          # uniform jitter on header stamps
    drop_color: list[int] = field(default_factory=list)       # colour frame indices not written
    malformed_color: list[int] = field(default_factory=list)  # colour frames written with truncated data
    duplicate_color: list[int] = field(default_factory=list)  # colour frames written twice (same stamp)
    yuv_color: list[int] = field(default_factory=list)        # colour frames labelled with unsupported 'yuv422'
    color_encoding: str = 'rgb8'          # rgb8 | bgr8
    clock_jump_at_s: float | None = None  # header clocks jump back by `clock_jump_back_s` from here on
    clock_jump_back_s: float = 30.0
    gap_at_s: float | None = None         # no messages at all for `gap_s` from here (a pause in recording)
    gap_s: float = 2.0
    invalid_depth: bool = False           # every depth frame is all zeros (no data)
    seed: int = 0


def intrinsics_for(spec: SyntheticSpec) -> Intrinsics:
    f = 0.95 * spec.width * 0.5 / np.tan(np.deg2rad(69.0) / 2) * 2 / 2  # ~D435i colour HFOV of 69 degrees
    return Intrinsics(spec.width, spec.height, f, f, spec.width / 2 - 0.5 + 1.25, spec.height / 2 - 0.5 - 0.75,
                      'plumb_bob', (0.0, 0.0, 0.0, 0.0, 0.0))


def ee_state(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EE position (N,3) in metres (camera looks down the base z axis), quaternion xyzw (N,4), gripper (N,)."""
    pos = np.stack([0.12 * np.cos(0.8 * t), 0.08 * np.sin(1.1 * t), 0.55 + 0.05 * np.sin(0.5 * t)], axis=1)
    yaw = 0.6 * np.sin(0.7 * t)
    quat = np.stack([np.zeros_like(t), np.zeros_like(t), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
    gripper = 0.5 + 0.5 * np.sin(1.3 * t)
    return pos, quat, gripper


class Scene:
    """Renders colour, depth (mm) and robot mask for an EE position with a fixed camera (OpenCV drawing)."""

    def __init__(self, intr: Intrinsics, seed: int):
        rng = np.random.default_rng(seed)
        h, w = intr.height, intr.width
        self.intr = intr
        tex = rng.integers(60, 200, size=(h // 16 + 1, w // 16 + 1, 3), dtype=np.uint8)
        self.bg = cv2.resize(tex, (w, h), interpolation=cv2.INTER_LINEAR)
        yy, xx = np.mgrid[0:h, 0:w]
        self.bg_depth = (800 + 0.05 * yy).astype(np.uint16)      # a table plane ~0.8 m away, slightly tilted
        holes = rng.random((h // 8 + 1, w // 8 + 1)) < 0.02      # sparse invalid blocks, like IR shadows
        self.holes = cv2.resize(holes.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
        self.base_px = (int(0.5 * w), h - 1)

    def project(self, p: np.ndarray) -> tuple[int, int]:
        return (int(round(self.intr.fx * p[0] / p[2] + self.intr.cx)),
                int(round(self.intr.fy * p[1] / p[2] + self.intr.cy)))

    def render(self, pos: np.ndarray, gripper: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rgb = self.bg.copy()
        depth = self.bg_depth.copy()
        mask = np.zeros(rgb.shape[:2], np.uint8)
        tip = self.project(pos)
        elbow = ((self.base_px[0] + tip[0]) // 2 + 40, (self.base_px[1] + tip[1]) // 2)
        thick = max(2, self.intr.width // 24)
        for a, b in ((self.base_px, elbow), (elbow, tip)):
            cv2.line(mask, a, b, 255, thick)
        cv2.circle(mask, tip, max(2, int(thick * (0.6 + 0.6 * gripper))), 255, -1)
        arm = mask > 0
        rgb[arm] = (230, 120, 40)
        depth[arm] = np.uint16(round(pos[2] * 1000))
        depth[self.holes & ~arm] = 0
        return rgb, depth, mask


def write_synthetic_bag(path: str | Path, spec: SyntheticSpec | None = None) -> Path:
    """Write the recording to `path` (a rosbag2 folder); returns the path."""
    spec = spec or SyntheticSpec()
    path = Path(path)
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Image, CImage = T['sensor_msgs/msg/Image'], T['sensor_msgs/msg/CompressedImage']
    Info = T['sensor_msgs/msg/CameraInfo']
    Pose, PoseStamped, Point, Quat = (T['geometry_msgs/msg/Pose'], T['geometry_msgs/msg/PoseStamped'],
                                      T['geometry_msgs/msg/Point'], T['geometry_msgs/msg/Quaternion'])
    Joint, Header, Time, Roi = (T['sensor_msgs/msg/JointState'], T['std_msgs/msg/Header'],
                                T['builtin_interfaces/msg/Time'], T['sensor_msgs/msg/RegionOfInterest'])
    rng = np.random.default_rng(spec.seed)
    intr = intrinsics_for(spec)
    scene = Scene(intr, spec.seed)
    storage = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}[spec.storage]

    def header_ns(t_s: float) -> int:
        ns = spec.start_ns + int(round(t_s * NS))
        if spec.clock_jump_at_s is not None and t_s >= spec.clock_jump_at_s:
            ns -= int(spec.clock_jump_back_s * NS)
        return ns

    def recv_ns(t_s: float) -> int:   # the bag's log time: monotonic, a few ms after capture
        return spec.start_ns + int(round((t_s + 0.004) * NS))

    def in_gap(t_s: float) -> bool:
        return spec.gap_at_s is not None and spec.gap_at_s <= t_s < spec.gap_at_s + spec.gap_s

    roi = Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)

    def frame_events():   # generated lazily, in receive order: memory stays at one frame
        for i in range(int(round(spec.duration_s * spec.fps))):
            t = i / spec.fps
            if in_gap(t):
                continue
            jitter = rng.uniform(-1, 1) * spec.stamp_jitter_ms * 1e-3
            pos, _, grip = ee_state(np.array([t + jitter]))
            rgb, depth, mask = scene.render(pos[0], float(grip[0]))
            if spec.invalid_depth:
                depth[:] = 0
            hdr = make_header(Header, Time, header_ns(t + jitter), 'camera_color_optical_frame')
            if i not in spec.drop_color:
                if spec.compressed_color:
                    msg = numpy_to_compressed(rgb, 'jpeg', CImage, hdr)
                else:
                    bgr = spec.color_encoding == 'bgr8'
                    msg = numpy_to_image(rgb[:, :, ::-1].copy() if bgr else rgb, spec.color_encoding, Image, hdr)
                    if i in spec.malformed_color:
                        msg.data = msg.data[: msg.data.size // 2]
                    if i in spec.yuv_color:
                        msg.encoding = 'yuv422'
                yield recv_ns(t), 'color', msg
                if i in spec.duplicate_color:
                    yield recv_ns(t) + 1000, 'color', msg
            yield recv_ns(t) + 1, 'depth', numpy_to_image(depth, '16UC1', Image, hdr)
            if spec.with_mask:
                yield recv_ns(t) + 2, 'robot_mask', numpy_to_image(mask, 'mono8', Image, hdr)
            if i % max(1, int(spec.fps)) == 0:
                yield recv_ns(t) + 3, 'camera_info', intrinsics_to_camera_info(intr, Info, hdr, roi)

    def state_events():
        tp = np.arange(int(round(spec.duration_s * spec.pose_hz))) / spec.pose_hz
        pos, quat, grip = ee_state(tp)
        names = [f'arm_joint{k}' for k in range(1, 7)] + ['gripper']
        for j, t in enumerate(tp.tolist()):
            if in_gap(t):
                continue
            hdr = make_header(Header, Time, header_ns(t), 'base_link')
            pose = Pose(position=Point(x=pos[j, 0], y=pos[j, 1], z=pos[j, 2]),
                        orientation=Quat(x=quat[j, 0], y=quat[j, 1], z=quat[j, 2], w=quat[j, 3]))
            yield recv_ns(t) + 5, 'ee_pose', PoseStamped(header=hdr, pose=pose)
            js = Joint(header=hdr, name=names, position=np.r_[np.zeros(6), grip[j]].astype(np.float64),
                       velocity=np.zeros(0), effort=np.zeros(0))
            yield recv_ns(t) + 6, 'gripper', js

    topic_of = dict(TOPICS)
    if spec.compressed_color:
        topic_of['color'] = TOPICS['color'] + '/compressed'
    types = {'color': CImage if spec.compressed_color else Image, 'depth': Image, 'robot_mask': Image,
             'camera_info': Info, 'ee_pose': PoseStamped, 'gripper': Joint}
    roles = ['color', 'depth', 'camera_info', 'ee_pose', 'gripper'] + (['robot_mask'] if spec.with_mask else [])
    with Writer(path, version=9, storage_plugin=storage) as writer:
        conns = {role: writer.add_connection(topic_of[role], types[role].__msgtype__, typestore=ts) for role in roles}
        for stamp, role, msg in heapq.merge(frame_events(), state_events(), key=lambda e: e[0]):
            writer.write(conns[role], stamp, ts.serialize_cdr(msg, types[role].__msgtype__))
    return path
