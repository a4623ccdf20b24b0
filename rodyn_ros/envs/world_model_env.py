"""Gymnasium environments over the world model: imagined episodes that start from real context segments.

`WorldModelVectorEnv` runs `num_envs` imagined episodes (a `gymnasium.vector.VectorEnv`, same-step autoreset by
default, as DIAMOND's world-model env); `WorldModelEnv` is one of them as a plain `gymnasium.Env` (what
`check_env` checks); `MetaWorldDeltaAction` / `MetaWorldDeltaVectorAction` take Meta-World's 4-D delta action
instead of the model's 8-D absolute one. See docs/envs.md for the spaces and the approximations.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..data.actions import ACTION_DIM
from ..data.clip_dataset import ClipDataset, DataSpec
from ..model.rollout import CONTEXT_KEYS, SLIDES
from ..model.world_model import WorldModel

log = logging.getLogger(__name__)

DEPTH_INVALID = 0.0          # Box spaces cannot hold NaN: invalid depth pixels read 0.0 m in observations
SIM_DT_S = 0.0125            # Meta-World control step (rodyn_ros.sim.scene.SIM_DT_S, not imported: no mujoco)
MW_ACTION_SCALE = 0.01       # Meta-World's mocap displacement per control step for a unit action (m)


def observation_space(resolution: int, max_depth_m: float) -> spaces.Dict:
    """One env's observation: rgb uint8 (H, W, 3), depth float32 m (0 = invalid), robot-mask probability
    float32 (H, W), EE state float32 (8,) = x, y, z, qx, qy, qz, qw, gripper."""
    h = w = resolution
    return spaces.Dict({
        'rgb': spaces.Box(0, 255, (h, w, 3), np.uint8),
        'depth': spaces.Box(0.0, max_depth_m, (h, w), np.float32),
        'robot_mask': spaces.Box(0.0, 1.0, (h, w), np.float32),
        'ee_state': spaces.Box(-np.inf, np.inf, (ACTION_DIM,), np.float32),
    })


def action_bounds(model: WorldModel, n_std: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """The 8-D action box: the training actions' mean +- n_std standard deviations (the statistics train-ar
    stores in the model), quaternion components kept inside [-1, 1]."""
    cfg = model.transformer.cfg
    mean, std = np.asarray(cfg.action_mean, np.float64), np.asarray(cfg.action_std, np.float64)
    lo, hi = mean - n_std * std, mean + n_std * std
    lo[3:7], hi[3:7] = np.maximum(lo[3:7], -1.0), np.minimum(hi[3:7], 1.0)
    return lo.astype(np.float32), hi.astype(np.float32)


class _Cohort:
    """Envs reset together share one batched `RolloutSession`; a row whose env has since been reset again is
    dead and is fed its last action until every row of the cohort is dead (then the cohort is dropped)."""

    def __init__(self, session, envs: list[int]):
        self.session, self.envs = session, list(envs)
        self.last: np.ndarray | None = None

    def alive(self) -> bool:
        return any(e >= 0 for e in self.envs)


class WorldModelVectorEnv(VectorEnv):
    """`num_envs` imagined episodes of a world model (see docs/envs.md).

    model: a `WorldModel` or a world-model checkpoint prefix. data: clip store(s) that `reset` samples
    context segments (T0 consecutive real frames) from, windows of `split`; optional when every reset
    passes `options={'context': ...}`. horizon: an episode is truncated after this many imagined steps.
    Rewards are the model's reward head (0.0 and `reward_available = False` without one); `terminated` is
    always False (the model has no success head). Actions outside the action box are clipped to it.
    decode_passes: imagine each frame in this many parallel passes (a model trained with parallel_decoding,
    docs/model.md; ~3x faster with 1 pass); None decodes token by token. slide: what an episode's session
    re-encodes past max_future_frames (`RolloutSession`): 'anchored' (a fixed camera) or 'imagined'.
    """

    metadata = {'autoreset_mode': AutoresetMode.SAME_STEP, 'render_modes': ['rgb_array']}

    def __init__(self, model: WorldModel | str | Path, data: DataSpec | None = None, num_envs: int = 1,
                 horizon: int = 16, split: str = 'val', temperature: float = 1.0, top_k: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP, action_std_bound: float = 3.0,
                 max_depth_m: float = 10.0, val_fraction: float = 0.1, split_seed: int = 0,
                 device: str | torch.device | None = None, render_mode: str | None = None,
                 decode_passes: int | None = None, slide: str = 'anchored'):
        if slide not in SLIDES:
            raise ValueError(f'slide must be one of {SLIDES}, got {slide!r}')
        if isinstance(model, (str, Path)):
            from ..model.checkpoint_kinds import load_world_model
            model = load_world_model(model, device or 'cpu')
        elif device is not None:
            model = model.to(device)
        if num_envs < 1 or horizon < 1:
            raise ValueError(f'need num_envs >= 1 and horizon >= 1, got {num_envs}, {horizon}')
        mode = AutoresetMode(autoreset_mode)
        tcfg = model.transformer.cfg
        if decode_passes is not None and not (tcfg.parallel_decoding and 1 <= decode_passes <= tcfg.dynamics_tokens):
            raise ValueError(f'decode_passes={decode_passes} needs a model trained with parallel_decoding and '
                             f'1 <= decode_passes <= {tcfg.dynamics_tokens} (None: token by token)')
        self.decode_passes = decode_passes
        self.slide = slide
        self.model = model.eval()
        self.num_envs, self.horizon = num_envs, horizon
        self.temperature, self.top_k = temperature, top_k
        self.metadata = {**type(self).metadata, 'autoreset_mode': mode}
        self.render_mode = render_mode
        self.context_frames = model.context_frames
        self.resolution = int(model.tokenizer.cfg.resolution)
        self.max_depth_m = float(max_depth_m)
        self.reward_available = model.transformer.reward is not None
        if not self.reward_available:
            log.warning('the world model has no reward head: every reward is 0.0 (reward_available = False)')
        self.rate_hz = model.data_info.get('rate_hz')
        self.single_observation_space = observation_space(self.resolution, self.max_depth_m)
        lo, hi = action_bounds(model, action_std_bound)
        self.single_action_space = spaces.Box(lo, hi, (ACTION_DIM,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.source = None
        if data is not None:
            self.source = ClipDataset(data, self.context_frames, 0, split, val_fraction, split_seed,
                                      keys=list(CONTEXT_KEYS))
            if tuple(self.source.store.resolution) != (self.resolution, self.resolution):
                raise ValueError(f'the store is {self.source.store.resolution}, the model takes '
                                 f'{self.resolution}x{self.resolution}')
            if len(self.source) == 0:
                raise ValueError(f'no window of {self.context_frames} frames in the {split} split of {data}')
        self._cohorts: list[_Cohort] = []
        self._where: list[tuple[_Cohort, int] | None] = [None] * num_envs
        self._t = np.zeros(num_envs, np.int64)
        self._given: list[dict[str, np.ndarray] | None] = [None] * num_envs   # explicit contexts, for autoreset
        self._autoreset = np.zeros(num_envs, bool)
        self._obs = {k: np.zeros(s.shape, s.dtype) for k, s in self.observation_space.spaces.items()}
        self.closed = False

    # -- gymnasium API -----------------------------------------------------------------------------------
    @property
    def ee_state(self) -> np.ndarray:
        """(num_envs, 8) EE pose + gripper of the current observations (what the delta adapter adds to)."""
        return self._obs['ee_state']

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict[str, Any] | None = None):
        """Start episodes from real context segments. options: `reset_mask` (num_envs,) bool: reset only
        those envs (the rest keep going); `context`: a dict of CONTEXT_KEYS arrays (n, T0, ...) for the n
        envs reset, instead of sampling windows from the store; `windows`: n window indices into the store's
        split instead of random ones. Without a store, autoresets restart an env's last given context.
        Returns the newest context frame as the observation."""
        if isinstance(seed, Sequence):
            seed = seed[0] if seed else None
        super().reset(seed=seed)
        options = dict(options or {})
        mask = np.asarray(options.pop('reset_mask', np.ones(self.num_envs, bool)), bool)
        if mask.shape != (self.num_envs,):
            raise ValueError(f'reset_mask must be ({self.num_envs},) bool, got shape {mask.shape}')
        envs = [int(i) for i in np.flatnonzero(mask)]
        info = self._start(envs, options.pop('context', None), options.pop('windows', None))
        if options:
            raise ValueError(f'unknown reset options {sorted(options)}; known: reset_mask, context, windows')
        self._autoreset[envs] = False
        return self._copy_obs(), info

    def step(self, actions):
        a = np.asarray(actions, np.float32)
        if a.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(f'actions must be ({self.num_envs}, {ACTION_DIM}), got {a.shape}')
        if not np.isfinite(a).all():
            raise ValueError('actions contain NaN or inf')
        space = self.single_action_space
        a = np.clip(a, space.low, space.high)
        mode = self.metadata['autoreset_mode']
        if any(w is None and not p for w, p in zip(self._where, self._autoreset)):
            raise RuntimeError('step() before reset(): every env needs an episode')
        pending = np.flatnonzero(self._autoreset) if mode == AutoresetMode.NEXT_STEP else np.zeros(0, int)
        for i in pending:                       # next-step: these envs reset now, their actions are ignored
            self._kill(int(i))
        stepping = np.ones(self.num_envs, bool)
        stepping[pending] = False
        rewards = np.zeros(self.num_envs, np.float32)
        for cohort in list(self._cohorts):
            self._step_cohort(cohort, a, rewards)
        self._t[stepping] += 1
        terminated = np.zeros(self.num_envs, bool)
        truncated = stepping & (self._t >= self.horizon)
        infos: dict[str, Any] = {}
        if len(pending):
            infos = self._start([int(i) for i in pending])
            self._autoreset[pending] = False
        done = np.flatnonzero(terminated | truncated)
        if mode == AutoresetMode.SAME_STEP and len(done):
            for i in done:
                infos = self._add_info(infos, {'final_obs': {k: v[i].copy() for k, v in self._obs.items()},
                                               'final_info': {}}, int(i))
            reset_info = self._start([int(i) for i in done])
            for key, value in reset_info.items():
                infos[key] = value
        elif mode == AutoresetMode.NEXT_STEP:
            self._autoreset[done] = True
        return self._copy_obs(), rewards, terminated, truncated, infos

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode != 'rgb_array':
            return None
        return tuple(self._obs['rgb'].copy())

    def close_extras(self, **kwargs: Any) -> None:
        self._cohorts, self._where = [], [None] * self.num_envs

    # -- episodes --------------------------------------------------------------------------------------------
    def _start(self, envs: list[int], context: dict | None = None, windows: Sequence[int] | None = None
               ) -> dict[str, Any]:
        """New episodes for `envs` (one new cohort); returns their reset infos."""
        if not envs:
            return {}
        n = len(envs)
        info: dict[str, Any] = {}
        if context is None and self.source is None and all(self._given[e] is not None for e in envs):
            context = {k: np.stack([self._given[e][k] for e in envs]) for k in CONTEXT_KEYS}   # autoreset
        if context is not None:
            ctx = {k: torch.as_tensor(np.asarray(context[k])) for k in CONTEXT_KEYS}
            if ctx['rgb'].shape[0] != n:
                raise ValueError(f'options["context"] holds {ctx["rgb"].shape[0]} contexts for {n} envs reset')
            picked = np.full(n, -1)
            for row, env in enumerate(envs):
                self._given[env] = {k: ctx[k][row].numpy() for k in CONTEXT_KEYS}
        else:
            if self.source is None:
                raise ValueError('no clip store given (data=...): reset needs options={"context": ...}')
            picked = (np.asarray(windows, np.int64) if windows is not None
                      else self.np_random.integers(0, len(self.source), n))
            if picked.shape != (n,):
                raise ValueError(f'options["windows"] must name {n} windows, got {picked.shape}')
            items = [self.source[int(i)] for i in picked]
            ctx = {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in CONTEXT_KEYS}
            for env, it in zip(envs, items):
                task = str(self.source.store.episodes[int(it['episode'])].get('task', ''))
                info = self._add_info(info, {'episode': int(it['episode']), 'start': int(it['start']),
                                             'task': task}, env)
        for env, w in zip(envs, picked):
            info = self._add_info(info, {'window': int(w)}, env)
        if ctx['rgb'].shape[1:4] != (self.context_frames, self.resolution, self.resolution):
            raise ValueError(f'context rgb must be (n, {self.context_frames}, {self.resolution}, '
                             f'{self.resolution}, 3), got {tuple(ctx["rgb"].shape)}')
        for env in envs:
            self._kill(env)
        seed = int(self.np_random.integers(0, 2 ** 63 - 1))
        session = self.model.start(ctx, n_samples=1, temperature=self.temperature, top_k=self.top_k, seed=seed,
                                   passes=self.decode_passes, slide=self.slide)
        cohort = _Cohort(session, envs)
        self._cohorts.append(cohort)
        state = torch.cat([ctx['ee_pose'][:, -1].float(), ctx['gripper'][:, -1, None].float()], -1).numpy()
        cohort.last = state.astype(np.float32)
        valid = ctx['robot_mask_valid'][:, -1].numpy().astype(bool)
        mask = ctx['robot_mask'][:, -1].float().numpy() * valid[:, None, None]
        for row, env in enumerate(envs):
            self._where[env] = (cohort, row)
            self._t[env] = 0
            self._set_obs(env, ctx['rgb'][row, -1].numpy(), ctx['depth'][row, -1].float().numpy(), mask[row],
                          state[row])
        return info

    def _kill(self, env: int) -> None:
        where = self._where[env]
        if where is None:
            return
        cohort, row = where
        cohort.envs[row] = -1
        self._where[env] = None
        if not cohort.alive():
            self._cohorts.remove(cohort)

    def _step_cohort(self, cohort: _Cohort, actions: np.ndarray, rewards: np.ndarray) -> None:
        acts = cohort.last.copy()
        for row, env in enumerate(cohort.envs):
            if env >= 0:
                acts[row] = actions[env]
        cohort.last = acts
        r = cohort.session.step(torch.from_numpy(acts).to(self.model_device))
        rgb = r.rgb[:, 0, 0].cpu().numpy()
        depth = (r.depth[:, 0, 0].float().cpu().numpy() if r.depth is not None
                 else np.full(rgb.shape[:3], np.nan, np.float32))
        mask = (r.mask[:, 0, 0].float().cpu().numpy() if r.mask is not None
                else np.zeros(rgb.shape[:3], np.float32))
        reward = r.reward[:, 0, 0].float().cpu().numpy() if r.reward is not None else None
        for row, env in enumerate(cohort.envs):
            if env < 0:
                continue
            self._set_obs(env, rgb[row], depth[row], mask[row], acts[row])
            if reward is not None:
                rewards[env] = reward[row]

    @property
    def model_device(self) -> torch.device:
        return next(self.model.parameters()).device

    def _set_obs(self, env: int, rgb, depth, mask, state) -> None:
        d = np.nan_to_num(np.asarray(depth, np.float32), nan=DEPTH_INVALID)
        d[(d < 0) | (d > self.max_depth_m)] = DEPTH_INVALID
        self._obs['rgb'][env] = rgb
        self._obs['depth'][env] = d
        self._obs['robot_mask'][env] = np.clip(mask, 0.0, 1.0)
        self._obs['ee_state'][env] = state

    def _copy_obs(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._obs.items()}


class WorldModelEnv(gym.Env):
    """One imagined episode as a plain `gymnasium.Env` (a `WorldModelVectorEnv` of one env, autoreset off):
    call `reset` after `truncated`. Arguments as `WorldModelVectorEnv`'s."""

    metadata = {'render_modes': ['rgb_array']}

    def __init__(self, model: WorldModel | str | Path, data: DataSpec | None = None, **kwargs: Any):
        kwargs.pop('num_envs', None)
        kwargs['autoreset_mode'] = AutoresetMode.DISABLED
        self.render_mode = kwargs.get('render_mode')
        self.vec = WorldModelVectorEnv(model, data, num_envs=1, **kwargs)
        self.observation_space = self.vec.single_observation_space
        self.action_space = self.vec.single_action_space
        self.reward_available = self.vec.reward_available

    @property
    def ee_state(self) -> np.ndarray:
        return self.vec.ee_state[0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.vec.np_random = self.np_random     # one generator: contexts and samples follow the env's seed
        obs, info = self.vec.reset(options=options)
        return _first(obs), _first_info(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.vec.step(np.asarray(action, np.float32)[None])
        return _first(obs), float(reward[0]), bool(terminated[0]), bool(truncated[0]), _first_info(info)

    def render(self) -> np.ndarray | None:
        return self.vec._obs['rgb'][0].copy() if self.render_mode == 'rgb_array' else None

    def close(self) -> None:
        self.vec.close()


def _first(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: v[0] for k, v in obs.items()}


def _first_info(info: dict[str, Any]) -> dict[str, Any]:
    return {k: (v[0] if not isinstance(v, dict) else _first_info(v)) for k, v in info.items()
            if not k.startswith('_')}


# -- Meta-World's 4-D delta action ------------------------------------------------------------------------------
def delta_to_absolute(delta: np.ndarray, ee_state: np.ndarray, stride: int, action_scale: float = MW_ACTION_SCALE,
                      position_gain: float = 1.0, gripper_open: float = 1.0, gripper_closed: float = 0.4,
                      gripper_rate: float = 0.1) -> np.ndarray:
    """Meta-World actions (..., 4) = (dx, dy, dz, gripper effort) in [-1, 1], held for the `stride` control
    steps of one frame, -> the world model's 8-D action (..., 8) from the current EE state (..., 8).

    Position: p + position_gain * action_scale * stride * clip(d, -1, 1) (Meta-World moves its mocap target
    by action_scale per step; the hand lags it, see docs/envs.md for the measured gain). Orientation: held.
    Gripper: a first-order step toward the effort's target, g + rate * (target - g), target linear in the
    effort from gripper_open (-1) to gripper_closed (+1)."""
    d = np.clip(np.asarray(delta, np.float32), -1.0, 1.0)
    s = np.asarray(ee_state, np.float32)
    if d.shape[-1] != 4 or s.shape[-1] != ACTION_DIM or d.shape[:-1] != s.shape[:-1]:
        raise ValueError(f'need deltas (..., 4) and EE states (..., {ACTION_DIM}) of one batch shape, got '
                         f'{d.shape} and {s.shape}')
    out = s.copy()
    out[..., :3] = s[..., :3] + position_gain * action_scale * stride * d[..., :3]
    target = gripper_open + (gripper_closed - gripper_open) * (d[..., 3] + 1.0) / 2.0
    out[..., 7] = s[..., 7] + gripper_rate * (target - s[..., 7])
    return out


def frame_stride(rate_hz: float | None) -> int:
    """Meta-World control steps per frame at the model's frame rate (4 at 20 Hz)."""
    if not rate_hz:
        raise ValueError('the model records no rate_hz: pass stride= to the delta-action adapter')
    return max(1, round(1.0 / (float(rate_hz) * SIM_DT_S)))


class MetaWorldDeltaVectorAction(gym.vector.VectorActionWrapper):
    """A `WorldModelVectorEnv` driven by Meta-World's 4-D delta action, Box(-1, 1, (4,)) per env."""

    def __init__(self, env: WorldModelVectorEnv, stride: int | None = None, **mapping: float):
        super().__init__(env)
        self.stride = stride if stride is not None else frame_stride(env.unwrapped.rate_hz)
        self.mapping = mapping
        self.single_action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.action_space = batch_space(self.single_action_space, env.num_envs)

    def actions(self, actions):
        return delta_to_absolute(actions, self.env.unwrapped.ee_state, self.stride, **self.mapping)


class MetaWorldDeltaAction(gym.ActionWrapper):
    """A `WorldModelEnv` driven by Meta-World's 4-D delta action, Box(-1, 1, (4,))."""

    def __init__(self, env: WorldModelEnv, stride: int | None = None, **mapping: float):
        super().__init__(env)
        self.stride = stride if stride is not None else frame_stride(env.unwrapped.vec.rate_hz)
        self.mapping = mapping
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)

    def action(self, action):
        return delta_to_absolute(action, self.env.unwrapped.ee_state, self.stride, **self.mapping)
