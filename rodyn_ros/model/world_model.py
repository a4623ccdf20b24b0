"""`WorldModel`: the tokenizer and the mask-guided transformer together, with the rollouts the node, the
evaluation and the downstream wings use: `start(...)` + `RolloutSession.step(actions)` (stepwise, slides
past max_future_frames) and `rollout(context, plan)` (one call, a loop over the session).
"""
from __future__ import annotations

import torch
from torch import nn

from .rollout import CacheMode, RolloutResult, RolloutSession, context_actions, pooled_mask
from .tokenizer import Tokenizer
from .transformer import WorldTransformer

__all__ = ['CacheMode', 'RolloutResult', 'RolloutSession', 'WorldModel', 'context_actions', 'pooled_mask']


class WorldModel(nn.Module):
    def __init__(self, tokenizer: Tokenizer, transformer: WorldTransformer):
        super().__init__()
        self.tokenizer, self.transformer = tokenizer, transformer
        self.data_info: dict = {}   # filled by the loader: rate_hz, resolution, action names of the training data
        tc, wc = tokenizer.cfg, transformer.cfg
        if (tc.context_tokens, tc.dynamics_tokens, tc.context_codebook, tc.dynamics_codebook) != (
                wc.context_tokens, wc.dynamics_tokens, wc.context_vocab, wc.dynamics_vocab):
            raise ValueError('transformer and tokenizer disagree on token counts or vocabularies')

    @property
    def context_frames(self) -> int:
        return self.transformer.cfg.context_frames

    def start(self, context: dict[str, torch.Tensor], n_samples: int = 1, temperature: float = 1.0,
              top_k: int | None = None, seed: int | None = 0, cache_mode: CacheMode = 'persistent',
              passes: int | None = None) -> RolloutSession:
        """Begin a stepwise rollout from T0 observed frames (B contexts x n_samples imagined futures each);
        `RolloutSession.step` then imagines one frame per action. passes=P decodes each frame in P parallel
        passes (models trained with parallel_decoding); None token by token. See `rodyn_ros.model.rollout`."""
        return RolloutSession(self, context, n_samples, temperature, top_k, seed, cache_mode, passes=passes)

    @torch.no_grad()
    def rollout(self, context: dict[str, torch.Tensor], plan: torch.Tensor, n_samples: int = 1,
                temperature: float = 1.0, top_k: int | None = None, seed: int | None = 0,
                cache_mode: CacheMode = 'persistent', passes: int | None = None) -> RolloutResult:
        """Imagine len(plan) future frames after the T0 context frames, n_samples times, in one call.

        context: rgb (B, T0, h, w, 3) uint8, depth (B, T0, h, w) metres (NaN invalid), robot_mask (B, T0, h, w),
        robot_mask_valid (B, T0), ee_pose (B, T0, 7), gripper (B, T0).
        plan: (B, H, 8) actions for frames T0-1 .. T0+H-2, i.e. the EE pose + gripper of each future frame;
        1 <= H <= max_future_frames (a `start` session slides past that).
        Deterministic for a given seed (and device). `cache_mode` exists to measure and test the cache;
        `passes` as in `start`.
        """
        horizon = plan.shape[1]
        if not 1 <= horizon <= self.transformer.cfg.max_future_frames:
            raise ValueError(f'horizon {horizon} outside 1..{self.transformer.cfg.max_future_frames} '
                             '(max_future_frames)')
        session = self.start(context, n_samples, temperature, top_k, seed, cache_mode, passes)
        return session.step(plan)
