"""`ros2 run rodyn_ros predictor`: listens to the camera and the arm, extracts the robot mask, and publishes
imagined future image / depth / mask streams for the actions the robot is about to take.

Wiring only: decoding, synchronization, history, plans, masks and the model live in `rodyn_ros.serving`.
The topics exist from the first second: the model loads behind them (in the inference process, started before
anything else; /diagnostics says "loading" until it is ready), and inputs fill the history meanwhile.
Callbacks never run the model: a timer or a new plan puts a request in a one-slot mailbox (a newer one replaces
an unserved one: a plan flood is coalesced, the newest plan wins) and a worker thread serves it, building the
request from the newest context and plan when it starts; the rollout itself runs in a child process
(inference_process, serving/inference_process.py) unless it is turned off. With `lifecycle: true` the node is a
managed (lifecycle) node: configure loads the model, activate serves. See docs/node.md.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseStamped
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.task import Future
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, JointState
from std_msgs.msg import Float32MultiArray, Header, MultiArrayDimension, String
from trajectory_msgs.msg import JointTrajectory

try:     # a ROS install has it; the PyPI wheels do not: camera_pose must then be given
    from tf2_msgs.msg import TFMessage
except ImportError:
    TFMessage = None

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
from ..paths import model_path
from ..serving import compat
from ..serving.compat import IncompatibleCheckpoint, ModelFacts
from ..serving.diagnostics import HealthInputs, RolloutHealth, assemble, state_health
from ..serving.gating import TOO_OLD, Request, RequestGate, Skip, TimedPlan, stale_detail
from ..serving.history import ContextHistory, Observation
from ..serving.inference_process import EarlyChild, InferenceProcessError, ProcessRunner, RunnerSpec
from ..serving.limits import (
    InputLimits,
    OutOfRange,
    check_gripper,
    check_plan,
    check_pose,
    clean_depth,
    too_far_ahead,
    too_small,
)
from ..serving.masks import make_mask_source
from ..serving.params import ParamError, PredictorParams, output_topics, specs
from ..serving.plan import CandidatesRefused, candidates_from_array, fit_horizon, plan_from_array, plan_from_pose_array
from ..serving.predictor_core import PredictorCore, RemoteMasks, sample_spread
from ..serving.robot_kinematics import RobotKinematics, needs_camera, needs_kinematics
from ..serving.stats import EventWindow, Latency, RateMeter
from ..serving.synchronizer import ApproximateSync, predictor_streams
from .params import declare_typed
from .sigint import orderly_sigint

RELIABLE, BEST_EFFORT = 'reliable', 'best effort'
CAMERA_QOS_CHECK_S = 1.0     # camera_qos auto: how often the camera topics' publishers are looked up
INPUTS = ('color', 'depth', 'camera_info', 'ee_pose', 'joint_state', 'plan', 'mask', 'candidates')
SYNCED = {'color': 'color', 'depth': 'depth', 'ee_pose': 'ee_pose', 'joint_state': 'gripper'}  # rate -> sync


class StartupError(RuntimeError):
    """The node cannot serve with these parameters / this checkpoint (exit status 2, one line)."""


STARTUP_ERRORS = (ParamError, IncompatibleCheckpoint, FileNotFoundError, ValueError, InferenceProcessError,
                  StartupError)


@dataclass
class ScoreJob:
    """Candidate plans to score against the context of `request` (the worker's other kind of job)."""
    request: Request
    plans: np.ndarray          # (K, H, 8)
    label: str                 # the request id (layout.dim[0].label), echoed in the answer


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


class PredictorWiring:
    """What the plain and the managed predictor share: state, loading, topics, callbacks, worker, health.
    Mixed into a `Node` (PredictorNode) or a `LifecycleNode` (ManagedPredictorNode)."""

    # -- state and loading ---------------------------------------------------------------------------------
    def _init_state(self) -> None:
        """Everything that needs the parameters but not the model (inputs are taken while it loads)."""
        p = self.p
        self.started = time.monotonic()
        self.state = 'loading'
        self.phase = 'starting'
        self.size = (p.resolution, p.resolution)
        streams = predictor_streams(p.sync_tolerance_s, p.state_tolerance_s, p.mask_source == 'topic')
        self.sync = ApproximateSync(streams, max_wait_s=p.sync_max_wait_s, jump_s=p.clock_jump_s)
        self.history = ContextHistory(keep_s=2.0, jump_s=p.clock_jump_s)   # widened once the model is known
        self.core: PredictorCore | None = None
        self.gate: RequestGate | None = None
        self.runner: ProcessRunner | None = None
        self.model_info = ''
        self.limits = InputLimits.of(p)
        self.bad: Counter = Counter()
        self.recent_bad = EventWindow(p.health_window_s)
        self.last_logged: dict[str, float] = {}
        self.failures = RolloutHealth()
        self.dropped: Counter = Counter()
        self.rates = {k: RateMeter() for k in INPUTS}
        self.served = RateMeter()        # rollouts published
        self.scored = RateMeter()        # candidate-plan requests answered
        self.coalesced = RateMeter()     # requests replaced in the mailbox by a newer one
        self.latency = Latency()
        self.rollouts = 0
        self.first_frame_logged = False
        self.frames_published = 0   # imagined frames published, and how many were stamped after the clock then
        self.frames_ahead = 0
        self.intrinsics: dict[tuple[int, int], Any] = {}
        self.src_size: tuple[int, int] | None = None
        self.plan: TimedPlan | None = None
        self.last_gripper = 0.0
        self.lock = threading.Lock()
        self.cv = threading.Condition(self.lock)
        self.mailbox: tuple[str, int] | None = None     # (reason, node clock when asked)
        self.score_mailbox: tuple[np.ndarray, str, int] | None = None   # (plans, label, node clock): newest wins
        self.facts: ModelFacts | None = None
        self.stop = threading.Event()
        self.worker: threading.Thread | None = None
        self.inputs: list[Any] = []     # subscriptions and timers of activate / the plain node
        self.outputs: list[Any] = []
        self.camera_subs: dict[str, CameraSubscription] = {}
        self.kin: RobotKinematics | None = None       # the arm's own model, where a parameter asks for it
        self.kin_pending: dict[str, Any] = {'description': None, 'tf': []}   # what arrived before it existed

    def _say(self, what: str) -> None:
        """A start-up step: logged with the seconds since the node started, and shown by /diagnostics."""
        self.phase = what
        self.get_logger().info(f'{what} ({time.monotonic() - self.started:.1f} s)')

    def _checkpoints(self) -> tuple[str, str | None]:
        p = self.p
        ckpt = p.checkpoint or str(model_path('default/world_model'))
        mask_ckpt = p.mask_checkpoint or (str(model_path('default/mask_net')) if p.mask_source == 'learned'
                                          else None)
        return ckpt, mask_ckpt

    def _spawn_runner(self) -> None:
        """inference_process: the child (started by main before anything else, already importing torch) gets
        its spec and loads the checkpoint now, while this process wires its topics (the parent never imports
        torch)."""
        p = self.p
        early, self.early = self.early, None
        if not p.inference_process:
            if early is not None:
                early.close()
            return
        ckpt, mask_ckpt = self._checkpoints()
        passes = -1 if p.decode_passes < 0 else (p.decode_passes or None)   # -1: the child applies the auto rule
        self.runner = ProcessRunner(RunnerSpec(ckpt, p.device, p.torch_threads, p.samples, p.temperature,
                                               p.top_k or None, passes, p.compiled_decode, p.inference_nice,
                                               mask_ckpt if p.mask_source == 'learned' else None), wait=False,
                                     early=early)
        self._say(self.runner.phase)

    def _load(self) -> None:
        """Block until the model is loaded (here, or in the inference process), check it against the
        parameters and build the serving objects. Raises one of STARTUP_ERRORS."""
        p = self.p
        ckpt, mask_ckpt = self._checkpoints()
        if self.runner is not None:
            info = self.runner.wait_ready(self._say)
            facts, model = ModelFacts(**info['facts']), None
            self._say(f'world model loaded in the inference process in {info["load_s"]:.1f} s')
        else:
            model, facts = self._load_here(ckpt)
        compat.check(p, facts)
        self.facts = facts
        passes = compat.decode_passes(p, facts)
        self._make_kinematics()
        if self.runner is not None and p.mask_source == 'learned':
            masks = RemoteMasks(self.runner.mask_latency)      # the MaskNet runs beside the model
        else:
            masks = make_mask_source(p.mask_source, mask_ckpt, p.device, params=p, kinematics=self.kin)
        core = PredictorCore(model, masks, p.horizon, p.samples, p.temperature, p.top_k or None, p.seed,
                             frame_dt_s=compat.frame_dt_s(facts), passes=passes, runner=self.runner,
                             context_frames=facts.context_frames)
        dt = core.dt_s
        self.gate = RequestGate(core.context_frames, dt, p.horizon, p.max_obs_age_s, p.max_plan_age_s,
                                p.max_request_age_s, p.no_plan)
        self.history.keep_ns = int(max(2.0, 3 * core.context_frames * dt) * 1e9)
        res = facts.resolution
        decode = 'token-by-token decode' if passes is None else f'{passes}-pass parallel decode'
        if self.runner is not None:
            decode += f', in inference process {self.runner.info["pid"]}'
            if p.compiled_decode:
                failed = self.runner.info.get('compile_failed')
                decode += (f', compiled decode step ({self.runner.info["compile_s"]:.1f} s warm-up)'
                           if failed is None else f', eager (compile failed: {failed[:200]})')
        elif p.compiled_decode:
            from ..model import fast_decode
            secs = fast_decode.warm_up(model, p.samples, passes=passes)   # compile now, not in the first request
            dec = fast_decode.get_decoder(model)
            decode += (f', compiled decode step ({secs:.1f} s warm-up)' if dec.failed is None
                       else f', eager (compile failed: {dec.failed[:200]})')
        self.model_info = (f'{ckpt} ({res}x{res}, {core.context_frames} context frames at {1 / dt:g} Hz, '
                           f'{decode})')
        self.core = core     # last: the callbacks and the worker see a complete node

    def _make_kinematics(self) -> None:
        """The arm's model where mask_source / ee_pose_source kinematic or joint-space plans need it (a bad
        robot_model file, a missing ee_link, no way to get the camera pose: a start-up error)."""
        p = self.p
        if not needs_kinematics(p):
            return
        if (p.ee_pose_source == 'kinematic' or p.plan_type == 'joint_trajectory') and not p.ee_link:
            who = 'ee_pose_source kinematic' if p.ee_pose_source == 'kinematic' else 'plan_type joint_trajectory'
            raise StartupError(f'{who} needs ee_link (the end-effector link of the robot model)')
        if p.future_masks == 'rendered' and p.plan_type != 'joint_trajectory':
            raise StartupError('future_masks rendered needs plan_type joint_trajectory (the plan\'s joint positions '
                               'pose the arm for each imagined frame)')
        camera = needs_camera(p)
        if camera and not p.camera_pose and TFMessage is None:
            raise StartupError(f'{"mask_source kinematic" if p.mask_source == "kinematic" else "future_masks rendered"}'
                               ' needs the camera pose: camera_pose is empty and tf2_msgs is '
                               f'not installed here, so {p.tf_static_topic} cannot be read; set camera_pose '
                               "('x y z qx qy qz qw' of the optical frame in the model's root frame)")
        source = p.robot_model or p.robot_description_topic
        self._say(f'loading the robot model from {source}')
        kin = RobotKinematics(p, needs_camera=camera)
        with self.lock:
            pending, self.kin_pending = self.kin_pending, {'description': None, 'tf': []}
            self.kin = kin
        for msg in pending['tf']:
            kin.add_static_transforms(msg)
        if pending['description'] is not None:
            self.on_robot_description(pending['description'])

    def on_robot_description(self, msg) -> None:
        with self.lock:
            if self.kin is None:
                self.kin_pending['description'] = msg
                return
        err = self.kin.set_description(str(msg.data))
        if err:
            self._warn('robot_description: unusable', f'robot description refused: {err}')
        else:
            self.get_logger().info(f'robot model: {self.kin.status()}')

    def on_static_transforms(self, msg) -> None:
        with self.lock:
            if self.kin is None:
                self.kin_pending['tf'].append(msg)
                return
        self.kin.add_static_transforms(msg)

    def _load_here(self, ckpt: str):
        """inference_process false: the model in this process (imports torch)."""
        self._say(f'importing torch, loading the world model {ckpt}')
        import torch

        from ..model.checkpoint import CheckpointError
        from ..model.checkpoint_kinds import load_world_model
        from ..runtime import keep_freed_memory

        keep_freed_memory()
        if self.p.torch_threads > 0:
            torch.set_num_threads(self.p.torch_threads)
        try:
            model = load_world_model(ckpt, self.p.device)
        except CheckpointError as exc:
            raise StartupError(str(exc)) from exc
        return model, ModelFacts.of(model, ckpt)

    def _unload(self) -> None:
        if getattr(self, 'early', None) is not None:
            self.early.close()
            self.early = None
        if self.core is not None:
            self.core.close()
        elif self.runner is not None:
            self.runner.close()
        self.core = self.gate = self.runner = None

    def _ready_line(self) -> str:
        p = self.p
        timer = f'{p.rate_hz:g} Hz' if p.trigger != 'plan' else 'no timer'
        return (f'ready in {time.monotonic() - self.started:.1f} s: {self.model_info} | horizon {p.horizon} x '
                f'{p.samples} samples, mask source {p.mask_source}, trigger {p.trigger} ({timer}), outputs under '
                f'{p.output_prefix.rstrip("/")}/')

    # -- topics --------------------------------------------------------------------------------------------
    def _create_outputs(self, create_publisher) -> None:
        p = self.p
        depth = max(10, 2 * p.horizon * p.samples)
        out_qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        self.topics = out = output_topics(p.output_prefix)
        self.pub_image = create_publisher(Image, out['image'], out_qos)
        self.pub_depth = create_publisher(Image, out['depth'], out_qos)
        self.pub_mask = create_publisher(Image, out['mask'], out_qos)
        self.pub_info = create_publisher(CameraInfo, out['camera_info'], out_qos)
        self.pub_rollout = create_publisher(String, out['rollout_info'], out_qos)
        self.pub_scores = create_publisher(Float32MultiArray, out['plan_scores'], out_qos)
        self.pub_unc = create_publisher(Image, out['uncertainty'], out_qos)
        self.outputs = [self.pub_image, self.pub_depth, self.pub_mask, self.pub_info, self.pub_rollout,
                        self.pub_scores, self.pub_unc]

    def _create_inputs(self) -> None:
        p = self.p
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
        subs = self.inputs
        if p.camera_qos == 'auto':
            subs.append(self.create_timer(CAMERA_QOS_CHECK_S, self._match_camera_qos))
            self._match_camera_qos()
        if p.ee_pose_source == 'topic':
            subs.append(self.create_subscription(PoseStamped, p.ee_pose_topic, self.on_pose, sensor))
        subs.append(self.create_subscription(JointState, p.joint_state_topic, self.on_joints, sensor))
        plan_cls = {'float32_multiarray': Float32MultiArray, 'pose_array': PoseArray,
                    'joint_trajectory': JointTrajectory}[p.plan_type]
        subs.append(self.create_subscription(plan_cls, p.plan_topic, self.on_plan, 10))
        if needs_kinematics(p):    # latched topics: transient local, as their publishers offer them
            latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            if not p.robot_model:
                subs.append(self.create_subscription(String, p.robot_description_topic, self.on_robot_description,
                                                     latched))
            if needs_camera(p) and not p.camera_pose and TFMessage is not None:
                tf_qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                    durability=DurabilityPolicy.TRANSIENT_LOCAL)
                subs.append(self.create_subscription(TFMessage, p.tf_static_topic, self.on_static_transforms,
                                                     tf_qos))
        if p.mask_source == 'topic':
            subs.append(self.create_subscription(Image, p.mask_topic, self.on_mask, sensor))
        if p.candidates_topic:
            subs.append(self.create_subscription(Float32MultiArray, p.candidates_topic, self.on_candidates, 10))
        if p.trigger in ('timer', 'both'):
            subs.append(self.create_timer(1.0 / p.rate_hz, lambda: self.request('timer')))

    def _destroy_inputs(self) -> None:
        for entity in self.inputs:
            (self.destroy_timer if hasattr(entity, 'timer_period_ns') else self.destroy_subscription)(entity)
        for sub in self.camera_subs.values():
            if sub.handle is not None:
                self.destroy_subscription(sub.handle)
        self.inputs, self.camera_subs = [], {}

    def _create_diagnostics(self) -> None:
        """A plain publisher (not a lifecycle one): /diagnostics reports in every state."""
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(self.p.diagnostics_period_s, self.publish_diagnostics)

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
        """A refused input: counted under `bad input: <key>` and logged (throttled per key)."""
        self.bad[key] += 1
        self.recent_bad.add(key)
        self._log_throttled(key, text)

    def _log_throttled(self, key: str, text: str) -> None:
        now = time.monotonic()          # throttled per kind (rclpy throttles per call site: one kind hid others)
        if now - self.last_logged.get(key, -math.inf) >= self.p.log_throttle_s:
            self.last_logged[key] = now
            self.get_logger().warning(text)

    def _too_small(self, stream: str, src: tuple[int, int]) -> bool:
        """True (counted, logged) for a frame whose shorter side is below min_frame_size: it would be upsampled
        to the model input from next to nothing (a 1x1 frame), never predicted on."""
        if not too_small(src, self.p.min_frame_size):
            return False
        self._warn(f'{stream}: too small', f'{stream} frame of {src[0]}x{src[1]} is too small for the model input '
                   f'{self.size[0]}x{self.size[1]} (shorter side < min_frame_size {self.p.min_frame_size}): refused')
        return True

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
        if self._too_small('color', src):
            return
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
                if not self._too_small('depth', src):
                    self._add('depth', stamp_to_ns(msg.header.stamp), (None, src, msg))
                return
            depth, src = decode_depth(msg, self.size, self.p.depth_scale_m)
        except MessageFormatError as exc:
            return self._warn('depth: bad message', f'depth frame skipped: {exc}')
        if self._too_small('depth', src):
            return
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
        size = (intr.width, intr.height)
        if self.src_size is not None and size != self.src_size:
            return self._warn('camera_info: does not match the image',
                              f'camera_info is {size[0]}x{size[1]} but the colour frames are '
                              f'{self.src_size[0]}x{self.src_size[1]}: refused')
        if self._too_small('camera_info', size):
            return
        self.intrinsics[size] = intr
        masks = getattr(self.core, 'masks', None)
        if hasattr(masks, 'add_intrinsics'):    # mask_source kinematic projects with them
            masks.add_intrinsics(intr)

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
        masks = getattr(self.core, 'masks', None)
        if hasattr(masks, 'add_joint_state'):   # mask_source kinematic poses the arm with them
            masks.add_joint_state(stamp, list(msg.name), list(msg.position))
        if self.p.ee_pose_source == 'kinematic':
            self._pose_from_joints(msg, stamp)
        self._add('gripper', stamp, g)

    def _pose_from_joints(self, msg, stamp: int) -> None:
        """ee_pose_source kinematic: the EE pose of this joint state by forward kinematics of ee_link."""
        self.rates['ee_pose'].tick()
        if self.kin is None:
            return self._log_throttled('ee_pose: loading', 'EE pose by forward kinematics waits for the robot model')
        try:
            pose = self.kin.ee_pose(list(msg.name), list(msg.position))
            if not np.all(np.abs(pose[:3]) <= self.limits.max_position_m):
                raise MessageFormatError('position', f'forward kinematics puts {self.p.ee_link} beyond the '
                                         f'workspace bound of {self.limits.max_position_m:g} m')
        except MessageFormatError as exc:
            return self._warn(f'ee_pose: {_reason(exc)}', f'EE pose by forward kinematics skipped: {exc}')
        self._add('ee_pose', stamp, pose.astype(np.float32))

    def on_plan(self, msg) -> None:
        self.rates['plan'].tick()
        try:
            if self.p.plan_type == 'float32_multiarray':
                plan = plan_from_array(msg)
            elif self.p.plan_type == 'joint_trajectory':
                if self.kin is None or self.core is None:
                    raise MessageFormatError('robot_description', 'the robot model is not loaded yet')
                plan, joints = self.kin.plan_from_trajectory(msg, self.core.dt_s, self.p.horizon,
                                                             self.last_gripper, self.p.gripper_joint)
            else:
                plan = plan_from_pose_array(msg, self.last_gripper, self.limits.quat_norm_tol)
            plan = check_plan(plan, self.limits)
        except MessageFormatError as exc:
            return self._warn(f'plan: {_reason(exc)}', f'action plan ignored: {exc}')
        with self.lock:
            self.plan = TimedPlan(plan, self._now_ns(), joints if self.p.plan_type == 'joint_trajectory' else None)
        if self.p.trigger in ('plan', 'both'):
            self.request('plan')

    def on_candidates(self, msg) -> None:
        """Candidate plans to score: checked here (refusals counted by reason), then the one-slot score mailbox
        (a newer request replaces an unserved one: a flood is coalesced, never queued)."""
        self.rates['candidates'].tick()
        if self.core is None or self.facts is None:
            return self._log_throttled('candidates: loading', 'candidate plans ignored: the model is loading')
        try:
            if not self.facts.reward_head:
                raise CandidatesRefused('no reward head', f'the checkpoint {self.facts.name} has no reward head: '
                                        'plans cannot be scored')
            plans, label = candidates_from_array(msg, self.p.max_candidates, self.p.horizon)
            try:
                plans = np.stack([check_plan(plan, self.limits) for plan in plans])
            except MessageFormatError as exc:
                raise CandidatesRefused('out of range', str(exc)) from exc
        except CandidatesRefused as exc:
            return self._warn(f'candidate_plans: {exc.reason}', f'candidate plans refused: {exc}')
        with self.lock:
            if self.score_mailbox is not None:
                self.dropped['candidate plans coalesced (a newer request replaced them)'] += 1
                self.coalesced.tick()
            self.score_mailbox = (plans, label, self._now_ns())
            self.cv.notify()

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
        """Ask for a rollout: only the reason and the time go into the one-slot mailbox (a flood of plans costs
        one assignment each); the worker builds the request from the newest inputs when it is free."""
        if self.core is None:
            return
        now = self._now_ns()
        with self.lock:
            if self.mailbox is not None:
                self.dropped['coalesced (a newer request replaced it)'] += 1
                self.coalesced.tick()
            self.mailbox = (reason, now)
            self.cv.notify()

    def _start_worker(self) -> None:
        if self.worker is not None:    # stopped mid-rollout and not done yet (re-activated at once): let it end
            self.worker.join()         # bounded: a rollout ends, fails, or times out (rollout_timeout_s)
        self.stop.clear()
        self.worker = threading.Thread(target=self._serve, name='rodyn-worker', daemon=True)
        self.worker.start()

    def _stop_worker(self) -> None:
        self.stop.set()
        with self.cv:
            self.cv.notify_all()
            self.mailbox = None
        worker = self.worker
        if worker is not None:
            worker.join(timeout=5.0)
            if not worker.is_alive():
                self.worker = None

    def _next_request(self):
        """The mailbox's request built now from the newest history and plan, or None (counted why)."""
        with self.cv:
            self.cv.wait_for(lambda: self.mailbox is not None or self.score_mailbox is not None or self.stop.is_set(),
                             timeout=0.5)
            if self.stop.is_set():
                return None
            scoring, self.score_mailbox = self.score_mailbox, None   # a waiting planner first
            if scoring is None:
                asked, self.mailbox = self.mailbox, None
                if asked is None:
                    return None
            reason, asked_ns = ('candidates', scoring[2]) if scoring is not None else asked
            now = self._now_ns()
            if now - asked_ns > self.p.max_request_age_s * 1e9:
                self.dropped[TOO_OLD] += 1
                return None
            req = self.gate.request(now, self.history, self.plan if scoring is None else None, reason)
            if scoring is not None and not isinstance(req, Skip):
                return ScoreJob(req, scoring[0], scoring[1])
        if isinstance(req, Skip):
            self.dropped[req.reason] += 1
            if req.detail:
                ages = {k: self.rates[k].age() for k in SYNCED}
                detail = stale_detail(req.detail, ages, self.p.max_obs_age_s, dict(self.sync.dropped))
                self._log_throttled(f'skip: {req.reason}', detail)
            return None
        return req

    def _serve(self) -> None:
        while not self.stop.is_set():
            req = self._next_request()
            if req is None:
                continue
            if isinstance(req, ScoreJob):
                self._serve_scores(req)
                continue
            started = self._now_ns()
            try:
                for o in req.context:    # decode_on_demand: only the frames this request uses, once each
                    o.decode(self._decode_raw)
            except MessageFormatError:
                self.dropped['bad context frame'] += 1
                continue
            on_step = self._step_publisher(req) if self.p.stream_frames else None
            try:
                pred = self.core.predict(req.context, req.plan, on_step=on_step, future_masks=self._rendered(req))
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
                continue
            self.served.tick()

    def _serve_scores(self, job: ScoreJob) -> None:
        """Score the candidates, publish [K, 2] on plan_scores and a rollout_info record; with
        publish_best_plan, imagine the best one on the usual topics."""
        req, plans = job.request, job.plans
        started = self._now_ns()
        try:
            for o in req.context:
                o.decode(self._decode_raw)
            scores = self.core.score(req.context, plans)
        except MessageFormatError:
            self.dropped['bad context frame'] += 1
            return
        except Exception as exc:  # noqa: BLE001 - a failed scoring must not kill the node
            if self._shutting_down():
                return
            self.dropped['inference error'] += 1
            self.failures.fail(exc)
            self.get_logger().error(f'scoring candidate plans failed: {exc!r}',
                                    throttle_duration_sec=self.p.log_throttle_s)
            return
        self.failures.ok()
        k = len(plans)
        out = Float32MultiArray()
        out.layout.dim = [MultiArrayDimension(label=job.label or 'candidates', size=k, stride=2 * k),
                          MultiArrayDimension(label='return_spread', size=2, stride=2)]
        out.data = np.stack([scores.returns, scores.spread], 1).astype(np.float32).ravel().tolist()
        best = int(np.argmax(scores.returns))
        info = {'kind': 'plan_scores', 'request': job.label, 'candidates': k, 'horizon': int(plans.shape[1]),
                'samples': int(scores.rewards.shape[1]), 'returns': scores.returns.round(5).tolist(),
                'spread': scores.spread.round(5).tolist(), 'best': best, 'base_stamp_ns': scores.base_stamp,
                'context_age_s': round((started - req.context[-1].stamp) / 1e9, 6), 'latency_s': scores.latency_s,
                'seed': scores.seed}
        self.pub_scores.publish(out)
        self.pub_rollout.publish(String(data=json.dumps(info)))
        self.scored.tick()
        if self.p.publish_best_plan:
            best_req = Request(req.context, fit_horizon(plans[best], self.p.horizon), req.created_ns, req.frame_id,
                               'best plan')
            pred = self.core.predict(best_req.context, best_req.plan,
                                     on_step=self._step_publisher(best_req) if self.p.stream_frames else None)
            self._publish(pred, best_req, (started - req.context[-1].stamp) / 1e9)

    def _rendered(self, req: Request) -> np.ndarray | None:
        """future_masks rendered: the arm's masks at a joint-space plan's positions, for mask guidance (None:
        predicted masks, also while the model, the camera pose or camera_info are unknown)."""
        small = self._small_intrinsics(req)
        if self.p.future_masks != 'rendered' or req.future_joints is None or self.kin is None or small is None:
            return None
        return self.kin.future_masks(req.future_joints, small, req.frame_id)

    def _shutting_down(self) -> bool:
        """Ctrl-C shuts the context down at once (rclpy's signal handler), while this worker may be publishing."""
        return self.stop.is_set() or not self.context.ok()

    def _publish(self, pred, req: Request, context_age_s: float) -> None:
        """The finished rollout: its rollout_info, and its frames unless they were streamed step by step."""
        rollout_id = self.rollouts
        self.rollouts += 1
        streamed = self.p.stream_frames
        info = {'kind': 'rollout', 'rollout': rollout_id, 'base_stamp_ns': pred.base_stamp, 'stamps_ns': pred.stamps,
                'samples': int(pred.rgb.shape[0]), 'horizon': len(pred.stamps), 'trigger': req.reason,
                'order': ('step-major: step 1 of samples 0..N-1, then step 2 ...' if streamed else
                          'sample-major: sample 0 steps 1..H, then sample 1 ...'),
                'streamed': streamed, 'context_age_s': round(context_age_s, 6), 'latency_s': pred.latency_s,
                'frame_dt_s': self.core.dt_s, 'seed': pred.seed,
                'context_masks_valid': pred.context_masks_valid, 'future_masks': pred.future_masks}
        if pred.reward is not None:
            info['reward'] = pred.reward.round(4).tolist()
        if pred.rgb.shape[0] > 1:   # the samples' disagreement per step: depth std (m), mask pixels not unanimous
            spread = sample_spread(pred.depth)                                   # (H, h, w), NaN where invalid
            info['disagreement'] = {
                'depth_std_m': [round(float(np.nanmean(s)), 5) if np.isfinite(s).any() else None for s in spread],
                'mask_split_fraction': np.mean(pred.mask.min(0) != pred.mask.max(0), axis=(1, 2)).round(5).tolist()}
        self.pub_rollout.publish(String(data=json.dumps(info)))
        if streamed:
            return
        small = self._small_intrinsics(req)
        now = self._now_ns()
        for s in range(pred.rgb.shape[0]):
            for j, stamp in enumerate(pred.stamps):
                self._publish_frame(stamp, req, pred.rgb[s, j], pred.depth[s, j], pred.mask[s, j],
                                    small if s == 0 else None, now)
        for j, stamp in enumerate(pred.stamps):
            self._publish_uncertainty(stamp, req, pred.depth[:, j])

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
            self._publish_uncertainty(step.stamp, req, step.depth)
        return publish

    def _publish_uncertainty(self, stamp: int, req: Request, depth: np.ndarray) -> None:
        """samples > 1: the per-pixel standard deviation of depth over the samples (m; NaN where any sample has
        no depth) on future_uncertainty, stamped like the step's frames."""
        if depth.shape[0] < 2:
            return
        spread = sample_spread(depth)
        self.pub_unc.publish(numpy_to_image(spread, '32FC1', Image, make_header(Header, Time, stamp, req.frame_id)))

    def _small_intrinsics(self, req: Request):
        """The camera intrinsics at the predicted resolution (None before any camera_info)."""
        intr = self.intrinsics.get(req.context[-1].src_size)
        return intr.center_crop_resize(*self.size) if intr is not None else None

    def _publish_frame(self, stamp: int, req: Request, rgb, depth, mask, small, now: int) -> None:
        """One imagined frame on the image / depth / mask topics (and camera_info), stamped with the time it
        depicts; counted for 'frames in the future at publish'."""
        h = make_header(Header, Time, stamp, req.frame_id)
        if not self.first_frame_logged:   # before its publishes: a subscriber that stops the node on the first
            self.first_frame_logged = True  # frame must not race this line into a closed rosout
            self.get_logger().info(f'first imagined frame published {time.monotonic() - self.started:.1f} s after '
                                   'start')
        self.frames_published += 1
        self.frames_ahead += int(stamp > now)
        self.pub_image.publish(numpy_to_image(rgb, 'rgb8', Image, h))
        self.pub_depth.publish(numpy_to_image(depth, '32FC1', Image, h))
        self.pub_mask.publish(numpy_to_image(mask * np.uint8(255), 'mono8', Image, h))
        if small is not None:
            self.pub_info.publish(intrinsics_to_camera_info(small, CameraInfo, h))

    # -- health --------------------------------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        if self.core is None or self.state != 'active':
            health = state_health(self.state, self.phase, time.monotonic() - self.started, self.rates)
        else:
            health = self._serving_health()
        status = DiagnosticStatus(level=bytes([int(health.level)]), name='rodyn_predictor', message=health.message,
                                  hardware_id='rodyn',
                                  values=[KeyValue(key=k, value=v) for k, v in health.values.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)

    def _serving_health(self):
        p = self.p
        latest = self.history.latest
        plan_hz = self.rates['plan'].rate()
        flood = None
        if plan_hz > p.max_plan_rate_hz:
            flood = (f'plan flood: {plan_hz:.0f} Hz on {p.plan_topic} (max_plan_rate_hz {p.max_plan_rate_hz:g}), '
                     f'coalesced (the newest plan wins), {self.served.rate():.1f} rollouts/s served')
        health = assemble(HealthInputs(
            now_ns=self._now_ns(), latest_stamp_ns=None if latest is None else latest.stamp,
            max_obs_age_s=p.max_obs_age_s, rates=self.rates, latency=self.latency,
            mask_latency=self.core.masks.latency, rollouts=self.rollouts, has_camera_info=self._has_camera_info(),
            dropped=dict(self.dropped), sync_dropped=dict(self.sync.dropped), bad=dict(self.bad),
            clock_jumps=max(self.history.clock_jumps, self.sync.clock_jumps),
            camera_info_topic=self.topics['camera_info'], recent_bad=self.recent_bad.counts(),
            window_s=p.health_window_s, failures=self.failures,
            error_after_failures=p.error_after_failures, overload=flood))
        values = health.values
        values['state'] = self.state
        values['rollouts served (per s)'] = f'{self.served.rate():.2f}'
        values['requests coalesced (per s)'] = f'{self.coalesced.rate():.1f}'
        if self.p.candidates_topic:
            values['plans scored (per s)'] = f'{self.scored.rate():.2f}'
        values['camera QoS'] = ', '.join(f'{name} {sub.reliability}' for name, sub in self.camera_subs.items()) + (
            ' (auto)' if p.camera_qos == 'auto' else '')
        if self.kin is not None:
            values['robot model'] = self.kin.status()
        runner = self.core.runner
        if isinstance(runner, ProcessRunner):   # a child that died is replaced by the next request: count it
            values['inference process'] = f'pid {runner.info.get("pid")}, {runner.restarts} restart(s)'
        if self.frames_published:   # imagined frames stamped later than the node clock when published
            values['frames in the future at publish'] = (
                f'{100.0 * self.frames_ahead / self.frames_published:.1f}% of {self.frames_published}')
        return health

    def _has_camera_info(self) -> bool:
        """A camera_info of the colour frames' size is known (any, before the first colour frame)."""
        return self.src_size in self.intrinsics if self.src_size is not None else bool(self.intrinsics)

    def shutdown(self) -> None:
        self._stop_worker()
        self._unload()


class PredictorNode(PredictorWiring, Node):
    """The predictor as a plain node: topics at once, the model loading behind them (`ready` completes, or
    fails with the start-up error, when it is loaded)."""

    def __init__(self, early: EarlyChild | None = None, **kwargs: Any):
        super().__init__('rodyn_predictor', automatically_declare_parameters_from_overrides=True, **kwargs)
        self.early = early
        self.p = declare_typed(self, PredictorParams, 'predictor.yaml')
        self._init_state()
        self._spawn_runner()          # first: the child imports torch while the topics are made
        self._create_outputs(self.create_publisher)
        self._create_diagnostics()
        self._create_inputs()
        self.ready = Future()
        self.state = 'loading'
        threading.Thread(target=self._load_then_serve, name='rodyn-loader', daemon=True).start()

    def _load_then_serve(self) -> None:
        try:
            self._load()
        except Exception as exc:  # noqa: BLE001 - main reports it (start-up errors in one line) and exits
            self.ready.set_exception(exc)
            return
        self.state = 'active'
        self._start_worker()
        self.get_logger().info(self._ready_line())
        self.ready.set_result(self.model_info)


def _logged(transition):
    """A lifecycle callback whose exception is logged with its traceback (rclpy turns it into ERROR without a
    word), then answered with ERROR."""
    def run(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            return transition(self, state)
        except Exception:  # noqa: BLE001 - reported here, rclpy only sees ERROR
            self.get_logger().error(f'{transition.__name__} failed:\n{traceback.format_exc()}')
            return TransitionCallbackReturn.ERROR
    run.__name__ = transition.__name__
    return run


class ManagedPredictorNode(PredictorWiring, LifecycleNode):
    """`lifecycle: true`: a managed node (lifecycle_msgs services). configure loads the model and masks,
    activate subscribes and serves, deactivate stops serving (the model stays loaded), cleanup unloads,
    shutdown stops everything. /diagnostics reports the state throughout."""

    def __init__(self, early: EarlyChild | None = None, **kwargs: Any):
        super().__init__('rodyn_predictor', automatically_declare_parameters_from_overrides=True, **kwargs)
        self.early = early
        self.p = declare_typed(self, PredictorParams, 'predictor.yaml')
        self._init_state()
        self.state, self.phase = 'unconfigured', 'waiting for configure (loads the model)'
        self._create_diagnostics()
        self.get_logger().info('unconfigured (lifecycle node): configure loads the model, activate serves')

    @_logged
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.state, self.started = 'configuring', time.monotonic()
        loaded = threading.Event()      # the executor is busy with this transition: diagnostics from a thread
        ticker = threading.Thread(target=self._diagnostics_until, args=(loaded,), daemon=True)
        ticker.start()
        try:
            self._spawn_runner()
            self._load()
        except STARTUP_ERRORS as exc:
            self.get_logger().error(f'configure failed: {exc}')
            self._unload()
            self.state, self.phase = 'unconfigured', f'configure failed: {exc}'[:300]
            return TransitionCallbackReturn.FAILURE
        finally:
            loaded.set()
            ticker.join()
        self._create_outputs(self.create_lifecycle_publisher)
        self.state, self.phase = 'inactive', 'configured: model loaded, not serving (activate to serve)'
        self.get_logger().info(f'configured in {time.monotonic() - self.started:.1f} s: {self.model_info}')
        return super().on_configure(state)

    @_logged
    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_activate(state)          # enables the lifecycle publishers
        self._create_inputs()
        self._start_worker()
        self.state = 'active'
        self.get_logger().info('active: ' + self._ready_line())
        return ret

    @_logged
    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_serving()
        self.state, self.phase = 'inactive', 'deactivated: model loaded, not serving (activate to serve)'
        self.get_logger().info('inactive: not serving, the model stays loaded')
        return super().on_deactivate(state)

    @_logged
    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.state, self.phase = 'unconfigured', 'cleaned up: model unloaded (configure to load it)'
        self.get_logger().info('unconfigured: model unloaded')
        return super().on_cleanup(state)

    @_logged
    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_serving()
        self._release()
        self.state, self.phase = 'finalized', 'shut down'
        return TransitionCallbackReturn.SUCCESS

    def _diagnostics_until(self, done: threading.Event) -> None:
        while not done.wait(self.p.diagnostics_period_s):
            self.publish_diagnostics()

    def _stop_serving(self) -> None:
        self._destroy_inputs()
        self._stop_worker()
        with self.lock:
            self.history.clear()     # the inputs of before a pause are stale after it
        self.sync.reset()

    def _release(self) -> None:
        for pub in self.outputs:
            self.destroy_lifecycle_publisher(pub)
        self.outputs = []
        self._unload()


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


def wants_lifecycle() -> bool:
    """The `lifecycle` parameter (it decides the node's class): read through a short-lived node of the same
    name, so -p, --params-file and node-specific blocks apply as to the real one. Raises ParamError."""
    probe = Node('rodyn_predictor', automatically_declare_parameters_from_overrides=True,
                 start_parameter_services=False, enable_rosout=False)
    try:
        return declare_typed(probe, PredictorParams, 'predictor.yaml').lifecycle
    finally:
        probe.destroy_node()


def main(args: list[str] | None = None, early: EarlyChild | None = None) -> int:
    """args: the whole command line, program name first (default sys.argv), as for rclpy.init. early: an
    inference process already started (`launch_predictor`, the executable), else one is started here."""
    with orderly_sigint():   # the first Ctrl-C is rclpy's shutdown alone, not a KeyboardInterrupt mid-call
        return serve(args, early)


def serve(args: list[str] | None, early: EarlyChild | None) -> int:
    argv = sys.argv if args is None else args
    try:
        build_parser().parse_args(remove_ros_args(argv)[1:])   # --help / a stray argument: exits here
    except SystemExit:
        if early is not None:
            early.close()
        raise
    early = early or EarlyChild()   # imports torch meanwhile; given its spec by the node (closed if not used)
    rclpy.init(args=argv)
    node = None
    try:
        if wants_lifecycle():
            node = ManagedPredictorNode(early=early)
            # one thread: (de)activation destroys subscriptions, which another executor thread could be
            # adding to its wait set at that moment (rclpy raises InvalidHandle there and the executor dies)
            rclpy.spin(node)
        else:
            node = PredictorNode(early=early)
            rclpy.spin_until_future_complete(node, node.ready)   # serving while it loads; a failure ends here
            if node.ready.exception() is not None:
                raise node.ready.exception()
            rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:
        if node is not None and not rclpy.ok():   # raised by a callback as Ctrl-C closed the context: shutdown
            return 0
        if isinstance(exc, STARTUP_ERRORS):
            print(f'rodyn predictor: cannot start: {exc}', flush=True)
            return 2
        raise
    finally:
        if node is not None:
            try:
                node.shutdown()
            except KeyboardInterrupt:   # a second Ctrl-C while the worker finishes: stop waiting, still close
                node._unload()
            node.destroy_node()
        early.close()           # a no-op once a node took it
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
