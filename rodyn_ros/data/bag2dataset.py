"""`rodyn bag2dataset`: recorded demos (rosbag2 mcap/sqlite3, bare .mcap) -> clip store episodes.

Per bag, two passes over the file keep memory bounded by the *output* size:
  1. index: every message's stamps; small messages (pose, gripper, camera_info) decoded, image layouts
     checked without touching pixels;
  2. decode: only the colour/depth/mask frames the resampling kept, cropped and resized on the fly.
In between, pure functions (`sync.py`) order each stream, split on clock jumps, resample colour to the
target rate and match depth / pose / gripper / mask by nearest stamp. Every grid slot that does not
become a frame is counted under the reason it was dropped. Bags convert in parallel processes; the
store is written only by the parent, one committed episode at a time, under the store's write lock, so
several conversions may append to one store (see clip_store.py). Values are range-checked at this
boundary (`LimitsConfig`, docs/hostile_inputs.md); any per-bag failure becomes that bag's report.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import logging
import math
import os
import signal
import sys
import threading
import uuid
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from msg_adapters import (
    MessageFormatError,
    camera_info_to_intrinsics,
    check_image,
    joint_value,
    pose_to_numpy,
    stamp_to_ns,
    to_depth_m,
)

from .. import conventions as C
from ..config import ConfigError, load_config
from ..paths import config_path
from . import sync
from .actions import ACTION_DEFINITION, ACTION_NAMES, continuous_quaternions, make_actions
from .bag_kinematics import BagKinematics, RobotConfig, RobotModelError, load_kinematics
from .bag_source import BagError, BagSource, MissingTopicError, RawMessage
from .clip_store import DEFAULT_LOCK_TIMEOUT_S, ClipStore, ClipStoreError, EpisodeData
from .decode import _raw, decode_image
from .resize import resize_depth, sample_depth

log = logging.getLogger(__name__)
IMAGE_ROLES = ('color', 'depth', 'robot_mask', 'object_mask')
REQUIRED_ROLES = ('color', 'depth', 'camera_info', 'ee_pose', 'gripper')
# Message types each role accepts (a wrong type on a topic is a clear per-bag error, not silent drops).
_IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')
ROLE_TYPES = {
    'color': _IMAGE_TYPES, 'depth': _IMAGE_TYPES, 'robot_mask': _IMAGE_TYPES, 'object_mask': _IMAGE_TYPES,
    'camera_info': ('sensor_msgs/msg/CameraInfo',),
    'ee_pose': ('geometry_msgs/msg/PoseStamped', 'geometry_msgs/msg/Pose', 'geometry_msgs/msg/TransformStamped',
                'geometry_msgs/msg/Transform'),
    'gripper': ('sensor_msgs/msg/JointState',),
    'joint_states': ('sensor_msgs/msg/JointState',),
    'robot_description': ('std_msgs/msg/String',),
    'tf_static': ('tf2_msgs/msg/TFMessage',),
}
ROBOT_ROLES = ('joint_states', 'robot_description', 'tf_static')   # read only for the kinematics


# -- configuration ---------------------------------------------------------------------------------------
MAX_RATE_HZ = 1000.0        # above any camera's frame rate: the model's frame grid, not the sensor's
MAX_RESOLUTION = 4096       # pixels per side of the stored frames


@dataclass
class TopicMap:
    color: str = C.COLOR_TOPIC
    depth: str = C.DEPTH_TOPIC
    camera_info: str = C.CAMERA_INFO_TOPIC
    ee_pose: str = C.EE_POSE_TOPIC
    gripper: str = C.JOINT_STATE_TOPIC
    robot_mask: str | None = '/rodyn/robot_mask'
    object_mask: str | None = None


@dataclass
class SyncConfig:
    stamp_source: Literal['header', 'receive'] = 'header'
    receive_time_fallback: bool = True
    depth_tolerance_s: float = 0.02
    state_tolerance_s: float = 0.03
    mask_tolerance_s: float = 0.02
    clock_jump_s: float = 1.0


@dataclass
class LimitsConfig:
    """Plausible ranges; values outside are rejected at the boundary and counted (docs/hostile_inputs.md)."""

    max_position_m: float = 10.0       # |x|, |y|, |z| of an EE pose (workspace bound); beyond: message rejected
    max_abs_gripper: float = 1000.0    # |gripper value| (A1 stroke is in mm); beyond: message rejected
    max_depth_m: float = 20.0          # depth pixels beyond this (or negative) become invalid (NaN)
    max_intrinsic_px: float = 1.0e6    # |fx|, |fy|, |cx|, |cy| of camera_info; beyond: message rejected
    max_abs_distortion: float = 1.0e3  # |each distortion coefficient|; beyond: message rejected

    def __post_init__(self) -> None:
        for name in ('max_position_m', 'max_abs_gripper', 'max_depth_m', 'max_intrinsic_px', 'max_abs_distortion'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'limits.{name} must be a finite number > 0, got {v!r}')


@dataclass
class Bag2DatasetConfig:
    topics: TopicMap = field(default_factory=TopicMap)
    gripper_joint: str = 'gripper'
    gripper_field: Literal['position', 'velocity', 'effort'] = 'position'
    depth_scale_m: float = 0.001
    sync: SyncConfig = field(default_factory=SyncConfig)
    rate_hz: float = 10.0
    resolution: list[int] = field(default_factory=lambda: [64, 64])
    depth_min_valid_fraction: float = 0.5
    split_gap_s: float | None = 1.0
    min_episode_frames: int = 10
    drop_all_invalid_depth: bool = True
    chunk_frames: int = 16
    workers: int = 2
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    lock_timeout_s: float = DEFAULT_LOCK_TIMEOUT_S   # how long to wait for another writer's commit
    allow_duplicates: bool = False   # a bag already in the store is converted and committed again (a new copy)

    def __post_init__(self) -> None:
        if len(self.resolution) != 2 or min(self.resolution) < 8 or max(self.resolution) > MAX_RESOLUTION:
            raise ValueError(f'resolution must be [width, height] with both in 8..{MAX_RESOLUTION}, got '
                             f'{self.resolution}')
        if not 0 < self.rate_hz <= MAX_RATE_HZ:   # also false for NaN; a huge rate makes a grid that never ends
            raise ValueError(f'rate_hz must be in (0, {MAX_RATE_HZ:g}] Hz, got {self.rate_hz}')
        if self.min_episode_frames < 1 or self.workers < 1 or self.chunk_frames < 1:
            raise ValueError('min_episode_frames, workers and chunk_frames must be >= 1')
        if not 0.0 < self.depth_min_valid_fraction <= 1.0:
            raise ValueError(f'depth_min_valid_fraction must be in (0, 1], got {self.depth_min_valid_fraction}')

    @property
    def size(self) -> tuple[int, int]:
        return int(self.resolution[0]), int(self.resolution[1])


# -- report ----------------------------------------------------------------------------------------------
@dataclass
class BagReport:
    source: str
    storage: str = ''
    topics: dict[str, str] = field(default_factory=dict)
    messages_read: dict[str, int] = field(default_factory=dict)
    malformed: dict[str, dict[str, int]] = field(default_factory=dict)
    duplicates: dict[str, int] = field(default_factory=dict)
    out_of_order: dict[str, int] = field(default_factory=dict)
    receive_time_fallback: dict[str, int] = field(default_factory=dict)
    clock_jumps: int = 0
    grid_slots: int = 0
    frames_kept: int = 0
    frames_dropped: dict[str, int] = field(default_factory=dict)
    episodes: int = 0
    notes: list[str] = field(default_factory=list)
    damage: str | None = None
    lost_messages: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)   # values outside the limits (pixels / messages)
    sources: dict[str, str] = field(default_factory=dict)    # where each derived stream came from
    kinematic_masks: int = 0                                 # frames whose robot mask was rendered from the model
    error: str | None = None

    def drop(self, reason: str, n: int = 1) -> None:
        if n:
            self.frames_dropped[reason] = self.frames_dropped.get(reason, 0) + int(n)

    def summary(self) -> str:
        lines = [f'{self.source} [{self.storage}]']
        if self.error:
            lines.append(f'  ERROR: {self.error}')
        if self.damage:
            lost = ', '.join(f'{t}: {n}' for t, n in self.lost_messages.items()) or 'count unknown'
            lines.append(f'  DAMAGED: {self.damage}; messages lost: {lost}')
        for topic, n in self.messages_read.items():
            extra = []
            for label, table in (('malformed', None), ('duplicate', self.duplicates),
                                 ('out-of-order', self.out_of_order), ('receive-time', self.receive_time_fallback)):
                count = sum(self.malformed.get(topic, {}).values()) if table is None else table.get(topic, 0)
                if count:
                    extra.append(f'{count} {label}')
            lines.append(f'  read {n:7d}  {topic}' + (f'  ({", ".join(extra)})' if extra else ''))
        for topic, reasons in self.malformed.items():
            for reason, n in reasons.items():
                lines.append(f'    malformed {topic}: {n} x {reason}')
        for reason, n in self.rejected.items():
            lines.append(f'  rejected {n} x {reason}')
        if self.clock_jumps:
            lines.append(f'  clock jumps: {self.clock_jumps} (split into separate episodes)')
        lines.extend(f'  {role}: {how}' for role, how in self.sources.items())
        lines.append(f'  frames: {self.grid_slots} slots at the target rate -> kept {self.frames_kept} '
                     f'in {self.episodes} episode(s)')
        for reason, n in sorted(self.frames_dropped.items(), key=lambda kv: -kv[1]):
            lines.append(f'    dropped {n:6d}  {reason}')
        lines.extend(f'  note: {n}' for n in self.notes)
        return '\n'.join(lines)


@dataclass
class BagResult:
    report: BagReport
    episodes: list[EpisodeData]


# -- pass 1: index ---------------------------------------------------------------------------------------
@dataclass
class Stream:
    """One role's messages in receive order: stamps plus whatever pass 1 decoded."""

    topic: str
    msgtype: str
    stamp: list[int] = field(default_factory=list)
    recv: list[int] = field(default_factory=list)
    ordinal: list[int] = field(default_factory=list)     # position among the topic's messages
    value: list[Any] = field(default_factory=list)
    malformed: Counter = field(default_factory=Counter)
    fallback: int = 0
    read: int = 0
    frame_id: str = ''                                   # the first message's header.frame_id


def _header_stamp(msg: Any) -> int:
    header = getattr(msg, 'header', None)
    return stamp_to_ns(header.stamp) if header is not None else 0


def _resolve_topics(src: BagSource, cfg: Bag2DatasetConfig, report: BagReport) -> dict[str, str]:
    wanted = {k: v for k, v in asdict(cfg.topics).items() if v}
    rc = cfg.robot
    if rc.masks == 'always':
        wanted.pop('robot_mask', None)     # rendered from the model even where a mask topic was recorded
    required = set(REQUIRED_ROLES) - ({'ee_pose'} if rc.ee_link else set())
    roles: dict[str, str] = {}
    for role, topic in wanted.items():
        candidates = [topic]
        if role == 'color':
            candidates.append(topic.rstrip('/') + '/compressed')
        if role == 'depth':
            candidates.append(topic.rstrip('/') + '/compressedDepth')
        found = next((t for t in candidates if t in src.topics), None)
        if found is None:
            if role in required:
                raise MissingTopicError(role, topic, src.topics)
            if role == 'ee_pose':
                report.notes.append(f'no ee_pose topic {topic!r}: the EE pose is link {rc.ee_link!r} by forward '
                                    'kinematics')
            elif role != 'robot_mask' or rc.masks == 'never':   # else the robot_mask line says where they came from
                report.notes.append(f'no {role} topic {topic!r}: {role} marked absent')
            continue
        if found != topic:
            report.notes.append(f'{role}: {topic!r} not recorded, using {found!r}')
        msgtype = src.topics[found]
        if msgtype not in ROLE_TYPES[role]:
            problem = (f'{role} topic {found!r} has type {msgtype}, expected '
                       + ' or '.join(ROLE_TYPES[role]))
            if role in required:
                raise BagError(problem)
            report.notes.append(f'{problem}: {role} marked absent')
            continue
        roles[role] = found
    if _wants_kinematics(cfg, roles):
        robot_topics = {'joint_states': rc.joint_states or roles.get('gripper'),
                        'robot_description': None if rc.model else rc.description_topic,
                        'tf_static': None if rc.camera_pose else rc.tf_static_topic}
        for role, topic in robot_topics.items():
            if topic and topic in src.topics and src.topics[topic] in ROLE_TYPES[role]:
                roles[role] = topic
            elif topic and topic in src.topics:
                report.notes.append(f'{role} topic {topic!r} has type {src.topics[topic]}, expected '
                                    f'{ROLE_TYPES[role][0]}: not used')
    return roles


def _wants_kinematics(cfg: Bag2DatasetConfig, roles: dict[str, str]) -> bool:
    masks = cfg.robot.masks == 'always' or (cfg.robot.masks == 'auto' and 'robot_mask' not in roles)
    return masks or 'ee_pose' not in roles


def _index_value(role: str, msg: Any, cfg: Bag2DatasetConfig) -> Any:
    """Pass-1 decode: the full value for small messages, a layout check for images."""
    if role in IMAGE_ROLES:
        if hasattr(msg, 'encoding'):
            enc, h, w, _ = check_image(msg)
            allowed = {'color': ('rgb8', 'bgr8', 'rgba8', 'bgra8', 'mono8'), 'depth': ('16UC1', 'mono16', '32FC1')}
            allowed_enc = allowed.get(role, ('mono8', '8UC1'))
            if msg.encoding not in allowed_enc:
                raise MessageFormatError('encoding', f'{msg.encoding!r} is not usable as {role}; expected one of '
                                         f'{", ".join(allowed_enc)}')
            return (w, h)
        return None   # CompressedImage: size known after decoding in pass 2
    lim = cfg.limits
    if role == 'camera_info':
        intr = camera_info_to_intrinsics(msg)
        if max(abs(intr.fx), abs(intr.fy), abs(intr.cx), abs(intr.cy)) > lim.max_intrinsic_px:
            raise MessageFormatError('k', f'fx, fy, cx or cy beyond {lim.max_intrinsic_px:g} px '
                                     '(limits.max_intrinsic_px)')
        if not all(math.isfinite(d) and abs(d) <= lim.max_abs_distortion for d in intr.d):
            raise MessageFormatError('d', f'distortion coefficient non-finite or beyond {lim.max_abs_distortion:g} '
                                     '(limits.max_abs_distortion)')
        return intr
    if role == 'ee_pose':
        pos, quat = pose_to_numpy(msg)
        if not np.all(np.abs(pos) <= lim.max_position_m):
            raise MessageFormatError('position', f'beyond the workspace bound of {lim.max_position_m:g} m per axis '
                                     '(limits.max_position_m)')
        return np.concatenate([pos, quat])
    if role == 'joint_states':
        names, pos = [str(n) for n in msg.name], np.asarray(msg.position, np.float64).ravel()
        if len(pos) != len(names):
            raise MessageFormatError('position', f'{len(pos)} positions for {len(names)} names')
        if not np.isfinite(pos).all():
            raise MessageFormatError('position', 'non-finite joint position')
        return names, pos
    if role == 'robot_description':
        return str(msg.data)
    if role == 'tf_static':
        return msg
    if role == 'gripper':
        value = joint_value(msg, cfg.gripper_joint, cfg.gripper_field)
        if abs(value) > lim.max_abs_gripper:
            raise MessageFormatError(cfg.gripper_field, f'gripper value beyond {lim.max_abs_gripper:g} '
                                     '(limits.max_abs_gripper)')
        return value
    raise AssertionError(role)


def _index(src: BagSource, roles: dict[str, str], cfg: Bag2DatasetConfig) -> dict[str, Stream]:
    by_topic: dict[str, list[str]] = {}
    for role, topic in roles.items():
        by_topic.setdefault(topic, []).append(role)
    streams = {role: Stream(topic, src.topics[topic]) for role, topic in roles.items()}
    ordinal: Counter = Counter()
    for raw in src.messages(list(by_topic)):
        n = ordinal[raw.topic]
        ordinal[raw.topic] += 1
        for role in by_topic[raw.topic]:
            _index_one(streams[role], role, raw, n, src, cfg)
    return streams


def _index_one(stream: Stream, role: str, raw: RawMessage, n: int, src: BagSource, cfg: Bag2DatasetConfig) -> None:
    stream.read += 1
    try:
        msg = src.deserialize(raw)
        value = _index_value(role, msg, cfg)
    except MessageFormatError as exc:
        stream.malformed[str(exc)] += 1
        return
    except Exception as exc:  # noqa: BLE001 - a CDR payload that does not deserialize is malformed data
        stream.malformed[f'does not deserialize as {raw.msgtype}: {type(exc).__name__}'] += 1
        return
    if role == 'color' and not stream.frame_id and getattr(msg, 'header', None) is not None:
        stream.frame_id = str(msg.header.frame_id)
    stamp = raw.recv_ns if cfg.sync.stamp_source == 'receive' else _header_stamp(msg)
    if role in ('robot_description', 'tf_static') and stamp == 0:
        stamp = raw.recv_ns         # latched, unstamped messages: their time does not matter
    if stamp == 0:
        if not cfg.sync.receive_time_fallback:
            stream.malformed['header stamp is zero (receive_time_fallback is off)'] += 1
            return
        stamp = raw.recv_ns
        stream.fallback += 1
    stream.stamp.append(stamp)
    stream.recv.append(raw.recv_ns)
    stream.ordinal.append(n)
    stream.value.append(value)


# -- between the passes: sync plan -----------------------------------------------------------------------
@dataclass
class Sorted:
    """A stream restricted to one clock segment, in stamp order with unique stamps."""

    stamp: np.ndarray
    ordinal: np.ndarray
    value: list[Any]


def _segment(stream: Stream, lo: int, hi: int, report: BagReport) -> Sorted:
    recv = np.asarray(stream.recv, dtype=np.int64)
    sel = np.nonzero((recv >= lo) & (recv < hi))[0]
    stamps = np.asarray(stream.stamp, dtype=np.int64)[sel]
    order = sync.order_by_stamp(stamps)
    report.duplicates[stream.topic] = report.duplicates.get(stream.topic, 0) + order.duplicates
    report.out_of_order[stream.topic] = report.out_of_order.get(stream.topic, 0) + order.out_of_order
    keep = sel[order.index]
    return Sorted(stamps[order.index], np.asarray(stream.ordinal, dtype=np.int64)[keep],
                  [stream.value[i] for i in keep])


@dataclass
class PlannedFrame:
    stamp: int
    color: int                 # ordinal of the colour message
    depth: int
    pose: np.ndarray
    gripper: float
    masks: dict[str, int]      # role -> ordinal, only where matched
    segment: int
    joints: tuple | None = None   # (names, positions) of the nearest joint state, where the kinematics need it


def _plan(streams: dict[str, Stream], cfg: Bag2DatasetConfig, report: BagReport,
          kin: BagKinematics | None = None) -> list[PlannedFrame]:
    s = cfg.sync
    color = streams['color']
    jumps = sync.clock_jumps(np.asarray(color.stamp, np.int64), int(s.clock_jump_s * sync.NS))
    report.clock_jumps = int(jumps.size)
    recv = np.asarray(color.recv, np.int64)
    bounds = [np.iinfo(np.int64).min, *recv[jumps].tolist(), np.iinfo(np.int64).max]
    gap = None if cfg.split_gap_s is None else int(cfg.split_gap_s * sync.NS)
    frames: list[PlannedFrame] = []
    run_id = 0
    for seg in range(len(bounds) - 1):
        lo, hi = bounds[seg], bounds[seg + 1]
        part = {role: _segment(st, lo, hi, report) for role, st in streams.items()
                if role not in ('camera_info', 'robot_description', 'tf_static')}
        # A pause in the recording starts a new episode before resampling, so it never counts as drops.
        for a, b in sync.split_on_gaps(part['color'].stamp, gap):
            frames.extend(_plan_run(part, slice(a, b), run_id, cfg, report, kin))
            run_id += 1
    return frames


def _plan_run(part: dict[str, Sorted], run: slice, run_id: int, cfg: Bag2DatasetConfig, report: BagReport,
              kin: BagKinematics | None = None) -> list[PlannedFrame]:
    s = cfg.sync
    c = part['color']
    res = sync.resample(c.stamp[run], cfg.rate_hz)
    res = sync.Resampled(res.index + run.start, res.empty_slots, res.repeats)
    report.grid_slots += int(res.index.size + res.empty_slots + res.repeats)
    report.drop('no colour frame near the grid time', res.empty_slots)
    report.drop('colour stream slower than rate_hz (frame already used)', res.repeats)
    frames: list[PlannedFrame] = []
    t = c.stamp[res.index]
    state_tol = int(s.state_tolerance_s * sync.NS)
    fk = 'ee_pose' not in part       # the EE pose from the joint states (forward kinematics)
    match = {'depth': sync.nearest(part['depth'].stamp, t, int(s.depth_tolerance_s * sync.NS))}
    if not fk:
        match['ee_pose'] = sync.nearest(part['ee_pose'].stamp, t, state_tol)
    match['gripper'] = sync.nearest(part['gripper'].stamp, t, state_tol)
    joints = (sync.nearest(part['joint_states'].stamp, t, state_tol) if kin is not None and 'joint_states' in part
              else np.full(len(t), -1))
    if fk:
        match['joint_states'] = joints
    masks = {role: sync.nearest(part[role].stamp, t, int(s.mask_tolerance_s * sync.NS))
             for role in ('robot_mask', 'object_mask') if role in part}
    for k, ci in enumerate(res.index):
        missing = [r for r, m in match.items() if m[k] < 0]
        if missing:
            tol = s.depth_tolerance_s if missing[0] == 'depth' else s.state_tolerance_s
            report.drop(f'no {missing[0]} within {tol * 1e3:.0f} ms')
            continue
        js = part['joint_states'].value[joints[k]] if joints[k] >= 0 else None
        pose = kin.pose_at(js) if fk else part['ee_pose'].value[match['ee_pose'][k]]
        frames.append(PlannedFrame(
            stamp=int(t[k]), color=int(c.ordinal[ci]), depth=int(part['depth'].ordinal[match['depth'][k]]),
            pose=pose, gripper=part['gripper'].value[match['gripper'][k]],
            masks={r: int(part[r].ordinal[m[k]]) for r, m in masks.items() if m[k] >= 0}, segment=run_id,
            joints=js))
    return frames


# -- pass 2: decode the kept frames ----------------------------------------------------------------------
def _decode_depth(msg: Any, cfg: Bag2DatasetConfig) -> tuple[tuple[np.ndarray, tuple[int, int]], int]:
    """Depth in metres with pixels outside [0, limits.max_depth_m] made invalid *before* resizing (so an
    absurd value never blends into its neighbours); returns the frame and how many pixels were rejected."""
    arr, enc = _raw(msg)
    depth = to_depth_m(arr, enc, cfg.depth_scale_m)
    bad = np.isfinite(depth) & ((depth < 0) | (depth > cfg.limits.max_depth_m))
    n_bad = int(np.count_nonzero(bad))
    if n_bad:
        depth = np.where(bad, np.float32(np.nan), depth)
    return (resize_depth(depth, cfg.size, cfg.depth_min_valid_fraction), (arr.shape[1], arr.shape[0]),
            sample_depth(depth, cfg.size)), n_bad


def _decode(src: BagSource, streams: dict[str, Stream], frames: list[PlannedFrame], cfg: Bag2DatasetConfig,
            report: BagReport | None = None) -> dict[str, dict[int, tuple[np.ndarray, tuple[int, int]] | str]]:
    wanted: dict[str, set[int]] = {'color': {f.color for f in frames}, 'depth': {f.depth for f in frames}}
    for role in ('robot_mask', 'object_mask'):
        wanted[role] = {f.masks[role] for f in frames if role in f.masks}
    topic_roles: dict[str, list[str]] = {}
    for role, ords in wanted.items():
        if ords:
            topic_roles.setdefault(streams[role].topic, []).append(role)
    out: dict[str, dict[int, Any]] = {role: {} for role in wanted}
    ordinal: Counter = Counter()
    for raw in src.messages(list(topic_roles)):
        n = ordinal[raw.topic]
        ordinal[raw.topic] += 1
        for role in topic_roles[raw.topic]:
            if n in wanted[role]:
                try:
                    msg = src.deserialize(raw)
                    if role == 'depth':
                        out[role][n], n_bad = _decode_depth(msg, cfg)
                        if n_bad and report is not None:
                            key = f'depth pixels outside [0, {cfg.limits.max_depth_m:g}] m (made invalid)'
                            report.rejected[key] = report.rejected.get(key, 0) + n_bad
                    else:
                        out[role][n] = decode_image(role, msg, cfg.size, cfg.depth_scale_m,
                                                    cfg.depth_min_valid_fraction)
                except Exception as exc:  # noqa: BLE001 - undecodable payloads become a counted drop
                    out[role][n] = f'{type(exc).__name__}: {exc}'
    return out


def _intrinsics_for(infos: Sorted, stamp: int, size: tuple[int, int]):
    """The latest camera_info at or before `stamp` with the frame's source size (else the first after)."""
    best = None
    for s, intr in zip(infos.stamp, infos.value):
        if (intr.width, intr.height) != size:
            continue
        if s <= stamp or best is None:
            best = intr
        if s > stamp:
            break
    return best


def _assemble(frames: list[PlannedFrame], decoded: dict, streams: dict[str, Stream], cfg: Bag2DatasetConfig,
              report: BagReport, source: Path, kin: BagKinematics | None = None) -> list[EpisodeData]:
    infos = _segment(streams['camera_info'], np.iinfo(np.int64).min, np.iinfo(np.int64).max, BagReport(''))
    rows: list[dict[str, Any]] = []
    for f in frames:
        color, depth = decoded['color'].get(f.color), decoded['depth'].get(f.depth)
        if isinstance(color, str) or color is None:
            report.drop('colour frame does not decode')
            continue
        if isinstance(depth, str) or depth is None:
            report.drop('depth frame does not decode')
            continue
        (rgb, csize), (dep, dsize, dep_centres) = color, depth
        if csize != dsize:
            report.drop(f'depth {dsize[0]}x{dsize[1]} is not aligned to colour {csize[0]}x{csize[1]}')
            continue
        intr = _intrinsics_for(infos, f.stamp, csize)
        if intr is None:
            report.drop(f'no camera_info for {csize[0]}x{csize[1]}')
            continue
        if cfg.drop_all_invalid_depth and not np.isfinite(dep).any():
            report.drop('depth all invalid')
            continue
        row = {'stamp': f.stamp, 'rgb': rgb, 'depth': dep, 'pose': f.pose, 'gripper': f.gripper,
               'intr': intr.center_crop_resize(*cfg.size), 'segment': f.segment}
        for role in ('robot_mask', 'object_mask'):
            m = decoded[role].get(f.masks.get(role, -1)) if role in f.masks else None
            row[role] = m[0] if isinstance(m, tuple) and m[1] == csize else None
        if kin is not None:
            row['camera_pose'] = kin.camera_pose_row
            if row['robot_mask'] is None and kin.renderer is not None and f.joints is not None:
                row['robot_mask'] = kin.mask(f.joints, row['intr'], dep_centres)
                report.kinematic_masks += 1
        rows.append(row)
    if frames and not rows and report.frames_dropped.get('depth all invalid'):
        raise BagError(f'{source}: depth is invalid (no data) in every frame: check the depth topic, its '
                       f'encoding and depth_scale_m')
    episodes = []
    gap = None if cfg.split_gap_s is None else int(cfg.split_gap_s * sync.NS)
    segments = sorted({r['segment'] for r in rows})
    n_index = 0
    for seg in segments:
        seg_rows = [r for r in rows if r['segment'] == seg]
        for a, b in sync.split_on_gaps(np.array([r['stamp'] for r in seg_rows], np.int64), gap):
            ep_rows = seg_rows[a:b]
            if len(ep_rows) < cfg.min_episode_frames:
                report.drop(f'episode shorter than min_episode_frames={cfg.min_episode_frames}', len(ep_rows))
                continue
            episodes.append(_episode(ep_rows, cfg, report, source, n_index))
            n_index += 1
    report.frames_kept = sum(e.arrays['timestamp'].size for e in episodes)
    report.episodes = len(episodes)
    return episodes


def _episode(rows: list[dict[str, Any]], cfg: Bag2DatasetConfig, report: BagReport, source: Path, n: int
             ) -> EpisodeData:
    w, h = cfg.size
    pose = np.stack([r['pose'] for r in rows]).astype(np.float64)
    pose[:, 3:] = continuous_quaternions(pose[:, 3:])
    gripper = np.array([r['gripper'] for r in rows], np.float32)
    arrays = {
        'rgb': np.stack([r['rgb'] for r in rows]),
        'depth': np.stack([r['depth'] for r in rows]).astype(np.float32),
        'ee_pose': pose.astype(np.float32),
        'gripper': gripper,
        'action': make_actions(pose.astype(np.float32), gripper),
        'timestamp': np.array([r['stamp'] for r in rows], np.int64),
        'intrinsics': np.stack([r['intr'].as_array() for r in rows]),
    }
    if all('camera_pose' in r for r in rows):
        arrays['camera_pose'] = np.stack([r['camera_pose'] for r in rows]).astype(np.float32)
    for role in ('robot_mask', 'object_mask'):
        valid = np.array([r[role] is not None for r in rows], bool)
        arrays[role] = np.stack([r[role] if r[role] is not None else np.zeros((h, w), np.uint8) for r in rows])
        arrays[f'{role}_valid'] = valid
    intr = rows[0]['intr']
    info = {
        'uid': f'{source.resolve()}#{n}',
        'source': str(source.resolve()),
        'source_kind': 'rosbag2',
        'storage': report.storage,
        'topics': report.topics,
        'message_counts': report.messages_read,
        'distortion_model': intr.distortion_model,
        'distortion': list(intr.d),
        'start_ns': int(arrays['timestamp'][0]),
        'end_ns': int(arrays['timestamp'][-1]),
    }
    return EpisodeData(arrays, info)


# -- one bag ---------------------------------------------------------------------------------------------
def convert_bag(path: str | Path, cfg: Bag2DatasetConfig, report: BagReport | None = None) -> BagResult:
    """Convert one bag in memory (episodes at the target resolution) with its report; raises BagError,
    also when the bag yields no episode. The counts gathered up to a failure stay in `report` (pass one in
    to keep them)."""
    path = Path(path)
    report = report if report is not None else BagReport(source=str(path))
    with BagSource(path) as src:
        report.storage = src.storage
        roles = _resolve_topics(src, cfg, report)
        report.topics = roles
        streams = _index(src, roles, cfg)
        for st in streams.values():
            report.messages_read[st.topic] = st.read
            if st.malformed:
                report.malformed[st.topic] = dict(st.malformed)
            if st.fallback:
                report.receive_time_fallback[st.topic] = st.fallback
        kin = _kinematics(path, streams, roles, cfg, report)
        for role in REQUIRED_ROLES:
            if role == 'ee_pose' and role not in roles:
                continue
            if not streams[role].stamp:
                raise BagError(f'{path}: no usable {role} message on {roles[role]!r} '
                               f'({streams[role].read} read, {sum(streams[role].malformed.values())} malformed)')
        frames = _plan(streams, cfg, report, kin)
        decoded = _decode(src, streams, frames, cfg, report)
        report.damage = src.status.damage
        report.lost_messages = dict(src.status.lost)
        episodes = _assemble(frames, decoded, streams, cfg, report, path, kin)
        if kin is not None and kin.renderer is not None:
            report.sources['robot_mask'] += f'; {report.kinematic_masks} frame(s) rendered'
    if not episodes:
        dropped = '; '.join(f'{n} x {reason}' for reason, n in sorted(report.frames_dropped.items(),
                                                                    key=lambda kv: -kv[1])) or 'none'
        raise BagError(f'{path}: no episode: {report.grid_slots} grid slot(s) at {cfg.rate_hz:g} Hz, 0 kept '
                       f'(dropped: {dropped})')
    for ep in episodes:
        ep.info['report'] = asdict(report)
    return BagResult(report, episodes)


def _kinematics(path: Path, streams: dict[str, Stream], roles: dict[str, str], cfg: Bag2DatasetConfig,
                report: BagReport) -> BagKinematics | None:
    """The bag's kinematics where the masks or the EE pose need them; None (with the reason in the report)
    where they cannot be built and only the masks wanted them. Records where each stream comes from."""
    rc = cfg.robot
    fk = 'ee_pose' not in roles
    report.sources['ee_pose'] = f'forward kinematics of link {rc.ee_link!r}' if fk else f'topic {roles["ee_pose"]}'
    if 'robot_mask' in roles:
        report.sources['robot_mask'] = f'topic {roles["robot_mask"]}'
    elif rc.masks == 'never':
        report.sources['robot_mask'] = 'absent (robot.masks: never)'
    if not _wants_kinematics(cfg, roles):
        return None
    masks = rc.masks != 'never' and 'robot_mask' not in roles
    try:
        js = streams.get('joint_states')
        if js is None or not js.value:
            raise RobotModelError(f'no joint states on {rc.joint_states or roles.get("gripper")!r}')
        desc = streams.get('robot_description')
        tf = streams.get('tf_static')
        kin = load_kinematics(rc, path, desc.value[0] if desc is not None and desc.value else None,
                              tf.value if tf is not None else [], streams['color'].frame_id)
        kin.check_joints(js.value[0][0])
        if not masks:
            kin.renderer = None
    except RobotModelError as exc:
        if fk:
            raise BagError(f'{path}: no EE pose: {roles.get("ee_pose") or cfg.topics.ee_pose!r} is not recorded and '
                           f'forward kinematics is unavailable: {exc}') from exc
        report.sources['robot_mask'] = f'absent (kinematic masks unavailable: {exc})'
        report.notes.append(f'robot masks marked absent: {exc}')
        return None
    if masks:
        how = ', '.join(f'{k} from {v}' for k, v in kin.sources.items())
        report.sources['robot_mask'] = f'kinematic ({how})'
    return kin


def _convert_safe(path: str, cfg: Bag2DatasetConfig) -> BagResult:
    """Worker entry: a bag that cannot be converted becomes a report with `error` (keeping every count
    and malformed-message reason gathered before the failure), never a crash of the run."""
    report = BagReport(source=str(path))
    try:
        return convert_bag(path, cfg, report)
    except (BagError, ClipStoreError, MessageFormatError, OSError) as exc:
        report.error = str(exc)
    except Exception as exc:  # noqa: BLE001 - a hostile bag must not abort the other bags
        log.debug('unexpected failure converting %s', path, exc_info=True)
        report.error = f'unexpected {type(exc).__name__}: {exc}'
    return BagResult(report, [])


# -- many bags into one store ----------------------------------------------------------------------------
def fingerprint(path: Path) -> str:
    """Identifies a bag's content cheaply: resolved path + total size + newest mtime of its files."""
    files = [path] if path.is_file() else sorted(p for p in path.iterdir() if p.is_file())
    size = sum(f.stat().st_size for f in files)
    mtime = max((f.stat().st_mtime_ns for f in files), default=0)
    return f'{path.resolve()}:{size}:{mtime}'


def convert(bags: Sequence[str | Path], out: str | Path, cfg: Bag2DatasetConfig,
            progress: bool = True) -> list[BagReport]:
    """Convert `bags` into the store at `out` (created or appended); returns one report per bag. A bag whose
    episodes are all in the store already is skipped, unless `cfg.allow_duplicates`: then it is converted
    and committed again as a new copy (episodes with their own uid and `copy` id, in the original's split)."""
    bags = [Path(b) for b in bags]
    for b in bags:
        if not b.exists():
            raise BagError(f'{b}: no such bag')
    created = not Path(out).exists()
    store = ClipStore.open_or_create(out, resolution=cfg.size, rate_hz=cfg.rate_hz, action_names=ACTION_NAMES,
                                     action_definition=ACTION_DEFINITION, chunk_frames=cfg.chunk_frames,
                                     attrs={'converter': 'bag2dataset'}, lock_timeout_s=cfg.lock_timeout_s)
    complete = _complete_fingerprints(store)
    reports: list[BagReport] = []
    todo = []
    for b in bags:
        if not cfg.allow_duplicates and fingerprint(b) in complete:
            r = BagReport(source=str(b))
            r.notes.append('already in the store (same path, size and mtime): skipped')
            reports.append(r)
        else:
            todo.append(b)
    workers = min(cfg.workers, len(todo)) or 1
    bar = tqdm(total=len(todo), desc='bags', unit='bag', disable=not progress)
    try:
        if workers == 1:
            results = (_convert_safe(str(b), cfg) for b in todo)
            _commit_all(store, todo, results, reports, bar, cfg.allow_duplicates)
        else:
            pool = ProcessPoolExecutor(workers, mp_context=get_context('spawn'), initializer=_worker_init,
                                       initargs=(os.getpid(),))
            try:
                results = pool.map(_convert_safe, [str(b) for b in todo], [cfg] * len(todo))
                _commit_all(store, todo, results, reports, bar, cfg.allow_duplicates)
            finally:   # on Ctrl-C: queued bags are cancelled; the store only holds committed episodes
                pool.shutdown(wait=True, cancel_futures=True)
    finally:
        bar.close()
        if created and store.n_episodes == 0:   # this run made it and no bag gave an episode: leave nothing
            store.discard_if_empty()
    return reports


def _worker_init(parent_pid: int) -> None:
    """Workers leave Ctrl-C to the parent, which owns the store and reports what was committed, and die
    with their parent: the kernel sends SIGKILL when it exits (PR_SET_PDEATHSIG, Linux), and a watchdog
    thread covers the parent dying before that was set up (and other systems)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith('linux'):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)   # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(1)

    def watchdog() -> None:
        while os.getppid() == parent_pid:
            threading.Event().wait(1.0)
        os._exit(1)

    threading.Thread(target=watchdog, name='parent-watchdog', daemon=True).start()


def _complete_fingerprints(store: ClipStore) -> set[str]:
    """Fingerprints of bags with every episode of at least one conversion (the original or a copy) in the store."""
    got: dict[tuple[str, Any, Any], set] = {}
    for e in store.episodes:
        if e.get('fingerprint'):
            got.setdefault((e['fingerprint'], e.get('copy'), e.get('bag_episodes')), set()).add(e.get('bag_episode'))
    return {fp for (fp, _, total), have in got.items() if len(have) == total}


def _commit_all(store: ClipStore, todo: list[Path], results, reports: list[BagReport], bar: tqdm,
                duplicates: bool = False) -> None:
    for bag, result in zip(todo, results):
        fp = fingerprint(bag)
        # a duplicate is a new copy: its own id, so it is neither skipped against nor mixed with earlier ones
        copy = uuid.uuid4().hex[:12] if duplicates else None
        if result.episodes:
            # Under the write lock the store is re-read, so episodes another writer (or an interrupted
            # earlier run) committed for this bag are seen and skipped, and a bag's episodes stay together.
            with store.writing():
                have = {e.get('bag_episode') for e in store.episodes
                        if e.get('fingerprint') == fp and e.get('copy') == copy}
                for n, ep in enumerate(result.episodes):
                    if n not in have:
                        info = {**ep.info, 'fingerprint': fp, 'bag_episode': n,
                                'bag_episodes': len(result.episodes)}
                        if copy is not None:   # a unique uid; the split follows the original's (no leak)
                            info.update(uid=f'{ep.info["uid"]}~{copy}', split_key=ep.info['uid'], copy=copy)
                        store.append_episode(ep.arrays, info)
                if len(have) >= len(result.episodes):
                    result.report.notes.append('already in the store (committed by another writer): skipped')
                elif copy is not None and any(e.get('fingerprint') == fp and e.get('copy') != copy
                                              for e in store.episodes):
                    result.report.notes.append(f'already in the store: committed again as copy {copy} '
                                               '(--allow-duplicates)')
        reports.append(result.report)
        bar.set_postfix(frames=store.n_frames, episodes=store.n_episodes)
        bar.update(1)


# -- command line ----------------------------------------------------------------------------------------
def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='bag2dataset', description=__doc__.split('\n')[0])
    p.add_argument('bags', nargs='+', help='rosbag2 folders (mcap or sqlite3) or .mcap files; one bag = one '
                   'episode unless it has time gaps or clock jumps')
    p.add_argument('-o', '--out', required=True, help='clip store (.zarr folder); created, or appended to')
    p.add_argument('--config', help='YAML config (default: the packaged config/bag2dataset.yaml)')
    p.add_argument('--resolution', type=int, nargs='+', metavar='N',
                   help='target size: N (square) or W H; overrides the config')
    p.add_argument('--rate', type=float, help='resampling rate in Hz; overrides the config')
    p.add_argument('--workers', type=int, help='parallel processes; overrides the config')
    p.add_argument('--lock-timeout', type=float, metavar='S',
                   help='seconds to wait for another writer of the same store (default 600; 0 = fail at once)')
    p.add_argument('--allow-duplicates', action='store_true',
                   help='convert bags already in the store again and commit them as new episodes (a copy); '
                   'overrides the config')
    p.add_argument('--report-json', help='also write the per-bag reports to this JSON file')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    return p


def run(args: argparse.Namespace) -> int:
    overrides: dict[str, Any] = {}
    if args.resolution:
        if len(args.resolution) not in (1, 2):
            raise ConfigError('--resolution takes N or W H')
        overrides['resolution'] = list(args.resolution) * (2 if len(args.resolution) == 1 else 1)
    if args.rate is not None:
        overrides['rate_hz'] = args.rate
    if args.workers is not None:
        overrides['workers'] = args.workers
    if getattr(args, 'lock_timeout', None) is not None:
        overrides['lock_timeout_s'] = args.lock_timeout
    if getattr(args, 'allow_duplicates', False):
        overrides['allow_duplicates'] = True
    cfg = load_config(Bag2DatasetConfig, args.config or config_path('bag2dataset.yaml'), overrides)
    try:
        reports = convert(args.bags, args.out, cfg, progress=not args.no_progress)
    except KeyboardInterrupt:
        store = ClipStore(args.out, mode='r') if Path(args.out).exists() else None
        kept = f'{store.n_episodes} complete episode(s)' if store else 'nothing'
        print(f'\ninterrupted: {args.out} holds {kept}; no partial episode was kept. Run the same command '
              'again to convert the remaining bags.', file=sys.stderr)
        return 130
    for r in reports:
        print(r.summary())
    failed = [r for r in reports if r.error]
    if Path(args.out).exists():
        store = ClipStore(args.out, mode='r')
        print(f'{args.out}: {store.n_episodes} episode(s), {store.n_frames} frame(s) at '
              f'{store.resolution[0]}x{store.resolution[1]}, {store.attrs["rate_hz"]:g} Hz')
    else:
        print(f'{args.out}: not written (no episode from any bag)')
    if args.report_json:
        Path(args.report_json).write_text(json.dumps([asdict(r) for r in reports], indent=2))
    if failed:
        print(f'{len(failed)} bag(s) failed: ' + ', '.join(r.source for r in failed), file=sys.stderr)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=os.environ.get('RODYN_LOG_LEVEL', 'WARNING'), format='%(levelname)s %(message)s')
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except (BagError, ClipStoreError, ConfigError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
