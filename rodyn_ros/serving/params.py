"""Typed parameters of the predictor and the player, validated once: unknown names, wrong types, values out of
range or not among the choices are `ParamError`s that say what was expected and what was seen.

Each field carries its description and range / choices; the nodes generate their ROS parameter descriptors
from them (`rodyn_ros.nodes.params`). Defaults here equal config/predictor.yaml and config/player.yaml (the
files the nodes load; a test keeps them equal), and default topic names come from `rodyn_ros.conventions`.
"""
from __future__ import annotations

import dataclasses
import difflib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

from .. import conventions as C
from .masks import SOURCES

# The predictor's outputs are the conventions' topics under `output_prefix` (default: their common namespace).
OUTPUT_PREFIX = C.OUTPUT_CAMERA_INFO_TOPIC.rsplit('/', 1)[0]                          # '/rodyn'
PLAN_TYPES = ('float32_multiarray', 'pose_array', 'joint_trajectory')
ACTION_SPACES = {'ee_pose_gripper': ['x', 'y', 'z', 'qx', 'qy', 'qz', 'qw', 'gripper']}
T = TypeVar('T')


class ParamError(ValueError):
    """A parameter value that cannot be used (unknown name, wrong type, out of range, not a choice)."""


@dataclass(frozen=True)
class ParamSpec:
    name: str
    type: type            # str | int | float | bool
    default: Any
    description: str
    range: tuple[float, float] | None = None      # inclusive
    choices: tuple[str, ...] | None = None


def param(default: Any, description: str, *, range: tuple[float, float] | None = None,  # noqa: A002
          choices: tuple[str, ...] | None = None) -> Any:
    """A dataclass field with the metadata a parameter needs."""
    return field(default=default, metadata={'description': description, 'range': range, 'choices': choices})


def specs(cls: type) -> list[ParamSpec]:
    hints = typing.get_type_hints(cls)
    return [ParamSpec(f.name, hints[f.name], f.default, f.metadata['description'], f.metadata['range'],
                      f.metadata['choices']) for f in dataclasses.fields(cls)]


_TYPE_NAMES = {str: 'a string', int: 'an integer', float: 'a number', bool: 'true or false'}


def _coerce(spec: ParamSpec, value: Any) -> Any:
    t = spec.type
    if t is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)          # `-p rate_hz:=4` arrives as an integer
    if not isinstance(value, t) or (t is int and isinstance(value, bool)):
        raise ParamError(f'parameter {spec.name}: expected {_TYPE_NAMES[t]} ({spec.description}), got '
                         f'{value!r} ({type(value).__name__})')
    if spec.choices is not None and value not in spec.choices:
        raise ParamError(f'parameter {spec.name}={value!r}: expected one of {list(spec.choices)}')
    if spec.range is not None:
        lo, hi = spec.range
        if not lo <= value <= hi:
            raise ParamError(f'parameter {spec.name}={value!r} is out of range: expected {lo:g} <= {spec.name} '
                             f'<= {hi:g} ({spec.description})')
    return value


def validate(cls: type[T], values: Mapping[str, Any], source: str = 'parameters') -> T:
    """`cls` built from `values` (missing names keep their defaults); one ParamError lists every problem."""
    by_name = {s.name: s for s in specs(cls)}
    errors, good = [], {}
    unknown = sorted(set(values) - set(by_name))
    if unknown:
        hints = []
        for name in unknown:
            close = difflib.get_close_matches(name, list(by_name), n=1)
            hints.append(f'{name!r}' + (f' (did you mean {close[0]!r}?)' if close else ''))
        errors.append(f'unknown {source}: {", ".join(hints)} (known: {", ".join(by_name)})')
    for name, v in values.items():
        if name in by_name:
            try:
                good[name] = _coerce(by_name[name], v)
            except ParamError as exc:
                errors.append(str(exc))
    if errors:
        raise ParamError('; '.join(errors))
    return cls(**good)


def from_ros_yaml(cls: type[T], data: Mapping[str, Any], path: str = 'YAML') -> T:
    """Validate the `/**: ros__parameters:` block of a parameters file."""
    try:
        block = data['/**']['ros__parameters']
    except (KeyError, TypeError):
        raise ParamError(f'{path}: expected a `/**: ros__parameters:` block') from None
    return validate(cls, block, f'parameters in {path}')


def output_topics(prefix: str) -> dict[str, str]:
    """image / depth / mask / camera_info / rollout_info topics under `prefix`."""
    defaults = {**C.FUTURE_TOPICS, 'camera_info': C.OUTPUT_CAMERA_INFO_TOPIC, 'rollout_info': C.ROLLOUT_INFO_TOPIC,
                'plan_scores': C.PLAN_SCORES_TOPIC, 'uncertainty': C.UNCERTAINTY_TOPIC}
    prefix = prefix.rstrip('/')
    return {k: prefix + t[len(OUTPUT_PREFIX):] for k, t in defaults.items()}


def as_dict(params: Any) -> dict[str, Any]:
    return {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}


# -- the predictor ------------------------------------------------------------------------------------------
IMAGE_TYPES = ('image', 'compressed')
CAMERA_QOS = ('auto', 'sensor_data', 'reliable')


@dataclass(frozen=True)
class PredictorParams:
    color_topic: str = param(C.COLOR_TOPIC, 'colour image topic')
    color_type: str = param('image', 'image (sensor_msgs/Image) | compressed (CompressedImage)', choices=IMAGE_TYPES)
    depth_topic: str = param(C.DEPTH_TOPIC, 'depth aligned to colour (16UC1 mm or 32FC1 m)')
    depth_type: str = param('image', 'image | compressed (compressedDepth)', choices=IMAGE_TYPES)
    camera_qos: str = param('auto', 'QoS of the colour / depth / camera_info subscriptions: auto (reliable while '
                            'every publisher of the topic is, else best effort; re-checked every second) | '
                            'sensor_data (best effort, matches any publisher) | reliable (no frame lost in '
                            'transport; only matches reliable publishers)', choices=CAMERA_QOS)
    camera_info_topic: str = param(C.CAMERA_INFO_TOPIC, 'CameraInfo of the colour stream')
    ee_pose_topic: str = param(C.EE_POSE_TOPIC, 'end-effector pose (geometry_msgs/PoseStamped)')
    joint_state_topic: str = param(C.JOINT_STATE_TOPIC, 'JointState carrying the gripper joint')
    gripper_joint: str = param(C.GRIPPER_JOINT, 'name of the gripper joint in the JointState')
    plan_topic: str = param(C.ACTION_PLAN_TOPIC, 'action plan topic')
    plan_type: str = param('float32_multiarray', 'float32_multiarray ([H, 8]) | pose_array | joint_trajectory '
                           '(trajectory_msgs/JointTrajectory: joint positions at time_from_start (j + 1) / rate of '
                           'future frame j, to EE poses by forward kinematics of ee_link)',
                           choices=PLAN_TYPES)
    mask_topic: str = param(C.ROBOT_MASK_TOPIC, 'robot mask topic (mono8), for mask_source topic')
    candidates_topic: str = param(C.CANDIDATE_PLANS_TOPIC, 'candidate plans to score (Float32MultiArray [K, H, 8]); '
                                  "answers on <output_prefix>/plan_scores ([K, 2]: return, spread); '' = off")
    max_candidates: int = param(16, 'candidate plans per request at most (more: refused, counted)', range=(1, 1024))
    publish_best_plan: bool = param(False, "after scoring, imagine the best candidate's frames on the usual "
                                    'output topics (one more rollout)')
    output_prefix: str = param(OUTPUT_PREFIX, 'namespace of the imagined streams')
    checkpoint: str = param('', "world-model checkpoint prefix ('' = bundled default)")
    mask_checkpoint: str = param('', "MaskNet checkpoint prefix ('' = bundled default)")
    mask_source: str = param('learned', 'learned | topic | kinematic | none', choices=SOURCES)
    robot_model: str = param('', "URDF or MJCF file of the arm ('' = the URDF on robot_description_topic); for "
                             'mask_source kinematic, ee_pose_source kinematic and plan_type joint_trajectory')
    robot_description_topic: str = param(C.ROBOT_DESCRIPTION_TOPIC, 'std_msgs/String URDF (transient local, as '
                                         'robot_state_publisher publishes it), read where robot_model is empty')
    robot_package_path: str = param('', "':'-separated folders holding ROS packages, searched first for package:// "
                                    'meshes (then $AMENT_PREFIX_PATH share/ folders and $ROS_PACKAGE_PATH)')
    robot_mesh_dir: str = param('', "URDF mesh folder ('' = meshes/ beside or above the URDF, else its folder)")
    robot_geometry: str = param('visual', "URDF geometry that makes the mask: visual | collision (each link's "
                                'collision geometry: lighter meshes, or visual meshes not installed)',
                                choices=('visual', 'collision'))
    robot_root_body: str = param('', "body whose subtree is the robot ('' = every body of the model)")
    joint_name_map: str = param('', "JointState name -> model joint, 'state:model, ...' ('' = same names)")
    camera_pose: str = param('', "'x y z qx qy qz qw': camera optical frame in the robot model's root frame ('' = "
                             'from tf_static_topic, where tf2_msgs is installed)')
    tf_static_topic: str = param(C.TF_STATIC_TOPIC, 'tf2_msgs/TFMessage static transforms: the chain from the '
                                 "model's root link to the camera frame (camera_pose '')")
    camera_frame: str = param('', "camera optical frame for the /tf_static lookup ('' = the colour images' "
                              'header.frame_id)')
    ee_pose_source: str = param('topic', 'topic (ee_pose_topic) | kinematic (forward kinematics of ee_link from the '
                                'joint states; no ee_pose topic needed)', choices=('topic', 'kinematic'))
    ee_link: str = param('', 'link of the robot model that is the end effector (ee_pose_source kinematic, plan_type '
                         'joint_trajectory)')
    future_masks: str = param('predicted', 'mask guidance of the imagined frames: predicted (the model\'s own '
                              'masks) | rendered (the arm\'s model posed at a joint_trajectory plan\'s positions; '
                              'other plans stay predicted)', choices=('predicted', 'rendered'))
    mask_occlusion_m: float = param(0.03, 'kinematic mask: drop robot pixels the observed depth puts this much '
                                    'nearer (something in front of the arm); 0 = off', range=(0.0, 10.0))
    device: str = param('cpu', 'cpu | cuda', choices=('cpu', 'cuda'))
    torch_threads: int = param(1, 'intra-op threads of the model, 0 = torch default', range=(0, 256))
    decode_on_demand: bool = param(False, 'keep raw colour / depth Images in the history (header checked in the '
                                   'callback) and decode only the frames a request uses, in the worker')
    stream_frames: bool = param(True, 'publish each step\'s imagined frames as soon as that step is imagined '
                                '(step-major order, rollout_info after the last frame); false: the whole rollout at '
                                'once after rollout_info (sample-major)')
    inference_process: bool = param(True, 'run the world model in a child process of its own (no interpreter '
                                    'lock shared with the callbacks; serving/inference_process.py)')
    inference_nice: int = param(10, 'inference_process: niceness added to the child process (> 0: the callbacks '
                                'get the CPU first when frames arrive; the rollout takes what is left)',
                                range=(0, 19))
    compiled_decode: bool = param(False, 'compile the single-token decode step at start (rodyn_ros.model.'
                                  'fast_decode: ~1.3-1.5x faster rollouts, 15-45 s of compile at start, needs a '
                                  'C++ compiler; falls back to eager if compiling fails)')
    decode_passes: int = param(-1, 'tokens of a frame decoded in this many parallel passes (checkpoints trained '
                               'with parallel_decoding); 0 = token by token; -1 = auto (1 pass where the '
                               'checkpoint has parallel decoding, else token by token)', range=(-1, 1024))
    resolution: int = param(64, 'expected model resolution (checked at start-up)', range=(8, 1024))
    action_space: str = param('ee_pose_gripper', 'expected action space (checked at start-up)',
                              choices=tuple(ACTION_SPACES))
    horizon: int = param(8, "imagined frames per rollout (at most the checkpoint's max_future_frames)",
                         range=(1, 64))
    samples: int = param(1, 'rollouts per request', range=(1, 64))
    temperature: float = param(1.0, 'sampling temperature, 0 = greedy', range=(0.0, 10.0))
    top_k: int = param(100, 'top-k sampling, 0 = off', range=(0, 100000))
    seed: int = param(0, 'sampling seed', range=(0, 2 ** 31 - 1))
    rate_hz: float = param(2.0, 'timer-triggered rollouts per second (trigger timer / both)', range=(0.01, 100.0))
    trigger: str = param('both', 'timer | plan | both', choices=('timer', 'plan', 'both'))
    no_plan: str = param('hold', 'hold | skip when no fresh plan is known', choices=('hold', 'skip'))
    sync_tolerance_s: float = param(0.02, 'colour <-> depth / mask stamp tolerance (s)', range=(0.0, 1.0))
    state_tolerance_s: float = param(0.05, 'colour <-> pose / joint stamp tolerance (s)', range=(0.0, 1.0))
    sync_max_wait_s: float = param(0.2, 'max wait for synchronization partners (s)', range=(0.0, 5.0))
    max_obs_age_s: float = param(1.0, 'newest observation older than this: stale (s)', range=(0.0, 60.0))
    max_plan_age_s: float = param(2.0, 'older plans are ignored (s)', range=(0.0, 60.0))
    max_request_age_s: float = param(1.0, 'older queued requests are dropped (s)', range=(0.0, 60.0))
    clock_jump_s: float = param(0.5, 'a stamp going back this much resets the history (s)', range=(0.0, 60.0))
    depth_scale_m: float = param(0.001, 'metres per 16UC1 unit', range=(1e-6, 1.0))
    max_position_m: float = param(10.0, 'workspace bound: |x|, |y|, |z| of EE poses and plans (m); beyond: rejected',
                                  range=(0.01, 1e4))
    quat_norm_tol: float = param(0.01, 'quaternions with | |q| - 1 | within this are normalized, others rejected',
                                 range=(1e-6, 0.5))
    max_abs_gripper: float = param(1000.0, '|gripper| of joint states and plans; beyond: rejected',
                                   range=(1e-3, 1e6))
    max_depth_m: float = param(20.0, 'depth pixels outside [0, this] (m) are made invalid (NaN)', range=(0.1, 1e3))
    max_future_stamp_s: float = param(1.0, 'inputs stamped further ahead of the node clock are rejected (s)',
                                      range=(0.0, 3600.0))
    health_window_s: float = param(10.0, 'bad inputs within this window make /diagnostics WARN (s)',
                                   range=(0.1, 3600.0))
    error_after_failures: int = param(3, '/diagnostics goes ERROR after this many failed rollouts in a row',
                                      range=(1, 10000))
    diagnostics_period_s: float = param(1.0, 'period of /diagnostics (s)', range=(0.05, 60.0))
    log_throttle_s: float = param(5.0, 'minimum interval between repeated warnings (s)', range=(0.0, 600.0))
    min_frame_size: int = param(32, 'colour / depth / camera_info whose shorter side is below this (pixels) are '
                                'refused (upsampled to the model input from next to nothing)', range=(1, 100000))
    max_plan_rate_hz: float = param(100.0, 'plans arriving faster than this are a flood: /diagnostics WARN with '
                                    'the rate (they are coalesced either way: the newest plan wins)',
                                    range=(0.1, 1e6))
    lifecycle: bool = param(False, 'a managed (lifecycle) node: configure loads the model, activate serves, '
                            'deactivate pauses, cleanup unloads (rclpy lifecycle services)')


# -- the player ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlayerParams:
    episode: int = param(-1, 'clip-store episode to play (-1: episode 0 of a .zarr source; a bag plays as is)',
                         range=(-1, 10 ** 9))
    rate: float = param(1.0, 'playback speed factor (1 = real time)', range=(0.01, 100.0))
    loop: bool = param(False, 'play the source again and again until stopped')
    restamp: bool = param(True, 'shift header stamps to now (false: recorded stamps, stale for the predictor)')
    start_delay_s: float = param(1.0, 'seconds to wait for subscribers before the first play (a loop restarts at '
                                 'once)', range=(0.0, 60.0))
    wait_for_subscribers: int = param(0, 'then wait until every image topic and the plan topic have this many '
                                         'matched subscriptions (0: do not wait)', range=(0, 1000))
    topics: str = param('', "bag topics to play, comma or space separated ('' = all)")
    plan_topic: str = param(C.ACTION_PLAN_TOPIC, 'where the plans go (std_msgs/Float32MultiArray [H, 8])')
    plan_horizon: int = param(8, 'actions per plan (0: publish no plan)', range=(0, 1000))
    plan_dt_s: float = param(0.05, 'seconds between plan steps (the model rate)', range=(0.001, 10.0))
    color_topic: str = param(C.COLOR_TOPIC, 'colour topic (clip-store episodes)')
    depth_topic: str = param(C.DEPTH_TOPIC, 'depth topic (clip-store episodes)')
    camera_info_topic: str = param(C.CAMERA_INFO_TOPIC, 'camera_info topic (clip-store episodes)')
    ee_pose_topic: str = param(C.EE_POSE_TOPIC, 'EE pose topic (read from bags for plans, published for episodes)')
    joint_state_topic: str = param(C.JOINT_STATE_TOPIC, 'joint state topic (bags: plans; episodes: published)')
    gripper_joint: str = param(C.GRIPPER_JOINT, 'name of the gripper joint in the JointState')

    @property
    def topic_list(self) -> list[str]:
        return [t for t in self.topics.replace(',', ' ').split() if t]
