"""The clip dataset on disk: one zarr (v2) store in the layout of Diffusion Policy's ReplayBuffer.

    data/<key>          per-frame arrays concatenated over episodes along axis 0
    meta/episode_ends   int64, exclusive end row of each episode
    meta/.zattrs        {"episodes": [per-episode info], "stats": dataset-wide normalization statistics}
    /.zattrs            format name/version, resolution, rate, action definition, key documentation

Appending is crash-safe: rows are written first, then `episode_ends`, and the episode becomes part of the
store only when meta/.zattrs (an atomic file replace) lists it. Rows past the last committed episode are
ignored by readers and truncated by the next writer, so an interrupt never leaves a half-written episode.
See docs/dataset_format.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

FORMAT = 'rodyn_clips'
FORMAT_VERSION = 1

# Keys every store has, with dtype and per-frame shape (None = image height/width).
REQUIRED_KEYS: dict[str, tuple[str, tuple]] = {
    'rgb': ('uint8', (None, None, 3)),
    'depth': ('float32', (None, None)),
    'robot_mask': ('uint8', (None, None)),
    'robot_mask_valid': ('bool', ()),
    'object_mask': ('uint8', (None, None)),
    'object_mask_valid': ('bool', ()),
    'ee_pose': ('float32', (7,)),
    'gripper': ('float32', ()),
    'action': ('float32', (8,)),
    'timestamp': ('int64', ()),
    'intrinsics': ('float32', (4,)),
}
KEY_DOCS = {
    'rgb': 'uint8 (T,H,W,3) RGB',
    'depth': 'float32 (T,H,W) metres, NaN = invalid',
    'robot_mask': 'uint8 (T,H,W) 1 = robot; only meaningful where robot_mask_valid',
    'robot_mask_valid': 'bool (T,) the frame has a robot mask',
    'object_mask': 'uint8 (T,H,W) 1 = manipulated object; only meaningful where object_mask_valid',
    'object_mask_valid': 'bool (T,) the frame has an object mask',
    'ee_pose': 'float32 (T,7) x,y,z (m), qx,qy,qz,qw of the end effector; quaternions sign-continuous',
    'gripper': 'float32 (T,) gripper joint value as recorded',
    'action': 'float32 (T,8), see attrs action_definition',
    'timestamp': 'int64 (T,) nanoseconds, header stamp of the colour frame',
    'intrinsics': 'float32 (T,4) fx, fy, cx, cy at the stored resolution',
}
LOW_DIM_STATS_KEYS = ('ee_pose', 'gripper', 'action')
_COMPRESSOR = numcodecs.Blosc(cname='zstd', clevel=3, shuffle=numcodecs.Blosc.BITSHUFFLE)


@dataclass
class EpisodeData:
    """One episode ready to append: per-frame arrays (same length) and its info (provenance, report)."""

    arrays: dict[str, np.ndarray]
    info: dict[str, Any]


class ClipStoreError(RuntimeError):
    """The store is missing, inconsistent, or incompatible with what is being appended."""


def _is_image_key(shape: tuple) -> bool:
    return len(shape) >= 2


class ClipStore:
    """Read or append to a clip store. `mode='r'` never modifies the files."""

    def __init__(self, path: str | Path, mode: str = 'r'):
        self.path = Path(path)
        if mode not in ('r', 'a'):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        if not (self.path / '.zgroup').is_file():
            raise ClipStoreError(f'{self.path} is not a clip store (no zarr group there)')
        self.mode = mode
        self.root = zarr.open_group(str(self.path), mode='r' if mode == 'r' else 'r+')
        attrs = dict(self.root.attrs)
        if attrs.get('format') != FORMAT:
            raise ClipStoreError(f'{self.path}: format is {attrs.get("format")!r}, expected {FORMAT!r}')
        if attrs.get('format_version') != FORMAT_VERSION:
            raise ClipStoreError(f'{self.path}: format_version {attrs.get("format_version")}, this code reads '
                                 f'{FORMAT_VERSION}')
        self.attrs = attrs
        self.data = self.root['data']
        self.meta = self.root['meta']
        self._load_meta()
        if mode == 'a':
            self.repair()

    # -- creation ----------------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, resolution: tuple[int, int], rate_hz: float,
               action_names: tuple[str, ...], action_definition: str, chunk_frames: int = 16,
               attrs: dict[str, Any] | None = None) -> ClipStore:
        """A new, empty store; `resolution` is (width, height)."""
        path = Path(path)
        if path.exists():
            raise ClipStoreError(f'{path} already exists')
        root = zarr.open_group(str(path), mode='w')
        root.attrs.put({
            'format': FORMAT, 'format_version': FORMAT_VERSION,
            'resolution': [int(resolution[0]), int(resolution[1])], 'rate_hz': float(rate_hz),
            'action_names': list(action_names), 'action_definition': action_definition,
            'chunk_frames': int(chunk_frames), 'keys': KEY_DOCS, **(attrs or {}),
        })
        root.create_group('data')
        meta = root.create_group('meta')
        meta.zeros('episode_ends', shape=(0,), chunks=(1024,), dtype='int64', compressor=None)
        meta.attrs.put({'episodes': [], 'stats': {}})
        return cls(path, mode='a')

    @classmethod
    def open_or_create(cls, path: str | Path, **create_kwargs: Any) -> ClipStore:
        if Path(path).exists():
            store = cls(path, mode='a')
            store.check_compatible(create_kwargs['resolution'], create_kwargs['rate_hz'],
                                   tuple(create_kwargs['action_names']))
            return store
        return cls.create(path, **create_kwargs)

    def check_compatible(self, resolution: tuple[int, int], rate_hz: float, action_names: tuple[str, ...]) -> None:
        problems = []
        if list(resolution) != self.attrs['resolution']:
            problems.append(f'resolution {list(resolution)} vs stored {self.attrs["resolution"]}')
        if not math.isclose(rate_hz, self.attrs['rate_hz']):
            problems.append(f'rate_hz {rate_hz} vs stored {self.attrs["rate_hz"]}')
        if list(action_names) != self.attrs['action_names']:
            problems.append(f'action_names {list(action_names)} vs stored {self.attrs["action_names"]}')
        if problems:
            raise ClipStoreError(f'cannot append to {self.path}: ' + '; '.join(problems))

    # -- reading -----------------------------------------------------------------------------------------
    def _load_meta(self) -> None:
        meta_attrs = dict(self.meta.attrs)
        self.episodes: list[dict[str, Any]] = list(meta_attrs.get('episodes', []))
        self.stats: dict[str, Any] = dict(meta_attrs.get('stats', {}))
        n = len(self.episodes)
        ends = np.asarray(self.meta['episode_ends'][:], dtype=np.int64)
        if ends.size < n:
            raise ClipStoreError(f'{self.path}: {n} committed episodes but only {ends.size} episode_ends')
        ends = ends[:n]
        if n and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
            raise ClipStoreError(f'{self.path}: meta/episode_ends is not strictly increasing: {ends.tolist()}')
        self.episode_ends = ends
        rows = self.n_frames
        for key, arr in self.data.arrays():
            if arr.shape[0] < rows:
                raise ClipStoreError(f'{self.path}: data/{key} has {arr.shape[0]} rows, episodes need {rows}')

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def n_frames(self) -> int:
        return int(self.episode_ends[-1]) if self.episode_ends.size else 0

    @property
    def keys(self) -> list[str]:
        return sorted(k for k, _ in self.data.arrays())

    @property
    def resolution(self) -> tuple[int, int]:
        w, h = self.attrs['resolution']
        return int(w), int(h)

    def episode_slice(self, i: int) -> slice:
        if not 0 <= i < self.n_episodes:
            raise IndexError(f'episode {i} out of range [0, {self.n_episodes})')
        start = int(self.episode_ends[i - 1]) if i > 0 else 0
        return slice(start, int(self.episode_ends[i]))

    def episode(self, i: int, keys: list[str] | None = None) -> dict[str, np.ndarray]:
        sl = self.episode_slice(i)
        return {k: self.data[k][sl] for k in (keys or self.keys)}

    # -- writing -----------------------------------------------------------------------------------------
    def _require_writable(self) -> None:
        if self.mode != 'a':
            raise ClipStoreError(f'{self.path} is opened read-only')

    def repair(self) -> int:
        """Drop rows and episode_ends left behind by an interrupted append; returns rows dropped."""
        self._require_writable()
        rows = self.n_frames
        dropped = 0
        for _, arr in self.data.arrays():
            if arr.shape[0] > rows:
                dropped = max(dropped, arr.shape[0] - rows)
                arr.resize((rows, *arr.shape[1:]))
        ends = self.meta['episode_ends']
        if ends.shape[0] > self.n_episodes:
            ends.resize((self.n_episodes,))
        return dropped

    def _check_episode(self, arrays: dict[str, np.ndarray]) -> int:
        w, h = self.resolution
        lengths = {k: len(v) for k, v in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise ClipStoreError(f'episode arrays have different lengths: {lengths}')
        n = next(iter(lengths.values()))
        if n == 0:
            raise ClipStoreError('refusing to append an empty episode')
        missing = sorted(set(REQUIRED_KEYS) - set(arrays))
        if missing:
            raise ClipStoreError(f'episode lacks required key(s) {missing}')
        existing = set(self.keys)
        if existing and existing != set(arrays):
            raise ClipStoreError(f'episode keys differ from the store: extra {sorted(set(arrays) - existing)}, '
                                 f'missing {sorted(existing - set(arrays))}')
        for key, (_dtype, shape) in REQUIRED_KEYS.items():
            want = tuple(h if i == 0 and s is None else w if s is None else s for i, s in enumerate(shape))
            got = arrays[key].shape[1:]
            if got != want:
                raise ClipStoreError(f'episode {key} has per-frame shape {got}, store expects {want}')
        return n

    def append_episode(self, arrays: dict[str, np.ndarray], info: dict[str, Any]) -> int:
        """Append one episode atomically; returns its index."""
        self._require_writable()
        self.repair()
        n = self._check_episode(arrays)
        chunk_frames = int(self.attrs.get('chunk_frames', 16))
        for key, value in arrays.items():
            value = np.asarray(value)
            if key in self.data:
                arr = self.data[key]
                if value.shape[1:] != arr.shape[1:]:
                    raise ClipStoreError(f'{key}: per-frame shape {value.shape[1:]} vs stored {arr.shape[1:]}')
                arr.append(value.astype(arr.dtype, copy=False))
            else:
                dtype = REQUIRED_KEYS[key][0] if key in REQUIRED_KEYS else value.dtype
                chunk_t = chunk_frames if _is_image_key(value.shape[1:]) else 4096
                arr = self.data.zeros(key, shape=(0, *value.shape[1:]), chunks=(chunk_t, *value.shape[1:]),
                                      dtype=dtype, compressor=_COMPRESSOR)
                arr.append(value.astype(dtype, copy=False))
        ends = self.meta['episode_ends']
        new_end = self.n_frames + n
        ends.resize((self.n_episodes,))   # drop any stale, uncommitted end
        ends.append(np.array([new_end], dtype=np.int64))
        partial = episode_stats(arrays)
        info = {**info, 'index': self.n_episodes, 'n_frames': n, 'stats_partial': partial}
        episodes = [*self.episodes, info]
        stats = aggregate_stats([e['stats_partial'] for e in episodes])
        self.meta.attrs.put({'episodes': episodes, 'stats': stats})   # the commit point
        self._load_meta()
        return self.n_episodes - 1


def _partial(x: np.ndarray) -> dict[str, Any]:
    x = np.asarray(x, dtype=np.float64)
    x = x.reshape(x.shape[0], -1) if x.ndim > 1 else x.reshape(-1, 1)
    return {'count': int(x.shape[0]), 'sum': x.sum(0).tolist(), 'sumsq': (x * x).sum(0).tolist(),
            'min': x.min(0).tolist(), 'max': x.max(0).tolist()}


def episode_stats(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Sufficient statistics of one episode, aggregated by `aggregate_stats` (cheap to keep per episode)."""
    out = {k: _partial(arrays[k]) for k in LOW_DIM_STATS_KEYS if k in arrays}
    depth = np.asarray(arrays['depth'])
    valid = depth[np.isfinite(depth)].astype(np.float64)
    out['depth'] = {'count': int(valid.size), 'sum': [float(valid.sum())], 'sumsq': [float((valid ** 2).sum())],
                    'min': [float(valid.min()) if valid.size else math.inf],
                    'max': [float(valid.max()) if valid.size else -math.inf], 'pixels': int(depth.size)}
    return out


def aggregate_stats(partials: list[dict[str, Any]]) -> dict[str, Any]:
    """Dataset-wide mean/std/min/max per dimension (depth: over valid pixels, with the valid fraction)."""
    stats: dict[str, Any] = {}
    keys = sorted({k for p in partials for k in p})
    for key in keys:
        parts = [p[key] for p in partials if key in p]
        count = sum(p['count'] for p in parts)
        if count == 0:
            continue
        s = np.sum([p['sum'] for p in parts], axis=0)
        ss = np.sum([p['sumsq'] for p in parts], axis=0)
        mean = s / count
        std = np.sqrt(np.maximum(ss / count - mean ** 2, 0.0))
        entry = {'mean': mean.tolist(), 'std': std.tolist(),
                 'min': np.min([p['min'] for p in parts], axis=0).tolist(),
                 'max': np.max([p['max'] for p in parts], axis=0).tolist(), 'count': count}
        if key == 'depth':
            entry['valid_fraction'] = count / max(1, sum(p['pixels'] for p in parts))
        stats[key] = entry
    return stats
