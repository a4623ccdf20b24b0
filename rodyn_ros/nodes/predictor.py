"""`ros2 run rodyn_ros predictor`: listens to the camera and the arm, extracts the robot mask, and publishes
imagined future image / depth / mask streams for the actions the robot is about to take.

Wiring only: decoding, synchronization, history, plans, masks and the model live in `rodyn_ros.serving`.
Callbacks never run the model: a timer or a new plan puts a request in a one-slot mailbox (a newer request
replaces an unserved one, counted as dropped) and a worker thread serves it, re-reading the newest context and
plan when it starts (a request may have waited a whole rollout); the rollout itself runs in a child process
(inference_process, serving/inference_process.py) unless it is turned off. See docs/node.md.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
import torch
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseStamped
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, JointState
from std_msgs.msg import Float32MultiArray, Header, String

from msg_adapters import (
    MessageFormatError,
    camera_info_to_intrinsics,
    intrinsics_to_camera_info,
    joint_value,
    make_header,
    numpy_to_image,
    stamp_to_ns,
)
from msg_adapters.image import COLOR_ENCODINGS, DEPTH_ENCODINGS, check_image

from ..data.decode import decode_color, decode_depth, decode_mask
from ..model.checkpoint import CheckpointError
from ..paths import model_path
from ..serving import compat
from ..serving.compat import IncompatibleCheckpoint, ModelFacts
from ..serving.diagnostics import HealthInputs, RolloutHealth, assemble
from ..serving.gating import SUPERSEDED, TOO_OLD, Request, RequestGate, Skip, TimedPlan
from ..serving.history import ContextHistory, Observation
from ..serving.inference_process import InferenceProcessError, ProcessRunner, RunnerSpec
from ..serving.limits import InputLimits, OutOfRange, check_gripper, check_plan, check_pose, clean_depth, too_far_ahead
from ..serving.masks import make_mask_source
from ..serving.params import ParamError, PredictorParams, output_topics, specs
from ..serving.plan import plan_from_array, plan_from_pose_array
from ..serving.predictor_core import PredictorCore
from ..serving.stats import EventWindow, Latency, RateMeter
from ..serving.synchronizer import ApproximateSync, predictor_streams
from .params import declare_typed

RELIABLE, BEST_EFFORT = 'reliable', 'best effort'
CAMERA_QOS_CHECK_S = 1.0     # camera_qos auto: how often the camera topics' publishers are looked up


@dataclass
class CameraSubscription:
    msg_type: type
    topic: str
    callback: Any
    handle: Any = None
    reliability: str | None = None


def _reason(exc: MessageFormatError) -> str:
    """The counted kind of a rejected message: 'out of range' for a limit (serving/limits.py), else
    'bad message'."""
    return 'out of range' if isinstance(exc, OutOfRange) else 'bad message'


class PredictorNode(Node):
    def __init__(self, **kwargs: Any):
        super().__init__('rodyn_predictor', automatically_declare_parameters_from_overrides=True, **kwargs)
        self.p = p = declare_typed(self, PredictorParams, 'predictor.yaml')
        self.model_info = self._load()
        self.size = (p.resolution, p.resolution)
        streams = predictor_streams(p.sync_tolerance_s, p.state_tolerance_s, p.mask_source == 'topic')
        self.sync = ApproximateSync(streams, max_wait_s=p.sync_max_wait_s, jump_s=p.clock_jump_s)
        dt = self.core.dt_s
        self.gate = RequestGate(self.core.context_frames, dt, p.horizon, p.max_obs_age_s, p.max_plan_age_s,
                                p.max_request_age_s, p.no_plan)
        self.history = ContextHistory(keep_s=max(2.0, 3 * self.core.context_frames * dt), jump_s=p.clock_jump_s)
        self.limits = InputLimits.of(p)
        self.bad: Counter = Counter()
        self.recent_bad = EventWindow(p.health_window_s)
        self.last_logged: dict[str, float] = {}
        self.failures = RolloutHealth()
        self.dropped: Counter = Counter()
        self.rates = {k: RateMeter() for k in ('color', 'depth', 'camera_info', 'ee_pose', 'joint_state', 'plan',
                                               'mask')}
        self.latency = Latency()
        self.rollouts = 0
        self.frames_published = 0   # imagined frames published, and how many were stamped after the clock then
        self.frames_ahead = 0
        self.intrinsics: dict[tuple[int, int], Any] = {}
        self.src_size: tuple[int, int] | None = None
        self.plan: TimedPlan | None = None
        self.last_gripper = 0.0
        self.lock = threading.Lock()
        self.cv = threading.Condition(self.lock)
        self.mailbox: Request | None = None
        self.stop = threading.Event()

        sensor = qos_profile_sensor_data
        image_cls = {'image': Image, 'compressed': CompressedImage}
        # camera_qos: large best-effort images are lost under CPU load, a reliable subscription is not served by
        # a best-effort publisher; auto follows the publishers (bench/RESULTS.md, issue 13; docs/node.md)
        self.camera_subs = {name: CameraSubscription(cls, topic, cb) for name, cls, topic, cb in (
            ('color', image_cls[p.color_type], p.color_topic, self.on_color),
            ('depth', image_cls[p.depth_type], p.depth_topic, self.on_depth),
            ('camera_info', CameraInfo, p.camera_info_topic, self.on_info))}
        for name in self.camera_subs:
            self._subscribe_camera(name, RELIABLE if p.camera_qos == 'reliable' else BEST_EFFORT)
        if p.camera_qos == 'auto':
            self.create_timer(CAMERA_QOS_CHECK_S, self._match_camera_qos)
            self._match_camera_qos()
        self.create_subscription(PoseStamped, p.ee_pose_topic, self.on_pose, sensor)
        self.create_subscription(JointState, p.joint_state_topic, self.on_joints, sensor)
        plan_cls = Float32MultiArray if p.plan_type == 'float32_multiarray' else PoseArray
        self.create_subscription(plan_cls, p.plan_topic, self.on_plan, 10)
        if p.mask_source == 'topic':
            self.create_subscription(Image, p.mask_topic, self.on_mask, sensor)
        depth = max(10, 2 * p.horizon * p.samples)
        out_qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        self.topics = out = output_topics(p.output_prefix)
        self.pub_image = self.create_publisher(Image, out['image'], out_qos)
        self.pub_depth = self.create_publisher(Image, out['depth'], out_qos)
        self.pub_mask = self.create_publisher(Image, out['mask'], out_qos)
        self.pub_info = self.create_publisher(CameraInfo, out['camera_info'], out_qos)
        self.pub_rollout = self.create_publisher(String, out['rollout_info'], out_qos)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        if p.trigger in ('timer', 'both'):
            self.create_timer(1.0 / p.rate_hz, lambda: self.request('timer'))
        self.create_timer(p.diagnostics_period_s, self.publish_diagnostics)
        self.worker = threading.Thread(target=self._serve, name='rodyn-worker', daemon=True)
        self.worker.start()
        timer = f'{p.rate_hz:g} Hz' if p.trigger != 'plan' else 'no timer'
        self.get_logger().info(
            f'ready: {self.model_info} | horizon {p.horizon} x {p.samples} samples, mask source '
            f'{p.mask_source}, trigger {p.trigger} ({timer}), outputs under {p.output_prefix.rstrip("/")}/')

    # -- start-up ------------------------------------------------------------------------------------------
    def _load(self) -> str:
        from ..model.checkpoint_kinds import load_world_model

        p = self.p
        if p.torch_threads > 0:
            torch.set_num_threads(p.torch_threads)
        ckpt = p.checkpoint or str(model_path('default/world_model'))
        model = load_world_model(ckpt, p.device)
        facts = ModelFacts.of(model, ckpt)
        compat.check(p, facts)
        mask_ckpt = p.mask_checkpoint or (str(model_path('default/mask_net')) if p.mask_source == 'learned'
                                          else None)
        masks = make_mask_source(p.mask_source, mask_ckpt, p.device, params=p)
        passes = compat.decode_passes(p, facts)
        runner = None
        if p.inference_process:   # the rollout in a child process: no interpreter lock shared with the callbacks
            runner = ProcessRunner(RunnerSpec(ckpt, p.device, p.torch_threads, p.samples, p.temperature,
                                              p.top_k or None, passes, p.compiled_decode,
                                              p.inference_nice))
        self.core = PredictorCore(model, masks, p.horizon, p.samples, p.temperature, p.top_k or None, p.seed,
                                  frame_dt_s=compat.frame_dt_s(facts), passes=passes, runner=runner)
        res = facts.resolution
        passes = self.core.passes
        decode = 'token-by-token decode' if passes is None else f'{passes}-pass parallel decode'
        if runner is not None:
            decode += f', in inference process {runner.info["pid"]}'
            if p.compiled_decode:
                failed = runner.info.get('compile_failed')
                decode += (f', compiled decode step ({runner.info["compile_s"]:.1f} s warm-up)' if failed is None
                           else f', eager (compile failed: {failed[:200]})')
        elif p.compiled_decode:
            from ..model import fast_decode
            secs = fast_decode.warm_up(model, p.samples, passes=passes)   # compile now, not in the first request
            dec = fast_decode.get_decoder(model)
            decode += (f', compiled decode step ({secs:.1f} s warm-up)' if dec.failed is None
                       else f', eager (compile failed: {dec.failed[:200]})')
        return (f'{ckpt} ({res}x{res}, {self.core.context_frames} context frames at '
                f'{1 / self.core.dt_s:g} Hz, {decode})')

    # -- camera subscriptions -------------------------------------------------------------------------------
    def _subscribe_camera(self, name: str, reliability: str) -> None:
        sub = self.camera_subs[name]
        if sub.handle is not None:
            self.destroy_subscription(sub.handle)
        qos = (QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE) if reliability == RELIABLE
               else qos_profile_sensor_data)
        events = None
        if self.p.camera_qos == 'auto':   # a best-effort publisher joining is handled by the next check, not a warning
            def incompatible(_status, topic=sub.topic) -> None:
                self.get_logger().info(f'camera_qos auto: a best-effort publisher joined {topic}; re-subscribing '
                                       f'within {CAMERA_QOS_CHECK_S:g} s')
            events = SubscriptionEventCallbacks(incompatible_qos=incompatible)
        sub.handle = self.create_subscription(sub.msg_type, sub.topic, sub.callback, qos, event_callbacks=events)
        sub.reliability = reliability

    def _match_camera_qos(self) -> None:
        """camera_qos auto: subscribe reliably to a topic whose publishers are all reliable (no frame lost in
        transport), best effort as soon as one is not (it would get nothing otherwise). No publisher yet: keep
        the current subscription."""
        for name, sub in self.camera_subs.items():
            pubs = self.get_publishers_info_by_topic(sub.topic)
            if not pubs:
                continue
            want = (RELIABLE if all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in pubs)
                    else BEST_EFFORT)
            if want != sub.reliability:
                self._subscribe_camera(name, want)
                self.get_logger().info(f'camera_qos auto: {sub.topic} has {len(pubs)} publisher(s), '
                                       f'{"all reliable" if want == RELIABLE else "some best effort"}: '
                                       f'subscribing {want}')

    # -- input callbacks (light: decode, synchronize, remember) --------------------------------------------
    def _warn(self, key: str, text: str) -> None:
        self.bad[key] += 1
        self.recent_bad.add(key)
        now = time.monotonic()          # throttled per kind (rclpy throttles per call site: one kind hid others)
        if now - self.last_logged.get(key, -math.inf) >= self.p.log_throttle_s:
            self.last_logged[key] = now
            self.get_logger().warning(text)

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _lazy(self, msg, encodings: tuple[str, ...]) -> tuple[int, int] | None:
        """decode_on_demand: the source size of a raw Image after a header-only check (pixels untouched),
        or None to decode now (compressed images, or the option off). Raises MessageFormatError."""
        if not self.p.decode_on_demand or not hasattr(msg, 'encoding'):
            return None
        _, height, width, _ = check_image(msg)
        if str(msg.encoding) not in encodings:
            raise MessageFormatError('encoding', f'{msg.encoding!r} is not one of {", ".join(encodings)}')
        return width, height

    def _decode_raw(self, raw) -> tuple[np.ndarray, np.ndarray]:
        """The colour and depth of an observation kept raw (decode_on_demand), decoded in the worker."""
        color_msg, depth_msg = raw
        try:
            rgb, _ = decode_color(color_msg, self.size) if color_msg is not None else (None, None)
        except MessageFormatError as exc:
            self._warn('color: bad message', f'colour frame skipped: {exc}')
            raise
        try:
            depth = self._clean_depth(decode_depth(depth_msg, self.size, self.p.depth_scale_m)[0]) \
                if depth_msg is not None else None
        except MessageFormatError as exc:
            self._warn('depth: bad message', f'depth frame skipped: {exc}')
            raise
        return rgb, depth

    def on_color(self, msg) -> None:
        self.rates['color'].tick()
        try:
            src = self._lazy(msg, COLOR_ENCODINGS)
            rgb, src = (None, src) if src is not None else decode_color(msg, self.size)
        except MessageFormatError as exc:
            return self._warn('color: bad message', f'colour frame skipped: {exc}')
        if self.src_size is not None and src != self.src_size:
            self._warn('color: size changed', f'colour size changed {self.src_size} -> {src}: history reset')
            self.history.clear()
            self.sync.reset()
        self.src_size = src
        stamp = stamp_to_ns(msg.header.stamp)
        self._add('color', stamp, (rgb, src, msg.header.frame_id, msg if rgb is None else None))

    def on_depth(self, msg) -> None:
        self.rates['depth'].tick()
        try:
            src = self._lazy(msg, DEPTH_ENCODINGS)
            if src is not None:   # decoded (and checked for range / validity) when a request uses it
                return self._add('depth', stamp_to_ns(msg.header.stamp), (None, src, msg))
            depth, src = decode_depth(msg, self.size, self.p.depth_scale_m)
        except MessageFormatError as exc:
            return self._warn('depth: bad message', f'depth frame skipped: {exc}')
        self._add('depth', stamp_to_ns(msg.header.stamp), (self._clean_depth(depth), src, None))

    def _clean_depth(self, depth: np.ndarray) -> np.ndarray:
        depth, n_out = clean_depth(depth, self.limits)
        if n_out:
            self._warn(f'depth: pixels outside [0, {self.limits.max_depth_m:g}] m (made invalid)',
                       f'depth frame: {n_out} pixel(s) outside [0, {self.limits.max_depth_m:g}] m (max_depth_m) '
                       'made invalid')
        if not np.isfinite(depth).any():
            self._warn('depth: all invalid', 'depth frame has no valid pixel (NaN / 0 everywhere)')
        return depth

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
        if hasattr(self.core.masks, 'add_intrinsics'):    # mask_source kinematic projects with them
            self.core.masks.add_intrinsics(intr)

    def on_pose(self, msg) -> None:
        self.rates['ee_pose'].tick()
        try:
            pose = check_pose(msg, self.limits)
        except MessageFormatError as exc:
            return self._warn(f'ee_pose: {_reason(exc)}', f'EE pose skipped: {exc}')
        self._add('ee_pose', stamp_to_ns(msg.header.stamp), pose)

    def on_joints(self, msg) -> None:
        self.rates['joint_state'].tick()
        try:
            g = check_gripper(joint_value(msg, self.p.gripper_joint), self.limits)
        except MessageFormatError as exc:
            return self._warn(f'joint_state: {_reason(exc)}', f'joint state skipped: {exc}')
        stamp = stamp_to_ns(msg.header.stamp)
        if self._future('gripper', stamp):
            return
        self.last_gripper = g
        if hasattr(self.core.masks, 'add_joint_state'):   # mask_source kinematic poses the arm with them
            self.core.masks.add_joint_state(stamp, list(msg.name), list(msg.position))
        self._add('gripper', stamp, g)

    def on_plan(self, msg) -> None:
        self.rates['plan'].tick()
        try:
            if self.p.plan_type == 'float32_multiarray':
                plan = plan_from_array(msg)
            else:
                plan = plan_from_pose_array(msg, self.last_gripper, self.limits.quat_norm_tol)
            plan = check_plan(plan, self.limits)
        except MessageFormatError as exc:
            return self._warn(f'plan: {_reason(exc)}', f'action plan ignored: {exc}')
        with self.lock:
            self.plan = TimedPlan(plan, self._now_ns())
        if self.p.trigger in ('plan', 'both'):
            self.request('plan')

    def _future(self, stream: str, stamp: int) -> bool:
        """True (counted, logged) when `stamp` is more than max_future_stamp_s ahead of the node clock."""
        now = self._now_ns()
        if not too_far_ahead(stamp, now, self.limits):
            return False
        self._warn(f'{stream}: stamp in the future', f'{stream} message stamped {(stamp - now) / 1e9:.3f} s ahead of '
                   f'the node clock (max_future_stamp_s = {self.limits.max_future_stamp_s:g}): rejected')
        return True

    def _add(self, stream: str, stamp: int, value: Any) -> None:
        if stream != 'gripper' and self._future(stream, stamp):   # the gripper is checked before last_gripper
            return
        for s in self.sync.add(stream, stamp, value):
            (rgb, src, frame_id, raw_c), (depth, dsrc, raw_d) = s.values['color'], s.values['depth']
            if dsrc != src:
                self._warn('depth: not aligned', f'depth {dsrc} is not aligned to colour {src}: frame skipped')
                continue
            raw = (raw_c, raw_d) if raw_c is not None or raw_d is not None else None
            obs = Observation(s.stamp, rgb, depth, s.values['ee_pose'], float(s.values['gripper']),
                              s.values.get('mask'), src, frame_id, raw)
            with self.lock:
                if not self.history.add(obs):
                    self._warn('clock jumped back', 'input stamps jumped back: history reset')

    # -- requests and the worker ---------------------------------------------------------------------------
    def request(self, reason: str) -> None:
        now = self._now_ns()
        with self.lock:
            req = self.gate.request(now, self.history, self.plan, reason)
            if isinstance(req, Skip):
                self.dropped[req.reason] += 1
                if req.detail:
                    self.get_logger().warning(req.detail, throttle_duration_sec=self.p.log_throttle_s)
                return
            if self.mailbox is not None:
                self.dropped[SUPERSEDED] += 1
            self.mailbox = req
            self.cv.notify()

    def _serve(self) -> None:
        while not self.stop.is_set():
            with self.cv:
                self.cv.wait_for(lambda: self.mailbox is not None or self.stop.is_set(), timeout=0.5)
                req, self.mailbox = self.mailbox, None
            if req is None or self.stop.is_set():
                continue
            if not self.gate.still_fresh(req, self._now_ns()):
                self.dropped[TOO_OLD] += 1
                continue
            req = self._refreshed(req)
            started = self._now_ns()
            try:
                for o in req.context:    # decode_on_demand: only the frames this request uses, once each
                    o.decode(self._decode_raw)
            except MessageFormatError:
                self.dropped['bad context frame'] += 1
                continue
            on_step = self._step_publisher(req) if self.p.stream_frames else None
            try:
                pred = self.core.predict(req.context, req.plan, on_step=on_step)
            except Exception as exc:  # noqa: BLE001 - a failed rollout must not kill the node
                if self._shutting_down():   # Ctrl-C mid-rollout: publishing on a closed context fails; no error
                    break
                self.dropped['inference error'] += 1
                self.failures.fail(exc)
                self.get_logger().error(f'rollout failed: {exc!r}', throttle_duration_sec=self.p.log_throttle_s)
                continue
            self.failures.ok()
            self.latency.add(pred.latency_s)
            try:
                self._publish(pred, req, (started - req.context[-1].stamp) / 1e9)
            except Exception as exc:  # noqa: BLE001 - the worker must outlive one bad publish
                if self._shutting_down():
                    break
                self.get_logger().error(f'publishing rollout failed: {exc!r}',
                                        throttle_duration_sec=self.p.log_throttle_s)

    def _shutting_down(self) -> bool:
        """Ctrl-C shuts the context down at once (rclpy's signal handler), while this worker may be publishing."""
        return self.stop.is_set() or not self.context.ok()

    def _refreshed(self, req: Request) -> Request:
        """The request rebuilt from the newest history and plan at the moment the worker starts it: frames that
        arrived while it waited in the mailbox (up to a whole rollout) make a newer context, and so fresher
        futures. The original request is kept when no newer one can be made."""
        with self.lock:
            newer = self.gate.request(self._now_ns(), self.history, self.plan, req.reason)
        return newer if isinstance(newer, Request) and newer.context[-1].stamp >= req.context[-1].stamp else req

    def _publish(self, pred, req: Request, context_age_s: float) -> None:
        """The finished rollout: its rollout_info, and its frames unless they were streamed step by step."""
        rollout_id = self.rollouts
        self.rollouts += 1
        streamed = self.p.stream_frames
        info = {'rollout': rollout_id, 'base_stamp_ns': pred.base_stamp, 'stamps_ns': pred.stamps,
                'samples': int(pred.rgb.shape[0]), 'horizon': len(pred.stamps), 'trigger': req.reason,
                'order': ('step-major: step 1 of samples 0..N-1, then step 2 ...' if streamed else
                          'sample-major: sample 0 steps 1..H, then sample 1 ...'),
                'streamed': streamed, 'context_age_s': round(context_age_s, 6), 'latency_s': pred.latency_s,
                'frame_dt_s': self.core.dt_s, 'seed': pred.seed}
        if pred.reward is not None:
            info['reward'] = pred.reward.round(4).tolist()
        self.pub_rollout.publish(String(data=json.dumps(info)))
        if streamed:
            return
        small = self._small_intrinsics(req)
        now = self._now_ns()
        for s in range(pred.rgb.shape[0]):
            for j, stamp in enumerate(pred.stamps):
                self._publish_frame(stamp, req, pred.rgb[s, j], pred.depth[s, j], pred.mask[s, j],
                                    small if s == 0 else None, now)

    def _step_publisher(self, req: Request):
        """stream_frames: the callback that publishes every sample's frame j as soon as step j is imagined
        (frame j is then late by the time of steps 1..j, not of the whole rollout)."""
        small = self._small_intrinsics(req)

        def publish(step) -> None:
            if self._shutting_down():
                return
            now = self._now_ns()
            for s in range(step.rgb.shape[0]):
                self._publish_frame(step.stamp, req, step.rgb[s], step.depth[s], step.mask[s],
                                    small if s == 0 else None, now)
        return publish

    def _small_intrinsics(self, req: Request):
        """The camera intrinsics at the predicted resolution (None before any camera_info)."""
        intr = self.intrinsics.get(req.context[-1].src_size)
        return intr.center_crop_resize(*self.size) if intr is not None else None

    def _publish_frame(self, stamp: int, req: Request, rgb, depth, mask, small, now: int) -> None:
        """One imagined frame on the image / depth / mask topics (and camera_info), stamped with the time it
        depicts; counted for 'frames in the future at publish'."""
        h = make_header(Header, Time, stamp, req.frame_id)
        self.frames_published += 1
        self.frames_ahead += int(stamp > now)
        self.pub_image.publish(numpy_to_image(rgb, 'rgb8', Image, h))
        self.pub_depth.publish(numpy_to_image(depth, '32FC1', Image, h))
        self.pub_mask.publish(numpy_to_image(mask * np.uint8(255), 'mono8', Image, h))
        if small is not None:
            self.pub_info.publish(intrinsics_to_camera_info(small, CameraInfo, h))

    # -- health --------------------------------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        latest = self.history.latest
        health = assemble(HealthInputs(
            now_ns=self._now_ns(), latest_stamp_ns=None if latest is None else latest.stamp,
            max_obs_age_s=self.p.max_obs_age_s, rates=self.rates, latency=self.latency,
            mask_latency=self.core.masks.latency, rollouts=self.rollouts, has_camera_info=bool(self.intrinsics),
            dropped=dict(self.dropped), sync_dropped=dict(self.sync.dropped), bad=dict(self.bad),
            clock_jumps=max(self.history.clock_jumps, self.sync.clock_jumps),
            camera_info_topic=self.topics['camera_info'], recent_bad=self.recent_bad.counts(),
            window_s=self.p.health_window_s, failures=self.failures,
            error_after_failures=self.p.error_after_failures))
        values = dict(health.values)
        values['camera QoS'] = ', '.join(f'{name} {sub.reliability}' for name, sub in self.camera_subs.items()) + (
            ' (auto)' if self.p.camera_qos == 'auto' else '')
        runner = self.core.runner
        if isinstance(runner, ProcessRunner):   # a child that died is replaced by the next request: count it
            values['inference process'] = f'pid {runner.info.get("pid")}, {runner.restarts} restart(s)'
        if self.frames_published:   # imagined frames stamped later than the node clock when published
            values['frames in the future at publish'] = (
                f'{100.0 * self.frames_ahead / self.frames_published:.1f}% of {self.frames_published}')
        status = DiagnosticStatus(level=bytes([int(health.level)]), name='rodyn_predictor', message=health.message,
                                  hardware_id='rodyn',
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)

    def shutdown(self) -> None:
        self.stop.set()
        with self.cv:
            self.cv.notify_all()
        self.worker.join(timeout=5.0)
        self.core.close()


def build_parser() -> argparse.ArgumentParser:
    """The node takes no arguments of its own: settings are ROS parameters. The parser gives `--help` (the
    parameters, their defaults and meaning) and refuses a stray argument instead of ignoring it."""
    rows = [f'  {s.name} (default {s.default!r}): {s.description}' for s in specs(PredictorParams)]
    return argparse.ArgumentParser(
        prog='predictor', description=__doc__.split('\n\n')[0].replace('\n', ' '),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog='Settings are ROS parameters (defaults and comments: config/predictor.yaml; docs/node.md):\n'
               '  ros2 run rodyn_ros predictor --ros-args -p name:=value [--params-file FILE]\n\n'
               'parameters:\n' + '\n'.join(rows).replace('%', '%%'))


def main(args: list[str] | None = None) -> int:
    """args: the whole command line, program name first (default sys.argv), as for rclpy.init."""
    argv = sys.argv if args is None else args
    build_parser().parse_args(remove_ros_args(argv)[1:])   # --help / a stray argument: exits here
    rclpy.init(args=argv)
    node = None
    try:
        node = PredictorNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:
        if node is not None and not rclpy.ok():   # raised by a callback as Ctrl-C closed the context: shutdown
            return 0
        if isinstance(exc, (ParamError, IncompatibleCheckpoint, FileNotFoundError, CheckpointError, ValueError,
                            InferenceProcessError)):
            print(f'rodyn predictor: cannot start: {exc}', flush=True)
            return 2
        raise
    finally:
        if node is not None:
            try:
                node.shutdown()
            except KeyboardInterrupt:   # a second Ctrl-C while the worker finishes: stop waiting, still close
                node.core.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
