"""Training windows from one or several clip stores: T0 context frames + K future frames, split by episode.

Each window lies inside one episode; reading one decompresses only the chunks it touches, so training
never loads the whole store. Works as a torch map-style dataset (`__len__` / `__getitem__`) without
importing torch. Several stores (one per writer: the lock-free way to convert on many processes or
machines) read as one dataset: pass a list of paths, a comma-separated string, or a glob.
"""
from __future__ import annotations

import glob
import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .clip_store import ClipStore, ClipStoreError, EpisodeRows, aggregate_stats

Split = Literal['train', 'val', 'all']
Origin = Literal['real', 'imagined', 'all']
ORIGINS = ('real', 'imagined', 'all')
DataSpec = str | Path | Sequence[str | Path]


def resolve_stores(data: DataSpec) -> list[Path]:
    """The store paths `data` names: a path, a list of paths, 'a.zarr,b.zarr', or a glob ('runs/*.zarr').

    Order is kept (a glob's matches are sorted); a pattern that matches nothing or a repeated store is an
    error, so a typo never silently trains on less data."""
    items = [data] if isinstance(data, (str, Path)) else list(data)
    paths: list[Path] = []
    for item in items:
        split = isinstance(item, str) and not Path(item).exists()
        parts = [p.strip() for p in item.split(',')] if split else [str(item)]
        for part in parts:
            if not part:
                continue
            if glob.has_magic(part) and not Path(part).exists():
                matches = sorted(glob.glob(part))
                if not matches:
                    raise ClipStoreError(f'no clip store matches {part!r}')
                paths.extend(Path(m) for m in matches)
            else:
                paths.append(Path(part))
    if not paths:
        raise ClipStoreError(f'no clip store given (got {data!r})')
    seen = set()
    for p in paths:
        key = p.resolve()
        if key in seen:
            raise ClipStoreError(f'{p} is named twice')
        seen.add(key)
    return paths


class _ConcatArray:
    """Read-only rows of one key over several stores, indexed by global row (int or contiguous slice)."""

    def __init__(self, arrays: list[Any], offsets: np.ndarray):
        self.arrays, self.offsets = arrays, offsets   # offsets[i] = first global row of store i; last = total
        self.dtype = arrays[0].dtype
        self.shape = (int(offsets[-1]), *arrays[0].shape[1:])

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index: int | slice) -> np.ndarray:
        n = self.shape[0]
        if isinstance(index, slice):
            start, stop, step = index.indices(n)
            if step != 1:
                raise IndexError('only contiguous row slices are supported')
            parts = []
            i = int(np.searchsorted(self.offsets, start, side='right')) - 1
            while start < stop:
                hi = min(stop, int(self.offsets[i + 1]))
                parts.append(self.arrays[i][start - self.offsets[i]:hi - self.offsets[i]])
                start, i = hi, i + 1
            return np.concatenate(parts) if parts else self.arrays[0][0:0]
        index = int(index)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f'row {index} out of range [0, {n})')
        i = int(np.searchsorted(self.offsets, index, side='right')) - 1
        return self.arrays[i][index - int(self.offsets[i])]


class MultiClipStore(EpisodeRows):
    """Several clip stores read as one: episodes and committed rows concatenated in the order given.

    Offers the read side of ClipStore (`episodes`, `episode_slice`, `episode`, `data[key][rows]`, `keys`,
    `stats`, `attrs`, `resolution`, `n_frames`). The stores must agree on resolution, rate and action
    definition; `keys` are the keys every store has."""

    def __init__(self, paths: Sequence[str | Path]):
        self.stores = [ClipStore(p, mode='r') for p in paths]
        first = self.stores[0]
        for st in self.stores[1:]:
            problems = [f'{k} {st.attrs.get(k)!r} vs {first.attrs.get(k)!r}'
                        for k in ('resolution', 'action_names', 'action_definition')
                        if st.attrs.get(k) != first.attrs.get(k)]
            if not math.isclose(float(st.attrs['rate_hz']), float(first.attrs['rate_hz'])):
                problems.append(f'rate_hz {st.attrs["rate_hz"]} vs {first.attrs["rate_hz"]}')
            if problems:
                raise ClipStoreError(f'{st.path} cannot be read together with {first.path}: ' + '; '.join(problems))
        self.path = first.path
        self.paths = [st.path for st in self.stores]
        self.attrs = {**first.attrs, 'stores': [str(p) for p in self.paths]}
        self.episodes: list[dict[str, Any]] = []
        ends, row0, self.episode_store = [], 0, []
        offsets = [0]
        for k, st in enumerate(self.stores):
            self.episodes.extend({**e, 'store': str(st.path)} for e in st.episodes)
            ends.extend((st.episode_ends + row0).tolist())
            self.episode_store.extend([k] * st.n_episodes)
            row0 += st.n_frames
            offsets.append(row0)
        self.episode_ends = np.asarray(ends, dtype=np.int64)
        self.offsets = np.asarray(offsets, dtype=np.int64)
        self.keys = sorted(set.intersection(*(set(st.keys) for st in self.stores)))
        self.data = {k: _ConcatArray([st.data[k] for st in self.stores], self.offsets) for k in self.keys}
        self.stats = aggregate_stats([e['stats_partial'] for e in self.episodes if 'stats_partial' in e])

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def n_frames(self) -> int:
        return int(self.offsets[-1])

    @property
    def resolution(self) -> tuple[int, int]:
        return self.stores[0].resolution



def open_stores(data: DataSpec) -> ClipStore | MultiClipStore:
    """One read-only ClipStore for a single path, a MultiClipStore for several."""
    paths = resolve_stores(data)
    return ClipStore(paths[0], mode='r') if len(paths) == 1 else MultiClipStore(paths)


def episode_origin(info: dict[str, Any]) -> str:
    """'imagined' for episodes `rodyn synthesize` wrote (info `imagined: true`), else 'real'."""
    return 'imagined' if info.get('imagined') else 'real'


def origin_episodes(store: ClipStore | MultiClipStore, origin: Origin = 'all') -> list[int]:
    """Indices of the episodes of one origin: real, imagined or all."""
    if origin not in ORIGINS:
        raise ValueError(f'origin must be one of {ORIGINS}, got {origin!r}')
    return [i for i, info in enumerate(store.episodes) if origin == 'all' or episode_origin(info) == origin]


def split_score(uid: str, seed: int) -> float:
    """A stable pseudo-random number in [0, 1) per episode: the split never changes when episodes are added."""
    digest = hashlib.sha1(f'{seed}:{uid}'.encode()).digest()
    return int.from_bytes(digest[:8], 'big') / 2 ** 64


def episode_splits(store: ClipStore | MultiClipStore, val_fraction: float, seed: int = 0) -> dict[str, list[int]]:
    """Episodes per split. An explicit `split` in an episode's info wins; the rest go to val when their
    score is below `val_fraction` (at least one val episode when there are two or more and none is explicit:
    the lowest-scoring key's episodes, together, where that leaves a train episode)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f'val_fraction must be in [0, 1), got {val_fraction}')
    train, val = [], []
    free, keys = [], {}
    for i, info in enumerate(store.episodes):
        explicit = info.get('split')
        if explicit == 'val':
            val.append(i)
        elif explicit == 'train':
            train.append(i)
        else:
            # `split_key` (imagined episodes: their source's uid) keeps derived episodes in their source's split
            keys[i] = str(info.get('split_key', info.get('uid', i)))
            free.append((split_score(keys[i], seed), i))
    for score, i in free:
        (val if score < val_fraction else train).append(i)
    if not val and val_fraction > 0 and len(free) >= 2:
        _, first = min(free)
        # the episodes sharing a key (copies, imagined episodes of one source) move together; one key alone
        # cannot be split without a leak, and then one episode moves as before (val is never empty)
        group = [i for _, i in free if keys[i] == keys[first]]
        for i in group if len(group) < len(train) else [first]:
            train.remove(i)
            val.append(i)
    return {'train': sorted(train), 'val': sorted(val), 'all': list(range(store.n_episodes))}


@dataclass(frozen=True)
class Window:
    episode: int
    start: int   # row in the store


class ClipDataset:
    """Windows of `context_frames + future_frames` consecutive frames.

    Items are dicts of numpy arrays with a leading time axis of length T = T0 + K, plus `episode` and
    `start` (the frame index inside the episode). `path` is one store, or several read as one dataset
    (a list, 'a.zarr,b.zarr' or a glob; see `resolve_stores`): then `episode` counts over all of them in
    the order given and `store` is a MultiClipStore. `origin` keeps the real episodes, the imagined ones
    (written by `rodyn synthesize`), or all; the split is decided before it, so it does not move episodes.
    """

    def __init__(self, path: DataSpec, context_frames: int = 2, future_frames: int = 8, split: Split = 'train',
                 val_fraction: float = 0.1, seed: int = 0, stride: int = 1, keys: list[str] | None = None,
                 origin: Origin = 'all'):
        if context_frames < 1 or future_frames < 0 or stride < 1:
            raise ValueError(f'need context_frames >= 1, future_frames >= 0, stride >= 1; got {context_frames}, '
                             f'{future_frames}, {stride}')
        self.store = open_stores(path)
        self.window = context_frames + future_frames
        self.context_frames = context_frames
        self.future_frames = future_frames
        self.keys = list(keys) if keys is not None else self.store.keys
        unknown = sorted(set(self.keys) - set(self.store.keys))
        if unknown:
            raise KeyError(f'unknown key(s) {unknown}; the store has {self.store.keys}')
        keep = set(origin_episodes(self.store, origin))
        self.episodes = [i for i in episode_splits(self.store, val_fraction, seed)[split] if i in keep]
        self.windows: list[Window] = []
        for ep in self.episodes:
            sl = self.store.episode_slice(ep)
            for s in range(sl.start, sl.stop - self.window + 1, stride):
                self.windows.append(Window(ep, s))
        self._arrays = {k: self.store.data[k] for k in self.keys}

    @property
    def stats(self) -> dict:
        return self.store.stats

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if not -len(self) <= i < len(self):
            raise IndexError(f'window {i} out of range [0, {len(self)})')
        w = self.windows[i]
        # store.data reads check their chunks: a damaged one is a ClipStoreError naming the store and frames
        item = {k: a[w.start:w.start + self.window] for k, a in self._arrays.items()}
        item['episode'] = np.int64(w.episode)
        item['start'] = np.int64(w.start - self.store.episode_slice(w.episode).start)
        return item
