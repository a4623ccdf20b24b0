"""Training data of the policy: 3D Diffusion Policy's zarr layout read into memory, windows built from episode
boundaries with edge padding (diffusion_policy's sampler), and seeded batches of (observation, action chunk).

Layout read (what `rodyn export-dp3` and DP3's own Meta-World generator write): `data/point_cloud` (T,N,C)
float32 with xyz first, `data/state` (T,S), `data/action` (T,A), `meta/episode_ends` (cumulative exclusive
ends). `data/img` and `data/depth` may be present and are not read.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr

KEYS = ('point_cloud', 'state', 'action')


@dataclass
class Demos:
    """Episodes concatenated along axis 0, as in the zarr; `episode_ends` cumulative and exclusive."""
    point_cloud: np.ndarray | None      # (T, N, C) float32, or None when not loaded (state-only policies)
    state: np.ndarray                   # (T, S) float32
    action: np.ndarray                  # (T, A) float32
    episode_ends: np.ndarray            # (E,) int64
    sources: list[str] = field(default_factory=list)
    attrs: list[dict[str, Any]] = field(default_factory=list)   # root attrs of each source store

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_frames(self) -> int:
        return len(self.state)

    def episode_starts(self) -> np.ndarray:
        return np.r_[0, self.episode_ends[:-1]].astype(np.int64)


def _expand(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(paths, (str, Path)):
        paths = [p for p in str(paths).split(',') if p]
    return [Path(p) for p in paths]


def read_store(path: str | Path, with_points: bool = True) -> Demos:
    """One DP3 zarr, checked: every key present, same length, episode_ends increasing and ending at T."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f'{path}: no such DP3 store (expected a zarr folder with data/ and meta/)')
    try:
        root = zarr.open_group(str(path), mode='r')
    except (zarr.errors.GroupNotFoundError, ValueError, KeyError) as exc:
        raise ValueError(f'{path}: not a zarr group ({exc})') from exc
    keys = [k for k in KEYS if with_points or k != 'point_cloud']
    missing = [f'data/{k}' for k in keys if f'data/{k}' not in root] + \
        (['meta/episode_ends'] if 'meta/episode_ends' not in root else [])
    if missing:
        have = sorted(root['data'].array_keys()) if 'data' in root else []
        raise ValueError(f'{path}: missing {missing} (DP3 layout: data/point_cloud, data/state, data/action, '
                         f'meta/episode_ends); data/ holds {have}')
    ends = np.asarray(root['meta/episode_ends'][:], np.int64)
    arrays = {k: np.asarray(root[f'data/{k}'][:], np.float32) for k in keys}
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f'{path}: data arrays differ in length {lengths}')
    t = next(iter(lengths.values()))
    if ends.ndim != 1 or len(ends) == 0 or (np.diff(np.r_[0, ends]) <= 0).any() or ends[-1] != t:
        raise ValueError(f'{path}: meta/episode_ends must be increasing cumulative ends finishing at the '
                         f'{t} rows of data/, got {ends[:8].tolist()}{" ..." if len(ends) > 8 else ""}')
    shapes = {'point_cloud': 3, 'state': 2, 'action': 2}
    for k, v in arrays.items():
        if v.ndim != shapes[k]:
            raise ValueError(f'{path}: data/{k} must have {shapes[k]} dimensions, got shape {v.shape}')
        if not np.isfinite(v).all():
            raise ValueError(f'{path}: data/{k} holds NaN or inf values')
    if with_points and arrays['point_cloud'].shape[2] < 3:
        raise ValueError(f'{path}: data/point_cloud needs xyz first (C >= 3), got shape '
                         f'{arrays["point_cloud"].shape}')
    return Demos(arrays.get('point_cloud'), arrays['state'], arrays['action'], ends, [str(path)],
                 [dict(root.attrs)])


def load_demos(paths: str | Path | Sequence[str | Path], with_points: bool = True) -> Demos:
    """One or several DP3 stores (a list or a comma-separated string) as one set of episodes."""
    stores = [read_store(p, with_points) for p in _expand(paths)]
    if not stores:
        raise ValueError('no DP3 store given')
    first = stores[0]
    for s in stores[1:]:
        for k in KEYS:
            a, b = getattr(first, k), getattr(s, k)
            if a is not None and b is not None and a.shape[1:] != b.shape[1:]:
                raise ValueError(f'{s.sources[0]}: data/{k} has per-frame shape {b.shape[1:]}, '
                                 f'{first.sources[0]} has {a.shape[1:]}')
    offsets = np.cumsum([0] + [s.n_frames for s in stores[:-1]])

    def cat(k: str) -> np.ndarray | None:
        return None if getattr(first, k) is None else np.concatenate([getattr(s, k) for s in stores])

    return Demos(cat('point_cloud'), cat('state'), cat('action'),
                 np.concatenate([s.episode_ends + o for s, o in zip(stores, offsets)]),
                 [p for s in stores for p in s.sources], [a for s in stores for a in s.attrs])


def window_indices(episode_ends: np.ndarray, sequence_length: int, pad_before: int = 0, pad_after: int = 0,
                   episodes: Sequence[int] | None = None) -> np.ndarray:
    """(n_windows, sequence_length) frame indices of every window, as diffusion_policy's `create_indices`:
    in an episode of L frames, windows start at -pad_before .. L - sequence_length + pad_after, and indices
    before the episode's first frame or past its last repeat that frame (edge padding).

    episodes: the episode numbers to take windows from (default all)."""
    if sequence_length < 1 or pad_before < 0 or pad_after < 0:
        raise ValueError(f'need sequence_length >= 1 and pads >= 0, got {sequence_length}, {pad_before}, '
                         f'{pad_after}')
    if pad_before >= sequence_length or pad_after >= sequence_length:
        raise ValueError(f'pads ({pad_before}, {pad_after}) must be shorter than the window ({sequence_length})')
    ends = np.asarray(episode_ends, np.int64)
    starts = np.r_[0, ends[:-1]]
    rows = []
    offsets = np.arange(sequence_length)
    for e in (range(len(ends)) if episodes is None else episodes):
        s, length = int(starts[e]), int(ends[e] - starts[e])
        first = np.arange(-pad_before, length - sequence_length + pad_after + 1)
        if len(first):
            rows.append(np.clip(first[:, None] + offsets, 0, length - 1) + s)
    return np.concatenate(rows) if rows else np.zeros((0, sequence_length), np.int64)


def split_episodes(n_episodes: int, val_episodes: int, seed: int) -> tuple[list[int], list[int]]:
    """(train, val) episode numbers: `val_episodes` drawn at random (seeded); at least one stays for training."""
    if not 0 <= val_episodes < n_episodes:
        raise ValueError(f'val_episodes must be in [0, {n_episodes - 1}] for {n_episodes} episodes, '
                         f'got {val_episodes}')
    order = np.random.default_rng(seed).permutation(n_episodes)
    val = sorted(int(e) for e in order[:val_episodes])
    return [e for e in range(n_episodes) if e not in set(val)], val


class WindowSampler:
    """Batches of windows for the policy: observations of the first `n_obs_steps` frames of each window,
    the actions of all `horizon` frames. DP3's pads: n_obs_steps - 1 before, n_action_steps - 1 after."""

    def __init__(self, demos: Demos, horizon: int, n_obs_steps: int, n_action_steps: int,
                 episodes: Sequence[int] | None = None, with_points: bool = True):
        if n_obs_steps > horizon or n_obs_steps - 1 + n_action_steps > horizon:
            raise ValueError(f'n_obs_steps ({n_obs_steps}) - 1 + n_action_steps ({n_action_steps}) must fit in '
                             f'the horizon ({horizon})')
        self.demos, self.n_obs_steps, self.with_points = demos, n_obs_steps, with_points
        self.windows = window_indices(demos.episode_ends, horizon, n_obs_steps - 1, n_action_steps - 1, episodes)

    def __len__(self) -> int:
        return len(self.windows)

    def batch(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        idx = self.windows[rows]
        obs = idx[:, :self.n_obs_steps]
        out = {'state': self.demos.state[obs], 'action': self.demos.action[idx]}
        if self.with_points:
            out['point_cloud'] = self.demos.point_cloud[obs]
        return out

    def draw(self, step: int, batch_size: int, seed: int) -> dict[str, np.ndarray]:
        """The batch of optimizer step `step`: a function of (seed, step) only, so a resumed run draws the
        same batches. Without replacement when there are enough windows."""
        if not len(self):
            raise ValueError('no training windows: every episode is shorter than the padded window')
        rng = np.random.default_rng([seed, step])
        n = len(self)
        rows = rng.permutation(n)[:batch_size] if n >= batch_size else rng.integers(0, n, batch_size)
        return self.batch(rows)
