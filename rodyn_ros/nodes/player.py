"""`ros2 run rodyn_ros player SOURCE`: publish a recorded bag (or a clip-store episode) on the real topics at
real or scaled speed, plus an action plan built from the recorded future poses, so the predictor runs
without a robot.

SOURCE is the one positional argument (default: the packaged sample bag, samples/metaworld_push_bag, from the
source tree or share/rodyn_ros); everything else is a ROS parameter (`PlayerParams`, defaults in
config/player.yaml: `--ros-args -p rate:=2.0 -p loop:=true`). Bags are replayed message by message as recorded
(the raw CDR bytes, so every type and field is exactly what the drivers sent); header stamps are shifted to the
current time (`restamp`, default on) so the predictor's staleness checks see a live stream. Every `plan_dt_s`
seconds of bag time the player also publishes `std_msgs/Float32MultiArray` [H, 8] on `plan_topic`: the
recorded EE pose + gripper at t + dt, ..., t + H*dt (the dataset's action space, docs/dataset_format.md).
The former flags (`--rate 2 --loop ...`) are still accepted as shorthands for these parameters.
"""
from __future__ import annotations

import argparse
import importlib
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from msg_adapters import joint_value, pose_to_numpy, stamp_to_ns

from ..conventions import NS
from ..data import sync
from ..data.bag_source import BagError, BagSource
from ..data.clip_store import ClipStoreError
from ..paths import sample_path
from ..serving.params import ParamError, PlayerParams
from .params import declare_typed
from .sigint import orderly_sigint

HEADER_FIRST = {'sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage', 'sensor_msgs/msg/CameraInfo',
                'sensor_msgs/msg/JointState', 'geometry_msgs/msg/PoseStamped', 'geometry_msgs/msg/PoseArray',
                'geometry_msgs/msg/TransformStamped', 'std_msgs/msg/Header'}


def ros_class(msgtype: str):
    """'sensor_msgs/msg/Image' -> sensor_msgs.msg.Image (rclpy)."""
    pkg, _, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


def restamp(raw: bytes, shift_ns: int) -> bytes:
    """Shift the header stamp of a CDR message whose first field is a std_msgs/Header (little-endian CDR)."""
    buf = bytearray(raw)
    if len(buf) < 12 or buf[1] != 0x01:
        return bytes(buf)
    sec, nsec = struct.unpack_from('<iI', buf, 4)
    total = sec * NS + nsec + shift_ns
    struct.pack_into('<iI', buf, 4, *divmod(max(total, 0), NS))
    return bytes(buf)


def plan_message(poses: np.ndarray) -> Float32MultiArray:
    msg = Float32MultiArray()
    h, d = poses.shape
    msg.layout.dim = [MultiArrayDimension(label='step', size=h, stride=h * d),
                      MultiArrayDimension(label='action', size=d, stride=d)]
    msg.data = poses.astype(np.float32).reshape(-1).tolist()
    return msg


class StateTrack:
    """EE pose + gripper over time from a bag (for plans): nearest sample to any stamp."""

    def __init__(self, stamps: np.ndarray, states: np.ndarray):
        order = np.argsort(stamps)
        self.stamps, self.states = stamps[order], states[order]

    def at(self, stamps_ns: np.ndarray) -> np.ndarray:
        idx = sync.nearest(self.stamps, stamps_ns, 10 ** 12)
        return self.states[np.clip(idx, 0, len(self.states) - 1)]


def bag_states(src: BagSource, pose_topic: str, joint_topic: str, gripper_joint: str) -> StateTrack | None:
    """The recorded EE pose + gripper track; a message that does not deserialize (bad CDR) or is malformed is
    skipped (the plan uses the samples around it), never fatal."""
    poses, grips = [], []
    for raw in src.messages([pose_topic, joint_topic]):
        try:
            msg = src.deserialize(raw)
            if raw.topic == pose_topic:
                pos, quat = pose_to_numpy(msg)
                poses.append((stamp_to_ns(msg.header.stamp), np.r_[pos, quat]))
            else:
                grips.append((stamp_to_ns(msg.header.stamp), joint_value(msg, gripper_joint)))
        except Exception:  # noqa: BLE001 - malformed samples are simply not used for plans
            continue
    if not poses:
        return None
    ps = np.array([s for s, _ in poses], np.int64)
    states = np.stack([v for _, v in poses])
    if grips:
        gs = np.array([s for s, _ in grips], np.int64)
        gv = np.array([v for _, v in grips])
        g = gv[np.clip(sync.nearest(gs, ps, 10 ** 12), 0, len(gv) - 1)]
    else:
        g = np.zeros(len(ps))
    return StateTrack(ps, np.concatenate([states, g[:, None]], 1).astype(np.float32))


class Player(Node):
    """Plays `source` once (or in a loop) from a thread while the node spins; `finished` completes at the end."""

    def __init__(self, source: Path, overrides: list[Parameter] | None = None):
        super().__init__('rodyn_player', automatically_declare_parameters_from_overrides=True,
                         parameter_overrides=overrides or [])
        self.p = declare_typed(self, PlayerParams, 'player.yaml')
        self.source = source
        self.qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pubs: dict[str, object] = {}
        self.plan_pub = self.create_publisher(Float32MultiArray, self.p.plan_topic, 10)
        self.published = 0
        self.plays = 0
        self.stopped = threading.Event()
        self.finished = Future()
        self.thread = threading.Thread(target=self._run, name='rodyn-player', daemon=True)

    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        try:
            completed = False
            while not self.stopped.is_set():
                if self.p.episode >= 0 or self.source.suffix == '.zarr':
                    completed = self.play_episode(self.source, max(self.p.episode, 0))
                else:
                    completed = self.play_bag(self.source)
                if not completed or not self.p.loop or not rclpy.ok():
                    break
            # after Ctrl-C the context is (being) shut down: nothing more to flush, and rosout would fail
            if completed and self.context.ok():
                self._flush()
                self.get_logger().info(f'done: {self.published} messages published')
        except Exception as exc:  # noqa: BLE001 - reported by main, which then exits non-zero
            if not self.stopped.is_set():
                self.finished.set_exception(exc)
        finally:
            if not self.finished.done():
                self.finished.set_result(self.published)

    def _flush(self, timeout_s: float = 2.0) -> None:
        """Before exiting: wait (bounded) until every reliable subscriber acknowledged the last messages, so the
        tail of a recording is not lost when the process ends right after publishing it."""
        deadline = time.monotonic() + timeout_s   # in all, however many topics
        for pub in [p for p in self.pubs.values() if p is not None] + [self.plan_pub]:
            left = deadline - time.monotonic()
            if left <= 0 or self.stopped.is_set() or not self.context.ok():
                return
            pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))

    def stop(self) -> None:
        self.stopped.set()
        self.thread.join(timeout=5.0)

    def publisher(self, topic: str, msgtype: str, latched: bool = False):
        """The topic's publisher; None (warned once) when its message type is not installed here (e.g.
        tf2_msgs from the PyPI wheels). A topic recorded from a latched publisher is offered transient local, as
        `ros2 bag play` does, so a node that starts later still gets /robot_description and /tf_static."""
        if topic not in self.pubs:
            try:
                cls = ros_class(msgtype)
            except (ImportError, AttributeError, ValueError):
                self.get_logger().warning(f'{topic}: message type {msgtype} is not installed here: not played')
                self.pubs[topic] = None
                return None
            qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL) if latched else self.qos
            self.pubs[topic] = self.create_publisher(cls, topic, qos)
        return self.pubs[topic]

    def wait(self, target_wall: float) -> bool:
        while rclpy.ok() and not self.stopped.is_set():
            dt = target_wall - time.monotonic()
            if dt <= 0:
                return True
            time.sleep(min(dt, 0.05))
        return False

    def wait_for_subscribers(self, topics: list[str], plans: bool) -> bool:
        """After start_delay_s: wait until each of `topics` (and the plan topic, when `plans`) has
        `wait_for_subscribers` matched subscriptions, so a late-discovered subscriber loses no message. False when
        stopped first. Only before the first play: a loop goes on at once (a pause of start_delay_s at each
        restart left the predictor's newest observation 1+ s old, so stale, at every loop of a short bag)."""
        if not self.plays:
            self.stopped.wait(self.p.start_delay_s)
        need = self.p.wait_for_subscribers
        pubs = [self.pubs[t] for t in topics] + ([self.plan_pub] if plans else [])
        next_log = time.monotonic()
        while need and not self.stopped.is_set() and rclpy.ok():
            missing = [p.topic_name for p in pubs if p.get_subscription_count() < need]
            if not missing:   # this side sees the match first: give the subscribers' side a moment to complete it
                self.stopped.wait(0.5)
                break
            if time.monotonic() >= next_log:
                self.get_logger().info(f'waiting for {need} subscriber(s) on {", ".join(missing)}')
                next_log += 5.0
            self.stopped.wait(0.05)
        if self.stopped.is_set() or not rclpy.ok():
            return False
        if not self.plays:
            self.get_logger().info(f'playing {self.source} at {self.p.rate:g}x' + (' (loop)' if self.p.loop else ''))
        self.plays += 1
        return True

    def play_bag(self, path: Path) -> bool:
        """Play a bag once; False when stopped (Ctrl-C) before its end."""
        a = self.p
        with BagSource(path) as src:
            if not src.topics:
                raise BagError(f'{path}: no readable topics ({src.status.damage or "empty bag"})')
            if src.status.damage:
                self.get_logger().warning(f'{path}: {src.status.damage}')
            track = bag_states(src, a.ee_pose_topic, a.joint_state_topic, a.gripper_joint) if a.plan_horizon else None
            wanted = a.topic_list
            topics = [t for t in src.topics if (not wanted or t in wanted)
                      and self.publisher(t, src.topics[t], t in src.latched) is not None]
            images = [t for t in topics if src.topics[t] in ('sensor_msgs/msg/Image',
                                                              'sensor_msgs/msg/CompressedImage')]
            if not self.wait_for_subscribers(images, track is not None):   # let subscribers discover us
                return False
            first_recv, wall0 = None, time.monotonic()
            shift = 0
            next_plan = None
            for raw in src.messages(topics):
                if first_recv is None:
                    first_recv = raw.recv_ns
                    shift = time.time_ns() - raw.recv_ns if a.restamp else 0
                if not self.wait(wall0 + (raw.recv_ns - first_recv) / NS / a.rate):
                    return False
                data = bytes(raw.raw)
                if a.restamp and raw.msgtype in HEADER_FIRST:
                    data = restamp(data, shift)
                self.pubs[raw.topic].publish(data)
                self.published += 1
                if track is not None and (next_plan is None or raw.recv_ns >= next_plan):
                    stamp = raw.recv_ns
                    future = stamp + (np.arange(1, a.plan_horizon + 1) * a.plan_dt_s * NS).astype(np.int64)
                    self.plan_pub.publish(plan_message(track.at(future)))
                    next_plan = stamp + int(a.plan_dt_s * NS)
        return True

    def play_episode(self, store_path: Path, episode: int) -> bool:
        """Play one clip-store episode; False when stopped (Ctrl-C) before its end."""
        from builtin_interfaces.msg import Time
        from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
        from sensor_msgs.msg import CameraInfo, Image, JointState
        from std_msgs.msg import Header

        from msg_adapters import Intrinsics, intrinsics_to_camera_info, make_header, numpy_to_image

        from ..data.clip_store import ClipStore

        a = self.p
        store = ClipStore(store_path, mode='r')
        if not 0 <= episode < store.n_episodes:
            raise ClipStoreError(f'{store_path} has episodes 0..{store.n_episodes - 1}; episode {episode} does not '
                                 'exist')
        ep = store.episode(episode)
        dt = 1.0 / store.attrs['rate_hz']
        pub = {n: self.publisher(t, ty) for n, t, ty in (
            ('color', a.color_topic, 'sensor_msgs/msg/Image'), ('depth', a.depth_topic, 'sensor_msgs/msg/Image'),
            ('info', a.camera_info_topic, 'sensor_msgs/msg/CameraInfo'),
            ('pose', a.ee_pose_topic, 'geometry_msgs/msg/PoseStamped'),
            ('joints', a.joint_state_topic, 'sensor_msgs/msg/JointState'))}
        if not self.wait_for_subscribers([a.color_topic, a.depth_topic], a.plan_horizon > 0):
            return False
        wall0, base = time.monotonic(), time.time_ns()
        w, h = store.resolution
        for t in range(len(ep['rgb'])):
            if not self.wait(wall0 + t * dt / a.rate):
                return False
            stamp = base + int(t * dt * NS) if a.restamp else int(ep['timestamp'][t])
            hdr = make_header(Header, Time, stamp, 'camera_color_optical_frame')
            depth_mm = np.clip(np.nan_to_num(ep['depth'][t] * 1000.0), 0, 65535).round().astype(np.uint16)
            fx, fy, cx, cy = (float(v) for v in ep['intrinsics'][t])
            pub['color'].publish(numpy_to_image(ep['rgb'][t], 'rgb8', Image, hdr))
            pub['depth'].publish(numpy_to_image(depth_mm, '16UC1', Image, hdr))
            pub['info'].publish(intrinsics_to_camera_info(Intrinsics(w, h, fx, fy, cx, cy), CameraInfo, hdr))
            p = ep['ee_pose'][t].astype(float)
            pose = Pose(position=Point(x=p[0], y=p[1], z=p[2]), orientation=Quaternion(x=p[3], y=p[4], z=p[5], w=p[6]))
            base_hdr = make_header(Header, Time, stamp, 'base_link')
            pub['pose'].publish(PoseStamped(header=base_hdr, pose=pose))
            pub['joints'].publish(JointState(header=base_hdr, name=[a.gripper_joint],
                                             position=[float(ep['gripper'][t])]))
            if a.plan_horizon:
                future = ep['action'][t:t + a.plan_horizon]
                self.plan_pub.publish(plan_message(future))
            self.published += 5
        return True


# The former flags, kept as shorthands: flag -> (parameter, value type); given flags override --ros-args -p.
LEGACY_FLAGS: dict[str, tuple[str, type]] = {
    '--episode': ('episode', int), '--rate': ('rate', float), '--start-delay': ('start_delay_s', float),
    '--plan-topic': ('plan_topic', str), '--plan-horizon': ('plan_horizon', int), '--plan-dt': ('plan_dt_s', float),
    '--color-topic': ('color_topic', str), '--depth-topic': ('depth_topic', str),
    '--camera-info-topic': ('camera_info_topic', str), '--ee-pose-topic': ('ee_pose_topic', str),
    '--joint-state-topic': ('joint_state_topic', str), '--gripper-joint': ('gripper_joint', str)}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='player', description=__doc__.split('\n')[0],
                                epilog='Settings are ROS parameters (config/player.yaml): --ros-args -p name:=value. '
                                       'The flags below are shorthands for them.')
    p.add_argument('source', nargs='?', default=None,
                   help='rosbag2 folder / .mcap file, or a clip store (.zarr); default: the packaged sample bag')
    for flag, (name, kind) in LEGACY_FLAGS.items():
        p.add_argument(flag, dest=name, type=kind, default=argparse.SUPPRESS, help=f'= -p {name}:=...')
    p.add_argument('--loop', dest='loop', action='store_true', default=argparse.SUPPRESS, help='= -p loop:=true')
    p.add_argument('--no-restamp', dest='restamp', action='store_false', default=argparse.SUPPRESS,
                   help='= -p restamp:=false')
    p.add_argument('--topics', dest='topics', nargs='*', default=argparse.SUPPRESS, help='= -p topics:="a b"')
    return p


def parse_cli(argv: list[str]) -> tuple[Path, list[Parameter]]:
    """Non-ROS arguments (without the program name) -> the source and parameter overrides from the flags."""
    ns = vars(build_parser().parse_args(argv))
    given = ns.pop('source')
    source = Path(given) if given else sample_path()
    if 'topics' in ns:
        ns['topics'] = ' '.join(ns['topics'])
    return source, [Parameter(name, value=value) for name, value in ns.items()]


def main(args: list[str] | None = None) -> int:
    """args: the whole command line, program name first (default sys.argv), as for rclpy.init."""
    with orderly_sigint():   # the first Ctrl-C is rclpy's shutdown alone, not a KeyboardInterrupt mid-call
        return play(args)


def play(args: list[str] | None) -> int:
    argv = sys.argv if args is None else args
    try:
        source, overrides = parse_cli(remove_ros_args(argv)[1:])
    except FileNotFoundError as exc:   # no SOURCE and no packaged sample bag
        print(f'player: no source given and {exc}', file=sys.stderr)
        return 2
    if not source.exists():
        print(f'player: {source} does not exist', file=sys.stderr)
        return 2
    rclpy.init(args=argv)
    node = None
    try:
        node = Player(source, overrides)
        node.start()
        rclpy.spin_until_future_complete(node, node.finished)
        node.finished.result()   # re-raises a playback failure
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParamError as exc:
        print(f'player: cannot start: {exc}', file=sys.stderr, flush=True)
        return 2
    except (BagError, ClipStoreError) as exc:   # not a bag / not a store / unreadable: like a missing path
        print(f'player: cannot play {source}: {exc}', file=sys.stderr, flush=True)
        return 2
    except Exception:
        if node is not None and not rclpy.ok():   # a publish failing as Ctrl-C closed the context: shutdown
            return 0
        raise
    finally:
        if node is not None:
            node.stop()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
