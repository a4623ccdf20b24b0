"""Robot-mask extraction for the predictor, behind one interface.

- `topic`: masks from an external segmentation node, synchronized with the colour frames like any input;
- `learned`: the small MaskNet trained by `rodyn train-mask` (shipped with the default checkpoint);
- `none`: the documented fallback when neither is available: masks are marked absent (mask_valid = false),
  exactly as for bags without a mask topic; the tokenizer then sees no mask and P_mask an empty one.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from .history import Observation
from .stats import Latency

SOURCES = ('topic', 'learned', 'none')


class MaskSource:
    name = 'none'

    def __init__(self):
        self.latency = Latency()

    def masks(self, obs: list[Observation]) -> tuple[np.ndarray, np.ndarray]:
        """(T, h, w) uint8 masks and (T,) validity for the context observations."""
        t = time.perf_counter()
        out = self._masks(obs)
        self.latency.add(time.perf_counter() - t)
        return out

    def _masks(self, obs: list[Observation]) -> tuple[np.ndarray, np.ndarray]:
        h, w = obs[0].rgb.shape[:2]
        return np.zeros((len(obs), h, w), np.uint8), np.zeros(len(obs), bool)


class TopicMaskSource(MaskSource):
    name = 'topic'

    def _masks(self, obs):
        h, w = obs[0].rgb.shape[:2]
        masks = np.stack([o.mask if o.mask is not None else np.zeros((h, w), np.uint8) for o in obs])
        return masks, np.array([o.mask is not None for o in obs])


class LearnedMaskSource(MaskSource):
    name = 'learned'

    def __init__(self, checkpoint: str | Path, device: str = 'cpu'):
        super().__init__()
        from ..model.checkpoint_kinds import load_mask_net

        self.net = load_mask_net(checkpoint, device)
        self.device = device

    def _masks(self, obs):
        rgb = torch.from_numpy(np.stack([o.rgb for o in obs])).to(self.device)
        depth = torch.from_numpy(np.stack([o.depth for o in obs])).to(self.device)
        prob = self.net.predict(rgb, depth).cpu().numpy()
        return (prob > 0.5).astype(np.uint8), np.ones(len(obs), bool)


def make_mask_source(kind: str, checkpoint: str | Path | None = None, device: str = 'cpu') -> MaskSource:
    if kind == 'topic':
        return TopicMaskSource()
    if kind == 'learned':
        if not checkpoint:
            raise ValueError("mask_source 'learned' needs mask_checkpoint")
        return LearnedMaskSource(checkpoint, device)
    if kind == 'none':
        return MaskSource()
    raise ValueError(f'mask_source must be one of {SOURCES}, got {kind!r}')
