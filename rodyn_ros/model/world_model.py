"""`WorldModel`: the tokenizer and the mask-guided transformer together, with the rollouts the node, the
evaluation and the downstream wings use: `start(...)` + `RolloutSession.step(actions)` (stepwise, slides
past max_future_frames), `rollout(context, plan)` (one call, a loop over the session) and `score(context,
plans)` (K candidate plans from one context: rewards and robot masks only, for a planner).
"""
from __future__ import annotations

import torch
from torch import nn

from .rollout import CacheMode, Outputs, RolloutResult, RolloutSession, Slide, context_actions, pooled_mask
from .tokenizer import Tokenizer
from .transformer import WorldTransformer

__all__ = ['CacheMode', 'RolloutResult', 'RolloutSession', 'WorldModel', 'context_actions', 'pooled_mask']


class WorldModel(nn.Module):
    def __init__(self, tokenizer: Tokenizer, transformer: WorldTransformer):
        super().__init__()
        self.tokenizer, self.transformer = tokenizer, transformer
        self.data_info: dict = {}   # filled by the loader: rate_hz, resolution, action names of the training data
        tc, wc = tokenizer.cfg, transformer.cfg
        if (tc.context_tokens, tc.dynamics_tokens, tc.context_codebook, tc.dynamics_vocab, tc.code_tokens,
                tc.code_vocab) != (wc.context_tokens, wc.dynamics_tokens, wc.context_vocab, wc.dynamics_vocab,
                                   wc.code_tokens, wc.code_vocab):
            raise ValueError('transformer and tokenizer disagree on token counts or vocabularies')

    @property
    def context_frames(self) -> int:
        return self.transformer.cfg.context_frames

    def start(self, context: dict[str, torch.Tensor], n_samples: int = 1, temperature: float = 1.0,
              top_k: int | None = None, seed: int | None = 0, cache_mode: CacheMode = 'persistent',
              passes: int | None = None, outputs: Outputs = 'frames', slide: Slide = 'anchored') -> RolloutSession:
        """Begin a stepwise rollout from T0 observed frames (B contexts x n_samples imagined futures each);
        `RolloutSession.step` then imagines one frame per action. passes=P decodes each frame in P parallel
        passes (models trained with parallel_decoding); None token by token. outputs='scores' decodes only the
        robot mask of each imagined frame (rewards and masks; no rgb / depth). slide: what a slide past
        max_future_frames re-encodes: 'anchored' (the imagined frames with their static scene set back to the newest
        observed frame: a fixed camera) or 'imagined' (as imagined: a camera that moves). See
        `rodyn_ros.model.rollout`."""
        return RolloutSession(self, context, n_samples, temperature, top_k, seed, cache_mode, passes=passes,
                              outputs=outputs, slide=slide)

    def _check_horizon(self, horizon: int) -> None:
        """One call imagines 1..max_future_frames frames (a `start` session slides past that)."""
        if not 1 <= horizon <= self.transformer.cfg.max_future_frames:
            raise ValueError(f'horizon {horizon} outside 1..{self.transformer.cfg.max_future_frames} '
                             '(max_future_frames)')

    @torch.no_grad()
    def rollout(self, context: dict[str, torch.Tensor], plan: torch.Tensor, n_samples: int = 1,
                temperature: float = 1.0, top_k: int | None = None, seed: int | None = 0,
                cache_mode: CacheMode = 'persistent', passes: int | None = None,
                future_masks: torch.Tensor | None = None) -> RolloutResult:
        """Imagine len(plan) future frames after the T0 context frames, n_samples times, in one call.

        context: rgb (B, T0, h, w, 3) uint8, depth (B, T0, h, w) metres (NaN invalid), robot_mask (B, T0, h, w),
        robot_mask_valid (B, T0), ee_pose (B, T0, 7), gripper (B, T0).
        plan: (B, H, 8) actions for frames T0-1 .. T0+H-2, i.e. the EE pose + gripper of each future frame;
        1 <= H <= max_future_frames (a `start` session slides past that).
        Deterministic for a given seed (and device). `cache_mode` exists to measure and test the cache;
        `passes` as in `start`. future_masks: known robot masks of the imagined frames (rendered from the arm's
        model), fed to mask guidance instead of the predicted ones (`RolloutSession.step`).
        """
        self._check_horizon(plan.shape[1])
        session = self.start(context, n_samples, temperature, top_k, seed, cache_mode, passes)
        return session.step(plan, future_masks)

    @torch.no_grad()
    def score(self, context: dict[str, torch.Tensor], plans: torch.Tensor, n_samples: int = 1,
              temperature: float = 1.0, top_k: int | None = None, seed: int | None = 0,
              passes: int | None = None) -> RolloutResult:
        """Imagine K candidate plans from one observed context, n_samples futures each, and return only what a
        planner scores them by: `reward` (1, K * n_samples, H) and the robot `mask` (1, K * n_samples, H, h, w),
        row k * n_samples + n = sample n of plan k (rgb and depth are None: never decoded).

        context: one context (B = 1), as in `rollout`; plans: (K, H, 8), H <= max_future_frames. The K plans are
        the samples of one session (the context is encoded and prefilled once), so the tokens, rewards and
        masks are those of `rollout(context, plans per sample)` with the same seed.
        """
        if context['rgb'].shape[0] != 1:
            raise ValueError(f'score takes one context (B = 1), got {context["rgb"].shape[0]}')
        if plans.dim() != 3:
            raise ValueError(f'plans must be (K, H, {self.transformer.cfg.action_dim}), got {tuple(plans.shape)}')
        k = plans.shape[0]
        self._check_horizon(plans.shape[1])
        if n_samples < 1:
            raise ValueError(f'n_samples must be >= 1, got {n_samples}')
        session = self.start(context, k * n_samples, temperature, top_k, seed, passes=passes, outputs='scores')
        return session.step(plans.repeat_interleave(n_samples, 0)[None])

