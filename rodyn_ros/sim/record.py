"""One scripted Meta-World demonstration -> one clip-store episode (and, optionally, a rosbag2).

The policy acts at every 12.5 ms control step; frames are kept every `stride` steps (`rate_hz`). Frame
t's extra keys follow the RL convention: `mw_action[t]` is the mean 4-D Meta-World action applied between
frame t and t+1, `reward[t]` the summed reward over those steps, `success[t]` whether the task is solved at
frame t; the last frame gets a zero action and reward.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path

import numpy as np

from ..data.actions import continuous_quaternions, make_actions
from ..data.clip_store import EpisodeData
from ..robot.urdf_export import export_urdf, link_transforms, robot_links
from .camera import CameraConfig, rotation_to_quat_xyzw
from .scene import SIM_DT_S, TASK_FAMILIES, SceneRenderer, make_env, make_policy, sync_kinematics

START_NS = 1_700_000_000 * 1_000_000_000
ROBOT_ROOT = 'base'                        # the Sawyer's root body: its subtree is the robot (scene._body_sets)
DESCRIPTION_PACKAGE = 'sawyer_description'
# the arm's joints as its joint states name them: 7 revolute, then the two slide fingers
ARM_JOINTS = tuple(f'right_j{i}' for i in range(7)) + ('r_close', 'l_close')


@dataclass
class BagConfig:
    width: int = 320               # D435i colour mode 320x240 (4:3)
    height: int = 240
    camera_rate_hz: float = 40.0   # must divide the 80 Hz control rate
    plan_horizon: int = 8          # poses in each /arm_target_trajectory message (at the dataset rate)
    with_masks: bool = False       # also write /rodyn/robot_mask (a real robot has no such topic)
    compress: bool = True          # zstd-compressed mcap chunks


@dataclass
class BranchConfig:
    """Same-state contrasts for a planner's scorer: from real states along each scripted episode, several random
    candidate plans, each recorded as its own short clip (the states' context frames, then the candidate's)."""
    candidates: int = 0            # candidate plans per branch point; 0: plain demonstrations
    points: int = 4                # branch points per layout: frames context - 1, + every, + 2 every, ...
    every: int = 3                 # frames between branch points along the scripted episode
    context: int = 2               # scripted frames kept before the branch (the world model's context frames)
    frames: int = 8                # frames of each candidate plan (a planner's horizon)
    std: float = 0.6               # Gaussian std of a candidate's 4-D action per frame (then clipped to [-1, 1])

    def __post_init__(self) -> None:
        if not (0 <= self.candidates <= 1000 and 1 <= self.points <= 100 and 1 <= self.every <= 100
                and 1 <= self.context <= 32 and 1 <= self.frames <= 64):
            raise ValueError('branch needs 0 <= candidates <= 1000, 1 <= points, every <= 100, 1 <= context <= 32, '
                             f'1 <= frames <= 64, got {self}')
        if not (math.isfinite(self.std) and 0.0 < self.std <= 2.0):
            raise ValueError(f'branch.std must be in (0, 2] (action units), got {self.std}')

    def point_frame(self, p: int) -> int:
        """The newest context frame of branch point p: the last frame the scripted policy reaches."""
        return self.context - 1 + p * self.every


@dataclass
class SimConfig:
    tasks: list[str] = field(default_factory=lambda: ['push', 'pick-place', 'hammer', 'drawer-open'])
    families: dict[str, list[str]] = field(default_factory=lambda: {k: list(v) for k, v in TASK_FAMILIES.items()})
    keep_unsolved: bool = True     # False: episodes the scripted policy does not solve are left out of the store
    sync_reset_kinematics: bool = False   # True: frame 0 shows the bodies where reset put them (scene.sync_kinematics)
    episodes: int = 10
    val_episodes: int = 2
    seed: int = 0
    resolution: int = 64
    rate_hz: float = 20.0
    max_steps: int = 200
    tail_steps: int = 40
    action_noise: float = 0.0      # std of Gaussian noise on the scripted 4-D action (see config/sim.yaml)
    camera: CameraConfig = field(default_factory=CameraConfig)
    max_depth_m: float = 10.0
    bag: BagConfig = field(default_factory=BagConfig)
    branch: BranchConfig = field(default_factory=BranchConfig)
    chunk_frames: int = 16
    workers: int = 2

    def __post_init__(self) -> None:
        for name, rate in (('rate_hz', self.rate_hz), ('bag.camera_rate_hz', self.bag.camera_rate_hz)):
            if not 0 < rate <= 1 / SIM_DT_S or abs(1 / (rate * SIM_DT_S) - round(1 / (rate * SIM_DT_S))) > 1e-6:
                raise ValueError(f'{name}={rate} must divide the 80 Hz control rate (80, 40, 20, 16, 10, 8, ...)')
        if not 0 <= self.seed < 2 ** 31:
            raise ValueError(f'seed must be in [0, 2**31), got {self.seed}')
        if not 1 <= self.max_steps <= 500:
            raise ValueError(f'max_steps must be in [1, 500] (Meta-World max_path_length), got {self.max_steps}')
        if self.episodes < 0 or self.val_episodes < 0:
            raise ValueError(f'episodes and val_episodes must be >= 0, got {self.episodes} and {self.val_episodes}')
        if self.episodes + self.val_episodes == 0:
            raise ValueError('need at least one episode')
        if self.episodes >= 100_000 or self.val_episodes >= 100_000:
            raise ValueError('at most 99999 episodes per task and split')
        for name, sels in self.families.items():
            if not isinstance(sels, list) or not all(isinstance(x, str) for x in sels):
                raise ValueError(f'families.{name} must be a list of task selectors, got {sels!r}')
        if not (math.isfinite(self.action_noise) and 0.0 <= self.action_noise <= 2.0):
            raise ValueError(f'action_noise must be in [0, 2] (a std in action units), got {self.action_noise}')
        last = self.branch.point_frame(self.branch.points - 1) + self.branch.frames
        if self.branch.candidates and last * self.stride > self.max_steps:
            raise ValueError(f'branch: the last candidate ends at frame {last}, past max_steps ({self.max_steps} '
                             f'control steps = {self.max_steps // self.stride} frames)')
        if not 8 <= self.resolution <= 2048:   # MuJoCo's offscreen buffer; beyond it rendering fails obscurely
            raise ValueError(f'resolution must be in 8..2048, got {self.resolution}')

    @property
    def stride(self) -> int:
        return round(1 / (self.rate_hz * SIM_DT_S))


@dataclass(frozen=True)
class EpisodeSpec:
    task: str
    index: int      # within (task, split)
    split: str      # train | val
    branch: tuple[int, int] | None = None   # (point, candidate) of a branch clip (SimConfig.branch); None: a demo

    def seed(self, base_seed: int) -> int:
        """Training seeds are even, validation seeds odd: the two never share an object layout."""
        return 2 * (base_seed * 100_000 + self.index) + (self.split == 'val')


def episode_uid(task: str, seed: int, action_noise: float = 0.0, branch: tuple[int, int] | None = None,
                branch_std: float = 0.0) -> str:
    """A recorded episode's id in its store; noisy-action episodes of a layout are other episodes than its demo,
    and so is each branch clip (point, candidate, the candidates' std)."""
    uid = f'metaworld:{task}:{seed}' + (f':noise{action_noise:g}' if action_noise > 0 else '')
    return uid + (f':branch{branch[0]}.{branch[1]}s{branch_std:g}' if branch is not None else '')


def spec_uid(spec: EpisodeSpec, cfg: SimConfig) -> str:
    return episode_uid(spec.task, spec.seed(cfg.seed), cfg.action_noise, spec.branch, cfg.branch.std)


@dataclass
class Recording:
    episode: EpisodeData
    bag_samples: dict | None   # high-rate samples for the bag writer


def record_episode(spec: EpisodeSpec, cfg: SimConfig, with_bag: bool = False,
                   description_dir: str | Path | None = None) -> Recording:
    """One episode of the scripted policy; or, for a branch spec, the policy up to the branch point's frame, then
    the candidate's random plan, keeping only the branch's context frames and the candidate's frames."""
    if spec.branch is not None and with_bag:
        raise ValueError('branch clips are not recorded as bags (they are a few frames of a planner\'s candidate)')
    seed = spec.seed(cfg.seed)
    env = make_env(spec.task, seed)
    policy = make_policy(spec.task)
    obs, _ = env.reset()
    if cfg.sync_reset_kinematics:
        sync_kinematics(env)
    res = cfg.resolution
    renderer = SceneRenderer(env, res, res, cfg.camera, cfg.max_depth_m)
    bag_renderer = (SceneRenderer(env, cfg.bag.width, cfg.bag.height, cfg.camera, cfg.max_depth_m)
                    if with_bag else None)
    bag_stride = round(1 / (cfg.bag.camera_rate_hz * SIM_DT_S))
    joint_names = list(ARM_JOINTS)
    links = robot_links(env.model, ROBOT_ROOT) if with_bag else None
    frames, steps, poses, grippers, success = [], [], [], [], []
    mw_action, reward = [], []
    bag = {'frames': [], 'frame_steps': [], 'state_steps': [], 'ee': [], 'gripper': [], 'joints': [],
           'link_tf': []} if with_bag else None

    def ee_state():
        hand = env.data.body('hand')
        q = np.asarray(hand.xquat, dtype=np.float64)          # MuJoCo: w, x, y, z
        return np.r_[np.asarray(hand.xpos, dtype=np.float64), q[1:], q[:1]], float(obs[3])

    # a branch: frames before `first` are simulated, not kept; from frame `at` on the candidate plan acts
    if spec.branch is not None:
        p, c = spec.branch
        at = cfg.branch.point_frame(p)
        first, last = at - cfg.branch.context + 1, at + cfg.branch.frames
        candidate = np.clip(np.random.default_rng([seed, 104729, p, c]).normal(0.0, cfg.branch.std,
                                                                                (cfg.branch.frames, 4)), -1, 1)
    else:
        at = first = last = None

    def kept(f: int) -> bool:   # frame f is in the clip
        return first is None or f >= first

    def keep_frame(k: int, solved: bool):
        if not kept(k // cfg.stride):
            return
        frames.append(renderer.render())
        pose, grip = ee_state()
        poses.append(pose)
        grippers.append(grip)
        steps.append(k)
        success.append(solved)

    def keep_bag(k: int):
        pose, grip = ee_state()
        bag['state_steps'].append(k)
        bag['ee'].append(pose)
        bag['gripper'].append(grip)
        bag['joints'].append([float(env.data.joint(n).qpos[0]) for n in joint_names])
        bag['link_tf'].append(link_transforms(env.data, links))
        if k % bag_stride == 0:
            bag['frames'].append(bag_renderer.render())
            bag['frame_steps'].append(k)

    try:
        keep_frame(0, False)
        if with_bag:
            keep_bag(0)
        k, solved_at, acc_a, acc_r = 0, None, [], 0.0
        # action_noise: one draw per dataset frame, held over its control steps (as a plan of per-frame actions
        # is), from the episode's own stream: the same seed gives the same episode
        rng = np.random.default_rng([seed, 7919]) if cfg.action_noise > 0 else None
        while True:
            a = policy.get_action(obs)
            if rng is not None:   # without noise the action is the policy's, bit for bit
                if k % cfg.stride == 0:
                    noise = rng.normal(0.0, cfg.action_noise, 4)
                a = a + noise
            if at is not None and k // cfg.stride >= at:   # the branch: the candidate's action of this frame
                a = candidate[k // cfg.stride - at]
            a = np.clip(a, -1.0, 1.0).astype(np.float32)
            obs, r, _, _, info = env.step(a)
            k += 1
            acc_a.append(a)
            acc_r += float(r)
            solved = bool(info['success'])
            if solved and solved_at is None:
                solved_at = k
            if with_bag:
                keep_bag(k)
            if k % cfg.stride == 0:
                if kept(k // cfg.stride - 1):   # the transition from a kept frame
                    mw_action.append(np.mean(acc_a, axis=0))
                    reward.append(acc_r)
                acc_a, acc_r = [], 0.0
                keep_frame(k, solved)
                done_tail = solved_at is not None and k >= solved_at + cfg.tail_steps
                if last is not None:   # a branch ends with its candidate, solved or not
                    if k // cfg.stride >= last:
                        break
                elif k + cfg.stride > cfg.max_steps or done_tail:
                    break
        cam_pos, cam_rot = renderer.camera_pose()
        bag_intr = bag_renderer.intrinsics if with_bag else None
        if with_bag:   # the arm's URDF (and, given a folder, its description package), as a real robot has it
            exported = export_urdf(env.model, ROBOT_ROOT, description_dir, DESCRIPTION_PACKAGE)
            root = env.data.body(ROBOT_ROOT)
            root_pose = np.r_[root.xpos, root.xquat[1:], root.xquat[:1]].astype(np.float64)
    finally:
        renderer.close()
        if bag_renderer is not None:
            bag_renderer.close()
        env.close()
    mw_action.append(np.zeros(4, np.float32))
    reward.append(0.0)

    n = len(frames)
    pose = np.stack(poses)
    pose[:, 3:] = continuous_quaternions(pose[:, 3:])
    pose = pose.astype(np.float32)
    gripper = np.asarray(grippers, np.float32)
    start_ns = START_NS + seed * 10 * 1_000_000_000   # a distinct, reproducible time base per episode
    step_ns = int(round(SIM_DT_S * 1e9))
    cam = np.r_[cam_pos, rotation_to_quat_xyzw(cam_rot)].astype(np.float32)
    arrays = {
        'rgb': np.stack([f.rgb for f in frames]),
        'depth': np.stack([f.depth for f in frames]),
        'robot_mask': np.stack([f.robot_mask for f in frames]),
        'robot_mask_valid': np.ones(n, bool),
        'object_mask': np.stack([f.object_mask for f in frames]),
        'object_mask_valid': np.ones(n, bool),
        'ee_pose': pose,
        'gripper': gripper,
        'action': make_actions(pose, gripper),
        'timestamp': start_ns + np.asarray(steps, np.int64) * step_ns,
        'intrinsics': np.tile(renderer.intrinsics.as_array(), (n, 1)),
        'camera_pose': np.tile(cam, (n, 1)),
        'mw_action': np.stack(mw_action).astype(np.float32),
        'reward': np.asarray(reward, np.float32),
        'success': np.asarray(success, bool),
    }
    info = {
        'uid': spec_uid(spec, cfg),
        'source': f'metaworld {spec.task}-v3 (scripted policy {type(policy).__name__}'
                  + (f', action noise std {cfg.action_noise:g})' if cfg.action_noise > 0 else ')'),
        'action_noise': cfg.action_noise,
        'source_kind': 'sim',
        'task': spec.task,
        'seed': seed,
        'split': spec.split,
        'success_step': solved_at,
        'solved': solved_at is not None,
        'sim_dt_s': SIM_DT_S,
        'stride': cfg.stride,
        'camera': {'lookat': list(cfg.camera.lookat), 'distance': cfg.camera.distance,
                   'azimuth': cfg.camera.azimuth, 'elevation': cfg.camera.elevation, 'fovy': cfg.camera.fovy},
        'versions': {p: version(p) for p in ('metaworld', 'mujoco')},
        'distortion_model': 'plumb_bob',
        'distortion': [0.0] * 5,
        'start_ns': int(arrays['timestamp'][0]),
        'end_ns': int(arrays['timestamp'][-1]),
    }
    if spec.branch is not None:
        info['source'] = info['source'][:-1] + f', branch point {spec.branch[0]} (frame {at}), random candidate ' \
            f'{spec.branch[1]} of std {cfg.branch.std:g} for {cfg.branch.frames} frames)'
        info['branch'] = {'point': spec.branch[0], 'candidate': spec.branch[1], 'frame': at, 'first_frame': first,
                          'context': cfg.branch.context, 'frames': cfg.branch.frames, 'std': cfg.branch.std}
    if with_bag:
        bag.update(start_ns=start_ns, step_ns=step_ns, intrinsics=bag_intr, plan=pose, plan_gripper=gripper,
                   plan_steps=np.asarray(steps), joint_names=joint_names, links=links, camera=(cam_pos, cam_rot),
                   urdf=exported.urdf, fixed_tf=exported.fixed, root_pose=root_pose)
    return Recording(EpisodeData(arrays, info), bag)


def bag_name(spec: EpisodeSpec, base_seed: int) -> str:
    return f'{spec.task}_{spec.split}_{spec.index:05d}_seed{spec.seed(base_seed)}'


def episode_path(root: Path, spec: EpisodeSpec, base_seed: int) -> Path:
    return Path(root) / bag_name(spec, base_seed)
