"""Training windows from a clip store: T0 context frames + K future frames, split by episode.

Each window lies inside one episode; reading one decompresses only the chunks it touches, so training
never loads the whole store. Works as a torch map-style dataset (`__len__` / `__getitem__`) without
importing torch.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .clip_store import ClipStore

Split = Literal['train', 'val', 'all']


def split_score(uid: str, seed: int) -> float:
    """A stable pseudo-random number in [0, 1) per episode: the split never changes when episodes are added."""
    digest = hashlib.sha1(f'{seed}:{uid}'.encode()).digest()
    return int.from_bytes(digest[:8], 'big') / 2 ** 64


def episode_splits(store: ClipStore, val_fraction: float, seed: int = 0) -> dict[str, list[int]]:
    """Episodes per split. An explicit `split` in an episode's info wins; the rest go to val when their
    score is below `val_fraction` (at least one val episode when there are two or more and none is explicit)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f'val_fraction must be in [0, 1), got {val_fraction}')
    train, val = [], []
    free = []
    for i, info in enumerate(store.episodes):
        explicit = info.get('split')
        if explicit == 'val':
            val.append(i)
        elif explicit == 'train':
            train.append(i)
        else:
            free.append((split_score(str(info.get('uid', i)), seed), i))
    for score, i in free:
        (val if score < val_fraction else train).append(i)
    if not val and val_fraction > 0 and len(free) >= 2:
        _, first = min(free)
        train.remove(first)
        val.append(first)
    return {'train': sorted(train), 'val': sorted(val), 'all': list(range(store.n_episodes))}


@dataclass(frozen=True)
class Window:
    episode: int
    start: int   # row in the store


class ClipDataset:
    """Windows of `context_frames + future_frames` consecutive frames.

    Items are dicts of numpy arrays with a leading time axis of length T = T0 + K, plus `episode` and
    `start` (the frame index inside the episode).
    """

    def __init__(self, path: str | Path, context_frames: int = 2, future_frames: int = 8, split: Split = 'train',
                 val_fraction: float = 0.1, seed: int = 0, stride: int = 1, keys: list[str] | None = None):
        if context_frames < 1 or future_frames < 0 or stride < 1:
            raise ValueError(f'need context_frames >= 1, future_frames >= 0, stride >= 1; got {context_frames}, '
                             f'{future_frames}, {stride}')
        self.store = ClipStore(path, mode='r')
        self.window = context_frames + future_frames
        self.context_frames = context_frames
        self.future_frames = future_frames
        self.keys = list(keys) if keys is not None else self.store.keys
        unknown = sorted(set(self.keys) - set(self.store.keys))
        if unknown:
            raise KeyError(f'unknown key(s) {unknown}; the store has {self.store.keys}')
        self.episodes = episode_splits(self.store, val_fraction, seed)[split]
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
        item = {k: a[w.start:w.start + self.window] for k, a in self._arrays.items()}
        item['episode'] = np.int64(w.episode)
        item['start'] = np.int64(w.start - self.store.episode_slice(w.episode).start)
        return item
