"""`ros2 run rodyn_ros predictor`: listens to the camera and the arm, extracts the robot mask, and publishes
imagined future image / depth / mask streams for the actions the robot is about to take.

Wiring only: decoding, synchronization, history, plans, masks and the model live in `rodyn_ros.serving`.
Callbacks never run the model: a timer or a new plan puts a request in a one-slot mailbox (a newer request
replaces an unserved one, counted as dropped) and a worker thread serves it. See docs/node.md.
"""
from __future__ import annotations

import json
import threading
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
import torch
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, JointState
from std_msgs.msg import Float32MultiArray, Header, String

from msg_adapters import (
    MessageFormatError,
    camera_info_to_intrinsics,
    intrinsics_to_camera_info,
    joint_value,
    make_header,
    numpy_to_image,
    pose_to_numpy,
    stamp_to_ns,
)

from ..config import load_yaml
from ..conventions import NS
from ..data.decode import decode_color, decode_depth, decode_mask
from ..model.checkpoint import CheckpointError
from ..paths import config_path, model_path
from ..serving.history import ContextHistory, Observation
from ..serving.masks import SOURCES, make_mask_source
from ..serving.plan import fit_horizon, hold_plan, plan_from_array, plan_from_pose_array
from ..serving.predictor_core import PredictorCore
from ..serving.stats import Latency, RateMeter
from ..serving.synchronizer import ApproximateSync, StreamSpec

ACTION_SPACES = {'ee_pose_gripper': ['x', 'y', 'z', 'qx', 'qy', 'qz', 'qw', 'gripper']}

# name -> (description, range or choices); defaults come from config/predictor.yaml
PARAMS: dict[str, tuple[str, Any]] = {
    'color_topic': ('colour image topic', None),
    'color_type': ('image | compressed', ('image', 'compressed')),
    'depth_topic': ('depth aligned to colour (16UC1 mm or 32FC1 m)', None),
    'depth_type': ('image | compressed (compressedDepth)', ('image', 'compressed')),
    'camera_info_topic': ('CameraInfo of the colour stream', None),
    'ee_pose_topic': ('end-effector pose (geometry_msgs/PoseStamped)', None),
    'joint_state_topic': ('JointState carrying the gripper joint', None),
    'gripper_joint': ('name of the gripper joint in the JointState', None),
    'plan_topic': ('action plan topic', None),
    'plan_type': ('float32_multiarray ([H, 8]) | pose_array', ('float32_multiarray', 'pose_array')),
    'mask_topic': ('robot mask topic (mono8), for mask_source topic', None),
    'output_prefix': ('namespace of the imagined streams', None),
    'checkpoint': ("world-model checkpoint prefix ('' = bundled default)", None),
    'mask_checkpoint': ("MaskNet checkpoint prefix ('' = bundled default)", None),
    'mask_source': ('learned | topic | none', SOURCES),
    'device': ('cpu | cuda', ('cpu', 'cuda')),
    'torch_threads': ('intra-op threads of the model, 0 = torch default', (0, 256)),
    'resolution': ('expected model resolution (checked at start-up)', (8, 1024)),
    'action_space': ('expected action space (checked at start-up)', tuple(ACTION_SPACES)),
    'horizon': ('imagined frames per rollout', (1, 64)),
    'samples': ('rollouts per request', (1, 64)),
    'temperature': ('sampling temperature, 0 = greedy', (0.0, 10.0)),
    'top_k': ('top-k sampling, 0 = off', (0, 100000)),
    'seed': ('sampling seed', (0, 2 ** 31 - 1)),
    'rate_hz': ('timer-triggered rollouts per second, 0 = off', (0.0, 100.0)),
    'trigger': ('timer | plan | both', ('timer', 'plan', 'both')),
    'no_plan': ('hold | skip when no fresh plan is known', ('hold', 'skip')),
    'sync_tolerance_s': ('colour <-> depth / mask stamp tolerance (s)', (0.0, 1.0)),
    'state_tolerance_s': ('colour <-> pose / joint stamp tolerance (s)', (0.0, 1.0)),
    'sync_max_wait_s': ('max wait for synchronization partners (s)', (0.0, 5.0)),
    'max_obs_age_s': ('newest observation older than this: stale (s)', (0.0, 60.0)),
    'max_plan_age_s': ('older plans are ignored (s)', (0.0, 60.0)),
    'max_request_age_s': ('older queued requests are dropped (s)', (0.0, 60.0)),
    'clock_jump_s': ('a stamp going back this much resets the history (s)', (0.0, 60.0)),
    'depth_scale_m': ('metres per 16UC1 unit', (1e-6, 1.0)),
    'diagnostics_period_s': ('period of /diagnostics (s)', (0.05, 60.0)),
    'log_throttle_s': ('minimum interval between repeated warnings (s)', (0.0, 600.0)),
}


class StartupError(RuntimeError):
    """The configuration and the checkpoint do not fit; the node cannot start."""


@dataclass
class Request:
    context: list[Observation]
    plan: np.ndarray
    created_ns: int
    frame_id: str
    reason: str


def _descriptor(name: str, default: Any) -> ParameterDescriptor:
    text, spec = PARAMS[name]
    d = ParameterDescriptor(description=text)
    if isinstance(spec, tuple) and len(spec) == 2 and all(isinstance(v, (int, float)) for v in spec) \
            and not isinstance(default, str):
        lo, hi = spec
        if isinstance(default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi))]
        else:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    elif isinstance(spec, tuple):
        d.additional_constraints = 'one of: ' + ', '.join(map(str, spec))
    return d


class PredictorNode(Node):
    def __init__(self, **kwargs: Any):
        super().__init__('rodyn_predictor', **kwargs)
        defaults = load_yaml(config_path('predictor.yaml'))['/**']['ros__parameters']
        for name, default in defaults.items():
            self.declare_parameter(name, default, _descriptor(name, default))
        self.p = {name: self.get_parameter(name).value for name in defaults}
        self._validate_choices()
        self.model_info = self._load()
        p = self.p
        self.size = (p['resolution'], p['resolution'])
        streams = [StreamSpec('depth', p['sync_tolerance_s']), StreamSpec('ee_pose', p['state_tolerance_s']),
                   StreamSpec('gripper', p['state_tolerance_s'])]
        if p['mask_source'] == 'topic':
            streams.append(StreamSpec('mask', p['sync_tolerance_s'], required=False))
        self.sync = ApproximateSync(streams, max_wait_s=p['sync_max_wait_s'], jump_s=p['clock_jump_s'])
        dt = self.core.dt_s
        self.history = ContextHistory(keep_s=max(2.0, 3 * self.core.context_frames * dt), jump_s=p['clock_jump_s'])
        self.bad: Counter = Counter()
        self.dropped: Counter = Counter()
        self.rates = {k: RateMeter() for k in ('color', 'depth', 'camera_info', 'ee_pose', 'joint_state', 'plan',
                                               'mask')}
        self.latency = Latency()
        self.rollouts = 0
        self.intrinsics: dict[tuple[int, int], Any] = {}
        self.src_size: tuple[int, int] | None = None
        self.plan: tuple[np.ndarray, int] | None = None
        self.last_gripper = 0.0
        self.lock = threading.Lock()
        self.cv = threading.Condition(self.lock)
        self.mailbox: Request | None = None
        self.stop = threading.Event()

        sensor = qos_profile_sensor_data
        image_cls = {'image': Image, 'compressed': CompressedImage}
        self.create_subscription(image_cls[p['color_type']], p['color_topic'], self.on_color, sensor)
        self.create_subscription(image_cls[p['depth_type']], p['depth_topic'], self.on_depth, sensor)
        self.create_subscription(CameraInfo, p['camera_info_topic'], self.on_info, sensor)
        self.create_subscription(PoseStamped, p['ee_pose_topic'], self.on_pose, sensor)
        self.create_subscription(JointState, p['joint_state_topic'], self.on_joints, sensor)
        plan_cls = Float32MultiArray if p['plan_type'] == 'float32_multiarray' else PoseArray
        self.create_subscription(plan_cls, p['plan_topic'], self.on_plan, 10)
        if p['mask_source'] == 'topic':
            self.create_subscription(Image, p['mask_topic'], self.on_mask, sensor)
        depth = max(10, 2 * p['horizon'] * p['samples'])
        out_qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        prefix = p['output_prefix'].rstrip('/')
        self.pub_image = self.create_publisher(Image, f'{prefix}/future_image', out_qos)
        self.pub_depth = self.create_publisher(Image, f'{prefix}/future_depth', out_qos)
        self.pub_mask = self.create_publisher(Image, f'{prefix}/future_mask', out_qos)
        self.pub_info = self.create_publisher(CameraInfo, f'{prefix}/camera_info', out_qos)
        self.pub_rollout = self.create_publisher(String, f'{prefix}/rollout_info', out_qos)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        if p['rate_hz'] > 0 and p['trigger'] in ('timer', 'both'):
            self.create_timer(1.0 / p['rate_hz'], lambda: self.request('timer'))
        self.create_timer(p['diagnostics_period_s'], self.publish_diagnostics)
        self.worker = threading.Thread(target=self._serve, name='rodyn-worker', daemon=True)
        self.worker.start()
        self.get_logger().info(
            f'ready: {self.model_info} | horizon {p["horizon"]} x {p["samples"]} samples, mask source '
            f'{p["mask_source"]}, trigger {p["trigger"]} ({p["rate_hz"]} Hz), outputs under {prefix}/')

    # -- start-up ------------------------------------------------------------------------------------------
    def _validate_choices(self) -> None:
        for name, (_, spec) in PARAMS.items():
            if isinstance(spec, tuple) and all(isinstance(v, str) for v in spec) and self.p[name] not in spec:
                raise StartupError(f'parameter {name}={self.p[name]!r}: expected one of {list(spec)}')

    def _load(self) -> str:
        from ..model.checkpoint_kinds import load_world_model

        p = self.p
        if p['torch_threads'] > 0:
            torch.set_num_threads(p['torch_threads'])
        ckpt = p['checkpoint'] or str(model_path('default/world_model'))
        model = load_world_model(ckpt, p['device'])
        info = model.data_info
        res = model.tokenizer.cfg.resolution
        if res != p['resolution']:
            raise StartupError(f'checkpoint {ckpt} predicts {res}x{res} frames but resolution={p["resolution"]}; '
                               f'set -p resolution:={res} or use another checkpoint')
        names = info.get('action_names')
        want = ACTION_SPACES[p['action_space']]
        if names is not None and list(names) != want:
            raise StartupError(f'checkpoint {ckpt} was trained on actions {names}, the node expects '
                               f'{p["action_space"]} = {want}')
        if p['horizon'] > model.transformer.cfg.max_future_frames:
            raise StartupError(f'horizon={p["horizon"]} exceeds the checkpoint max_future_frames '
                               f'{model.transformer.cfg.max_future_frames}')
        mask_ckpt = p['mask_checkpoint'] or (str(model_path('default/mask_net')) if p['mask_source'] == 'learned'
                                             else None)
        masks = make_mask_source(p['mask_source'], mask_ckpt, p['device'])
        self.core = PredictorCore(model, masks, p['horizon'], p['samples'], p['temperature'], p['top_k'] or None,
                                  p['seed'])
        return (f'{ckpt} ({res}x{res}, {self.core.context_frames} context frames at '
                f'{1 / self.core.dt_s:g} Hz)')

    # -- input callbacks (light: decode, synchronize, remember) --------------------------------------------
    def _warn(self, key: str, text: str) -> None:
        self.bad[key] += 1
        self.get_logger().warning(text, throttle_duration_sec=self.p['log_throttle_s'])

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def on_color(self, msg) -> None:
        self.rates['color'].tick()
        try:
            rgb, src = decode_color(msg, self.size)
        except MessageFormatError as exc:
            return self._warn('color: bad message', f'colour frame skipped: {exc}')
        if self.src_size is not None and src != self.src_size:
            self._warn('color: size changed', f'colour size changed {self.src_size} -> {src}: history reset')
            self.history.clear()
            self.sync.reset()
        self.src_size = src
        stamp = stamp_to_ns(msg.header.stamp)
        self._add('color', stamp, (rgb, src, msg.header.frame_id))

    def on_depth(self, msg) -> None:
        self.rates['depth'].tick()
        try:
            depth, src = decode_depth(msg, self.size, self.p['depth_scale_m'])
        except MessageFormatError as exc:
            return self._warn('depth: bad message', f'depth frame skipped: {exc}')
        if not np.isfinite(depth).any():
            self._warn('depth: all invalid', 'depth frame has no valid pixel (NaN / 0 everywhere)')
        self._add('depth', stamp_to_ns(msg.header.stamp), (depth, src))

    def on_mask(self, msg) -> None:
        self.rates['mask'].tick()
        try:
            mask, _ = decode_mask(msg, self.size)
        except MessageFormatError as exc:
            return self._warn('mask: bad message', f'mask skipped: {exc}')
        self._add('mask', stamp_to_ns(msg.header.stamp), mask)

    def on_info(self, msg) -> None:
        self.rates['camera_info'].tick()
        try:
            intr = camera_info_to_intrinsics(msg)
        except MessageFormatError as exc:
            return self._warn('camera_info: bad message', f'camera_info skipped: {exc}')
        self.intrinsics[(intr.width, intr.height)] = intr

    def on_pose(self, msg) -> None:
        self.rates['ee_pose'].tick()
        try:
            pos, quat = pose_to_numpy(msg)
        except MessageFormatError as exc:
            return self._warn('ee_pose: bad message', f'EE pose skipped: {exc}')
        self._add('ee_pose', stamp_to_ns(msg.header.stamp), np.concatenate([pos, quat]))

    def on_joints(self, msg) -> None:
        self.rates['joint_state'].tick()
        try:
            g = joint_value(msg, self.p['gripper_joint'])
        except MessageFormatError as exc:
            return self._warn('joint_state: bad message', f'joint state skipped: {exc}')
        self.last_gripper = g
        self._add('gripper', stamp_to_ns(msg.header.stamp), g)

    def on_plan(self, msg) -> None:
        self.rates['plan'].tick()
        try:
            if self.p['plan_type'] == 'float32_multiarray':
                plan = plan_from_array(msg)
            else:
                plan = plan_from_pose_array(msg, self.last_gripper)
        except MessageFormatError as exc:
            return self._warn('plan: bad message', f'action plan ignored: {exc}')
        with self.lock:
            self.plan = (plan, self._now_ns())
        if self.p['trigger'] in ('plan', 'both'):
            self.request('plan')

    def _add(self, stream: str, stamp: int, value: Any) -> None:
        for s in self.sync.add(stream, stamp, value):
            (rgb, src, frame_id), (depth, dsrc) = s.values['color'], s.values['depth']
            if dsrc != src:
                self._warn('depth: not aligned', f'depth {dsrc} is not aligned to colour {src}: frame skipped')
                continue
            obs = Observation(s.stamp, rgb, depth, s.values['ee_pose'], float(s.values['gripper']),
                              s.values.get('mask'), src, frame_id)
            with self.lock:
                if not self.history.add(obs):
                    self._warn('clock jumped back', 'input stamps jumped back: history reset')

    # -- requests and the worker ---------------------------------------------------------------------------
    def request(self, reason: str) -> None:
        now = self._now_ns()
        with self.lock:
            latest = self.history.latest
            if latest is None:
                self.dropped['no synchronized observation yet'] += 1
                return
            if now - latest.stamp > self.p['max_obs_age_s'] * NS:
                self.dropped['stale observations'] += 1
                self.get_logger().warning(
                    f'newest synchronized observation is {(now - latest.stamp) / NS:.2f} s old: no rollout '
                    '(camera, depth, pose or joint state missing?)', throttle_duration_sec=self.p['log_throttle_s'])
                return
            ctx = self.history.context(self.core.context_frames, self.core.dt_s)
            if ctx is None:
                self.dropped['not enough history'] += 1
                return
            plan = None
            if self.plan is not None and now - self.plan[1] <= self.p['max_plan_age_s'] * NS:
                plan = self.plan[0]
            if plan is None:
                if self.p['no_plan'] == 'skip':
                    self.dropped['no plan (no_plan: skip)'] += 1
                    return
                plan = hold_plan(latest.ee_pose, latest.gripper, self.p['horizon'])
            req = Request(ctx, fit_horizon(plan, self.p['horizon']), now, latest.frame_id, reason)
            if self.mailbox is not None:
                self.dropped['superseded by a newer request'] += 1
            self.mailbox = req
            self.cv.notify()

    def _serve(self) -> None:
        while not self.stop.is_set():
            with self.cv:
                self.cv.wait_for(lambda: self.mailbox is not None or self.stop.is_set(), timeout=0.5)
                req, self.mailbox = self.mailbox, None
            if req is None or self.stop.is_set():
                continue
            if self._now_ns() - req.created_ns > self.p['max_request_age_s'] * NS:
                self.dropped['request too old when served'] += 1
                continue
            try:
                pred = self.core.predict(req.context, req.plan)
            except Exception as exc:  # noqa: BLE001 - a failed rollout must not kill the node
                self.dropped['inference error'] += 1
                self.get_logger().error(f'rollout failed: {exc!r}', throttle_duration_sec=self.p['log_throttle_s'])
                continue
            self.latency.add(pred.latency_s)
            if rclpy.ok():
                self._publish(pred, req)

    def _publish(self, pred, req: Request) -> None:
        rollout_id = self.rollouts
        self.rollouts += 1
        def header(ns: int) -> Header:
            return make_header(Header, Time, ns, req.frame_id)

        info = {'rollout': rollout_id, 'base_stamp_ns': pred.base_stamp, 'stamps_ns': pred.stamps,
                'samples': int(pred.rgb.shape[0]), 'horizon': len(pred.stamps), 'trigger': req.reason,
                'order': 'sample-major: sample 0 steps 1..H, then sample 1 ...', 'latency_s': pred.latency_s,
                'frame_dt_s': self.core.dt_s}
        if pred.reward is not None:
            info['reward'] = pred.reward.round(4).tolist()
        self.pub_rollout.publish(String(data=json.dumps(info)))
        intr = self.intrinsics.get(req.context[-1].src_size)
        small = intr.center_crop_resize(*self.size) if intr is not None else None   # same for every step
        for s in range(pred.rgb.shape[0]):
            for j, stamp in enumerate(pred.stamps):
                h = header(stamp)
                self.pub_image.publish(numpy_to_image(pred.rgb[s, j], 'rgb8', Image, h))
                self.pub_depth.publish(numpy_to_image(pred.depth[s, j], '32FC1', Image, h))
                self.pub_mask.publish(numpy_to_image(pred.mask[s, j] * np.uint8(255), 'mono8', Image, h))
                if small is not None and s == 0:
                    self.pub_info.publish(intrinsics_to_camera_info(small, CameraInfo, h))

    # -- health --------------------------------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        now = self._now_ns()
        latest = self.history.latest
        kv: dict[str, str] = {f'rate {k} (Hz)': f'{m.rate():.1f}' for k, m in self.rates.items()}
        kv['observation age (s)'] = 'none' if latest is None else f'{(now - latest.stamp) / NS:.3f}'
        for q in (50, 95):
            v = self.latency.percentile(q)
            kv[f'inference latency p{q} (s)'] = 'n/a' if v is None else f'{v:.3f}'
        m50 = self.core.masks.latency.percentile(50)
        kv['mask extraction p50 (s)'] = 'n/a' if m50 is None else f'{m50:.4f}'
        kv['rollouts published'] = str(self.rollouts)
        kv['requests dropped'] = str(sum(self.dropped.values()))
        kv.update({f'dropped: {k}': str(v) for k, v in self.dropped.items()})
        kv.update({f'sync dropped: {k}': str(v) for k, v in self.sync.dropped.items()})
        kv.update({f'bad input: {k}': str(v) for k, v in self.bad.items()})
        kv['clock jumps'] = str(max(self.history.clock_jumps, self.sync.clock_jumps))
        kv['camera_info'] = 'ok' if self.intrinsics else 'missing'
        level, message = DiagnosticStatus.OK, 'predicting'
        if latest is None:
            level, message = DiagnosticStatus.ERROR, 'no synchronized input yet'
        elif now - latest.stamp > self.p['max_obs_age_s'] * NS:
            level, message = DiagnosticStatus.WARN, 'inputs stale'
        elif not self.intrinsics:
            level, message = DiagnosticStatus.WARN, 'camera_info missing: /rodyn/camera_info not published'
        status = DiagnosticStatus(level=level, name='rodyn_predictor', message=message, hardware_id='rodyn',
                                  values=[KeyValue(key=k, value=v) for k, v in kv.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)

    def shutdown(self) -> None:
        self.stop.set()
        with self.cv:
            self.cv.notify_all()
        self.worker.join(timeout=5.0)


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = PredictorNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (StartupError, FileNotFoundError, CheckpointError, ValueError) as exc:
        print(f'rodyn predictor: cannot start: {exc}', flush=True)
        return 2
    finally:
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
