"""Episodic replay for pixel RL: frames (rgb, depth, robot mask, EE state) with the action and reward after each,
sampled as frame-stacked n-step transitions; the real replay also serves world-model contexts and windows.

Meta-World episodes end by truncation only (never a true terminal), so every n-step target bootstraps:
discount = gamma^m with m = min(n, steps left in the episode). Observations given to the agent: the newest
`frame_stack` frames (clamped at the episode start), each rgb (3 channels) and, with `use_depth`, depth in cm
as one uint8 channel (0 = invalid or beyond 2.55 m), plus the newest frame's 8-D EE state.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DEPTH_CM_MAX = 255


@dataclass
class Episode:
    rgb: list[np.ndarray] = field(default_factory=list)         # (H, W, 3) uint8 per frame
    depth: list[np.ndarray] = field(default_factory=list)       # (H, W) float16 m, NaN invalid
    mask: list[np.ndarray] = field(default_factory=list)        # (H, W) uint8 {0, 1}
    state: list[np.ndarray] = field(default_factory=list)       # (8,) float32
    action: list[np.ndarray] = field(default_factory=list)      # (4,) after frame t
    reward: list[float] = field(default_factory=list)           # after frame t
    first_sample: int = 0     # frames before this are a frame-stack prefix, never a transition start

    def __len__(self) -> int:
        return len(self.rgb)

    def transitions(self) -> int:
        return max(0, len(self.action) - self.first_sample)


def frame_arrays(obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An env observation (rgb, depth with 0 = invalid, robot_mask, ee_state) -> what an episode stores."""
    depth = np.asarray(obs['depth'], np.float32)
    depth = np.where(depth > 0, depth, np.nan).astype(np.float16)
    return (np.asarray(obs['rgb'], np.uint8).copy(), depth,
            (np.asarray(obs['robot_mask']) >= 0.5).astype(np.uint8), np.asarray(obs['ee_state'], np.float32).copy())


def append_frame(ep: Episode, obs: dict[str, np.ndarray]) -> None:
    rgb, depth, mask, state = frame_arrays(obs)
    ep.rgb.append(rgb)
    ep.depth.append(depth)
    ep.mask.append(mask)
    ep.state.append(state)


def stack_pixels(ep: Episode, t: int, frame_stack: int, use_depth: bool) -> np.ndarray:
    """(C, H, W) uint8: the frame stack ending at frame t, rgb (+ depth in cm) per frame, clamped at frame 0."""
    chans = []
    for s in range(t - frame_stack + 1, t + 1):
        s = max(s, 0)
        chans.append(ep.rgb[s].transpose(2, 0, 1))
        if use_depth:
            cm = np.nan_to_num(ep.depth[s].astype(np.float32) * 100.0, nan=0.0)
            chans.append(np.where(cm > DEPTH_CM_MAX, 0, cm).astype(np.uint8)[None])
    return np.concatenate(chans, 0)


def pixel_channels(frame_stack: int, use_depth: bool) -> int:
    return frame_stack * (3 + int(use_depth))


class EpisodeReplay:
    """A bounded store of episodes (oldest dropped past `capacity` frames); see the module docstring."""

    def __init__(self, capacity: int, frame_stack: int = 1, nstep: int = 1, gamma: float = 0.99,
                 use_depth: bool = True):
        if capacity < 2 or frame_stack < 1 or nstep < 1 or not 0.0 <= gamma <= 1.0:
            raise ValueError(f'need capacity >= 2, frame_stack >= 1, nstep >= 1, 0 <= gamma <= 1; got {capacity}, '
                             f'{frame_stack}, {nstep}, {gamma}')
        self.capacity, self.frame_stack, self.nstep, self.gamma = capacity, frame_stack, nstep, gamma
        self.use_depth = use_depth
        self.episodes: list[Episode] = []
        self._frames = 0
        self._index: np.ndarray | None = None   # (n, 2) episode, t of every sampleable transition
        self._open = False

    # -- writing -----------------------------------------------------------------------------------------
    def start_episode(self, obs: dict[str, np.ndarray]) -> None:
        self.episodes.append(Episode())
        self._open = True
        self._append_frame(self.episodes[-1], obs)

    def add(self, action: np.ndarray, reward: float, next_obs: dict[str, np.ndarray]) -> None:
        if not self._open:
            raise RuntimeError('add() before start_episode()')
        ep = self.episodes[-1]
        ep.action.append(np.asarray(action, np.float32).copy())
        ep.reward.append(float(reward))
        self._append_frame(ep, next_obs)
        self._trim()

    def add_episode(self, frames: list[dict[str, np.ndarray]], actions: np.ndarray, rewards: np.ndarray,
                    first_sample: int = 0) -> None:
        """A whole episode: len(frames) = len(actions) + 1; transitions before `first_sample` are not sampled."""
        if len(frames) != len(actions) + 1 or len(actions) != len(rewards):
            raise ValueError(f'need len(frames) = len(actions) + 1 = len(rewards) + 1, got {len(frames)}, '
                             f'{len(actions)}, {len(rewards)}')
        ep = Episode(first_sample=int(first_sample))
        for f in frames:
            self._append_frame(ep, f)
        ep.action = [np.asarray(a, np.float32).copy() for a in actions]
        ep.reward = [float(r) for r in rewards]
        self.episodes.append(ep)
        self._open = False
        self._trim()

    def _append_frame(self, ep: Episode, obs: dict[str, np.ndarray]) -> None:
        append_frame(ep, obs)
        self._frames += 1
        self._index = None

    def _trim(self) -> None:
        while self._frames > self.capacity and len(self.episodes) > 1:
            self._frames -= len(self.episodes.pop(0))
            self._index = None

    # -- reading -----------------------------------------------------------------------------------------
    @property
    def frames(self) -> int:
        return self._frames

    def __len__(self) -> int:
        return sum(ep.transitions() for ep in self.episodes)

    def _transitions(self) -> np.ndarray:
        if self._index is None:
            rows = [(e, t) for e, ep in enumerate(self.episodes) for t in range(ep.first_sample, len(ep.action))]
            self._index = np.asarray(rows, np.int64).reshape(-1, 2)
        return self._index

    def pixels(self, ep: Episode, t: int) -> np.ndarray:
        return stack_pixels(ep, t, self.frame_stack, self.use_depth)

    def observation(self, ep: Episode, t: int) -> dict[str, np.ndarray]:
        return {'pixels': self.pixels(ep, t), 'state': ep.state[t]}

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """`batch` n-step transitions: pixels, state, action, reward (discounted n-step sum), discount
        (gamma^m), next_pixels, next_state."""
        index = self._transitions()
        if len(index) == 0:
            raise ValueError('the replay holds no transition yet')
        rows = index[rng.integers(0, len(index), batch)]
        out: dict[str, list] = {k: [] for k in ('pixels', 'state', 'action', 'reward', 'discount', 'next_pixels',
                                                'next_state')}
        for e, t in rows:
            ep = self.episodes[e]
            m = min(self.nstep, len(ep.action) - t)
            ret = sum(self.gamma ** i * ep.reward[t + i] for i in range(m))
            out['pixels'].append(self.pixels(ep, t))
            out['state'].append(ep.state[t])
            out['action'].append(ep.action[t])
            out['reward'].append(ret)
            out['discount'].append(self.gamma ** m)
            out['next_pixels'].append(self.pixels(ep, t + m))
            out['next_state'].append(ep.state[t + m])
        return {k: np.asarray(np.stack(v), np.float32 if k in ('reward', 'discount', 'action', 'state',
                                                                'next_state') else np.uint8)
                for k, v in out.items()}

    def branch_points(self, n: int, context_frames: int, rng: np.random.Generator) -> list[tuple[int, int]]:
        """n (episode, t) real states to branch imagined rollouts from: t >= context_frames - 1, so that the
        T0 frames up to t are this episode's."""
        rows = [(e, t) for e, ep in enumerate(self.episodes) for t in range(context_frames - 1, len(ep))]
        if not rows:
            raise ValueError(f'no episode with {context_frames} frames to branch from yet')
        pick = rng.integers(0, len(rows), n)
        return [rows[i] for i in pick]

    def context(self, points: list[tuple[int, int]], context_frames: int) -> dict[str, np.ndarray]:
        """The world model's context arrays (n, T0, ...) of frames t - T0 + 1 .. t of each (episode, t)."""
        eps = [(self.episodes[e], range(t - context_frames + 1, t + 1)) for e, t in points]
        return {'rgb': np.stack([[ep.rgb[s] for s in r] for ep, r in eps]),
                'depth': np.stack([[ep.depth[s] for s in r] for ep, r in eps]).astype(np.float32),
                'robot_mask': np.stack([[ep.mask[s] for s in r] for ep, r in eps]),
                'robot_mask_valid': np.ones((len(eps), context_frames), bool),
                'ee_pose': np.stack([[ep.state[s][:7] for s in r] for ep, r in eps]),
                'gripper': np.stack([[ep.state[s][7] for s in r] for ep, r in eps])}

    def stack_prefix(self, e: int, t: int) -> list[dict[str, np.ndarray]]:
        """The frames before t that the frame stack at t uses (frame_stack - 1 of them, clamped at 0), as
        observations (depth 0 = invalid), for an imagined episode branched at (e, t)."""
        ep = self.episodes[e]
        return [frame_obs(ep, max(s, 0)) for s in range(t - self.frame_stack + 1, t)]

    def windows(self, n: int, window: int, rng: np.random.Generator) -> list[dict[str, np.ndarray]]:
        """n clip-store-style windows of `window` consecutive frames (what `rodyn train-ar` trains on):
        rgb, depth, robot_mask, robot_mask_valid, ee_pose, gripper, action (the next frame's EE state; the
        last frame of an episode holds), reward."""
        rows = [(e, t) for e, ep in enumerate(self.episodes) for t in range(0, len(ep) - window + 1)]
        if not rows:
            raise ValueError(f'no episode with {window} frames yet')
        out = []
        for i in rng.integers(0, len(rows), n):
            e, t = rows[i]
            ep = self.episodes[e]
            r = range(t, t + window)
            state = np.stack([ep.state[s] for s in r])
            nxt = np.stack([ep.state[min(s + 1, len(ep) - 1)] for s in r])
            rew = np.array([ep.reward[s] if s < len(ep.reward) else 0.0 for s in r], np.float32)
            out.append({'rgb': np.stack([ep.rgb[s] for s in r]),
                        'depth': np.stack([ep.depth[s] for s in r]).astype(np.float32),
                        'robot_mask': np.stack([ep.mask[s] for s in r]),
                        'robot_mask_valid': np.ones(window, bool),
                        'ee_pose': state[:, :7].copy(), 'gripper': state[:, 7].copy(), 'action': nxt, 'reward': rew})
        return out


def frame_obs(ep: Episode, t: int) -> dict[str, np.ndarray]:
    """Frame t of an episode back as an env observation (depth 0.0 = invalid)."""
    return {'rgb': ep.rgb[t], 'depth': np.nan_to_num(ep.depth[t].astype(np.float32), nan=0.0),
            'robot_mask': ep.mask[t].astype(np.float32), 'ee_state': ep.state[t]}


def mixed_batch(real: EpisodeReplay, imagined: EpisodeReplay | None, batch: int, ratio: float,
                rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A training batch with round(batch x ratio) imagined transitions (none while the imagined replay is
    empty or absent) and the rest real; 'imagined' (batch,) bool marks which."""
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f'the imagined ratio must be in [0, 1], got {ratio}')
    n_imag = round(batch * ratio) if imagined is not None and len(imagined) > 0 else 0
    parts = []
    if batch - n_imag:
        parts.append(real.sample(batch - n_imag, rng))
    if n_imag:
        parts.append(imagined.sample(n_imag, rng))
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out['imagined'] = np.r_[np.zeros(batch - n_imag, bool), np.ones(n_imag, bool)]
    return out
