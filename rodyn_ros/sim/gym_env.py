"""A real Meta-World task as a `gymnasium.Env` with the sim's 2.5D renderer: the observations of the world-model
env (64x64 rgb, depth, robot mask, EE state), Meta-World's 4-D delta action, reproducible layouts per seed.

See docs/envs.md ("The real simulator as a Gymnasium environment") for the spaces, the info keys and the seed
recipe. Needs the `[sim]` and `[gym]` extras.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..envs.world_model_env import DEPTH_INVALID, observation_space
from .camera import CameraConfig, rotation_to_quat_xyzw
from .scene import SIM_DT_S, Frame, SceneRenderer, make_env

MAX_PATH_LENGTH = 500   # Meta-World's control steps per episode (its step() raises past it)


class MetaWorldPixelEnv(gym.Env):
    """One Meta-World task (`task`, any of scene.POLICIES) seen through the fixed camera of `rodyn sim`.

    One `step` applies the 4-D delta action (dx, dy, dz, gripper effort, clipped to [-1, 1]) for
    `action_repeat` control steps (4 = one frame at the world model's 20 Hz) and renders one frame; the reward
    is Meta-World's reward summed over those steps (the clip store's `reward[t]`). `truncated` after
    `horizon` steps; `terminated` only with `terminate_on_success` (Meta-World itself never terminates).

    `reset(seed=s)` gives the layout that `rodyn sim` records for an episode of layout seed s (the same
    object and goal positions, bit for bit); `reset()` without a seed draws the next layout of the current
    stream. Meta-World's own `reset(seed=...)` ignores its seed: see docs/envs.md for the recipe used.
    """

    metadata = {'render_modes': ['rgb_array'], 'render_fps': 20}

    def __init__(self, task: str, resolution: int = 64, action_repeat: int = 4, horizon: int = 50,
                 camera: CameraConfig | None = None, max_depth_m: float = 10.0, terminate_on_success: bool = False,
                 seed: int = 0, render_mode: str | None = None):
        if action_repeat < 1 or horizon < 1:
            raise ValueError(f'need action_repeat >= 1 and horizon >= 1, got {action_repeat}, {horizon}')
        if horizon * action_repeat > MAX_PATH_LENGTH:
            raise ValueError(f'horizon x action_repeat = {horizon * action_repeat} control steps; Meta-World '
                             f'allows at most {MAX_PATH_LENGTH} per episode')
        if render_mode not in (None, 'rgb_array'):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task, self.resolution = task, int(resolution)
        self.action_repeat, self.horizon = int(action_repeat), int(horizon)
        self.terminate_on_success, self.render_mode = terminate_on_success, render_mode
        self.max_depth_m = float(max_depth_m)
        self.camera = camera or CameraConfig()
        self.env = make_env(task, seed)          # raises scene.SimUnavailable where the simulator cannot start
        try:
            self.renderer = SceneRenderer(self.env, self.resolution, self.resolution, self.camera, self.max_depth_m)
        except BaseException:
            self.env.close()
            raise
        self.observation_space = observation_space(self.resolution, self.max_depth_m)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.rate_hz = 1.0 / (SIM_DT_S * self.action_repeat)
        self.intrinsics = self.renderer.intrinsics
        self._camera_pose: np.ndarray | None = None
        self._mw_obs: np.ndarray | None = None
        self._quat_prev: np.ndarray | None = None
        self._state = np.zeros(8, np.float32)
        self._rgb = np.zeros((self.resolution, self.resolution, 3), np.uint8)
        self._t = 0
        self.layout_seed: int | None = None

    # -- gymnasium API -----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """A new episode. seed: the layout seed (as `rodyn sim`'s episodes); None: the next layout."""
        super().reset(seed=seed)
        if options:
            raise ValueError(f'MetaWorldPixelEnv.reset takes no options, got {sorted(options)}')
        if seed is not None:
            self.env.seed(int(seed))        # Meta-World's reset ignores its seed argument: re-seed its stream
            self.layout_seed = int(seed)
        else:
            self.layout_seed = None
        self._mw_obs, _ = self.env.reset()   # _freeze_rand_vec off, seeded_rand_vec on: layout from np_random
        self._t, self._quat_prev = 0, None
        if self._camera_pose is None:
            pos, rot = self.renderer.camera_pose()
            self._camera_pose = np.r_[pos, rotation_to_quat_xyzw(rot)].astype(np.float32)
        obs, frame = self._observe()
        info = self._info(frame)
        info['layout_seed'] = -1 if self.layout_seed is None else self.layout_seed
        return obs, info

    def step(self, action):
        if self._mw_obs is None:
            raise RuntimeError('step() before reset()')
        if self._t >= self.horizon:
            raise RuntimeError(f'the episode ended after its horizon of {self.horizon} steps: call reset()')
        a = np.asarray(action, np.float32)
        if a.shape != (4,):
            raise ValueError(f'action must be (4,) = dx, dy, dz, gripper effort, got shape {a.shape}')
        if not np.isfinite(a).all():
            raise ValueError(f'action contains NaN or inf: {a}')
        a = np.clip(a, -1.0, 1.0)
        reward, mw_info = 0.0, {}
        for _ in range(self.action_repeat):
            self._mw_obs, r, _, _, mw_info = self.env.step(a)
            reward += float(r)
        self._t += 1
        obs, frame = self._observe()
        info = self._info(frame)
        info['success'] = bool(mw_info.get('success', False))   # Meta-World's, at the frame's last control step
        info['mw_info'] = {k: float(v) for k, v in mw_info.items()}
        info['action_8d'] = self._state.copy()     # the absolute 8-D action that reached this frame
        info['mw_action'] = a
        terminated = bool(self.terminate_on_success and info['success'])
        truncated = self._t >= self.horizon and not terminated
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        return self._rgb.copy() if self.render_mode == 'rgb_array' else None

    def close(self) -> None:
        if getattr(self, 'renderer', None) is not None:
            self.renderer.close()
            self.renderer = None
        if getattr(self, 'env', None) is not None:
            self.env.close()
            self.env = None

    # -- state -------------------------------------------------------------------------------------------
    @property
    def ee_state(self) -> np.ndarray:
        """(8,) x, y, z, qx, qy, qz, qw, gripper of the current frame (the clip store's ee_pose + gripper)."""
        return self._state.copy()

    @property
    def elapsed_steps(self) -> int:
        return self._t

    def _ee_state(self) -> np.ndarray:
        hand = self.env.data.body('hand')
        q = np.asarray(hand.xquat, np.float64)            # MuJoCo: w, x, y, z
        q = np.r_[q[1:], q[:1]]
        if self._quat_prev is None:
            q = -q if q[3] < 0 else q                    # rodyn sim's convention: first frame w >= 0 ...
        elif np.dot(q, self._quat_prev) < 0:
            q = -q                                       # ... then continuous signs
        self._quat_prev = q
        return np.r_[np.asarray(hand.xpos, np.float64), q, float(self._mw_obs[3])].astype(np.float32)

    def _observe(self) -> tuple[dict[str, np.ndarray], Frame]:
        frame = self.renderer.render()
        self._state = self._ee_state()
        self._rgb = frame.rgb
        depth = np.nan_to_num(frame.depth, nan=DEPTH_INVALID).astype(np.float32)
        depth[(depth < 0) | (depth > self.max_depth_m)] = DEPTH_INVALID
        obs = {'rgb': frame.rgb, 'depth': depth, 'robot_mask': frame.robot_mask.astype(np.float32),
               'ee_state': self._state.copy()}
        return obs, frame

    def _info(self, frame: Frame) -> dict[str, Any]:
        return {'success': False, 'intrinsics': self.intrinsics.as_array(), 'camera_pose': self._camera_pose.copy(),
                'state': np.asarray(self._mw_obs, np.float64).copy(), 'object_mask': frame.object_mask,
                'step': self._t}



def context_from_observations(observations: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """T0 consecutive observations of one episode -> the world model's context arrays (T0, ...), as the clip
    store holds them (`rodyn_ros.model.rollout.CONTEXT_KEYS`): depth 0.0 -> NaN, the exact robot mask as
    uint8 {0, 1} marked valid, ee_state split into ee_pose (7) and gripper."""
    if not observations:
        raise ValueError('need at least one observation for a context')
    state = np.stack([np.asarray(o['ee_state'], np.float32) for o in observations])
    depth = np.stack([np.asarray(o['depth'], np.float32) for o in observations]).copy()
    depth[depth <= DEPTH_INVALID] = np.nan
    return {'rgb': np.stack([np.asarray(o['rgb'], np.uint8) for o in observations]),
            'depth': depth,
            'robot_mask': (np.stack([np.asarray(o['robot_mask']) for o in observations]) >= 0.5).astype(np.uint8),
            'robot_mask_valid': np.ones(len(observations), bool),
            'ee_pose': state[:, :7].copy(), 'gripper': state[:, 7].copy()}
