"""`WorldModel`: the tokenizer and the mask-guided transformer together, with the rollout the node serves.

A rollout encodes T0 observed frames once (context tokens + the context memory of the dynamics pair), then
for each future frame samples its dynamic tokens autoregressively with a persistent KV cache (the prefix is
never re-run), decodes the frame with the dynamics decoder and feeds the next transition token.
For future frames, the mask m_t inside [S_t] is the model's own predicted mask of that frame (there is no
observation to extract it from); for context frames it is the observed mask.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from .tokenizer import Tokenizer
from .transformer import WorldTransformer

CacheMode = Literal['persistent', 'reprefill', 'none']


@dataclass
class RolloutResult:
    rgb: torch.Tensor          # (B, N, H, h, w, 3) uint8
    depth: torch.Tensor | None  # (B, N, H, h, w) metres, NaN invalid
    mask: torch.Tensor | None   # (B, N, H, h, w) robot-mask probability
    tokens: torch.Tensor       # (B, N, H, Nd) dynamic token ids
    reward: torch.Tensor | None  # (B, N, H) predicted reward of each planned action


def context_actions(context: dict[str, torch.Tensor]) -> torch.Tensor:
    """Actions of the transitions inside the context: a_t = [ee_pose[t+1], gripper[t+1]], t < T0 - 1."""
    state = torch.cat([context['ee_pose'].float(), context['gripper'].float()[..., None]], dim=-1)
    return state[:, 1:]


def pooled_mask(mask: torch.Tensor, valid: torch.Tensor | None, size: int) -> torch.Tensor:
    """(B, T, H, W) mask (0/1 or probabilities) -> (B, T, size, size) area-pooled; invalid frames are zeros."""
    b, t = mask.shape[:2]
    m = F.adaptive_avg_pool2d(mask.float().reshape(b * t, 1, *mask.shape[2:]), size).view(b, t, size, size)
    if valid is not None:
        m = m * valid.float()[:, :, None, None]
    return m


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

    def _sample(self, logits: torch.Tensor, temperature: float, top_k: int | None,
                gen: torch.Generator | None) -> torch.Tensor:
        if temperature <= 0:
            return logits.argmax(-1)
        logits = logits.float() / temperature
        if top_k:
            kth = torch.topk(logits, min(top_k, logits.shape[-1]), dim=-1).values[..., -1:]
            logits = logits.masked_fill(logits < kth, float('-inf'))
        probs = torch.softmax(logits, dim=-1)
        return torch.multinomial(probs.cpu() if gen is not None and gen.device.type == 'cpu' else probs, 1,
                                 generator=gen).squeeze(-1).to(logits.device)

    @torch.no_grad()
    def rollout(self, context: dict[str, torch.Tensor], plan: torch.Tensor, n_samples: int = 1,
                temperature: float = 1.0, top_k: int | None = None, seed: int | None = 0,
                cache_mode: CacheMode = 'persistent') -> RolloutResult:
        """Imagine len(plan) future frames after the T0 context frames, n_samples times.

        context: rgb (B, T0, h, w, 3) uint8, depth (B, T0, h, w) metres (NaN invalid), robot_mask (B, T0, h, w),
        robot_mask_valid (B, T0), ee_pose (B, T0, 7), gripper (B, T0).
        plan: (B, H, 8) actions for frames T0-1 .. T0+H-2, i.e. the EE pose + gripper of each future frame.
        Deterministic for a given seed (and device). `cache_mode` exists to measure and test the cache.
        """
        tok, tr = self.tokenizer, self.transformer
        cfg = tr.cfg
        t0 = context['rgb'].shape[1]
        if t0 != cfg.context_frames:
            raise ValueError(f'the model was trained with {cfg.context_frames} context frames, got {t0}')
        horizon = plan.shape[1]
        if not 1 <= horizon <= cfg.max_future_frames:
            raise ValueError(f'horizon {horizon} outside 1..{cfg.max_future_frames} (max_future_frames)')
        device = next(self.parameters()).device
        context = {k: v.to(device) for k, v in context.items()}
        b = context['rgb'].shape[0]
        gen = torch.Generator(device='cpu').manual_seed(seed) if seed is not None else None
        enc, memory = tok.encode_context(tok.prepare(context))
        rep = n_samples
        ctx_ids = enc.ids.repeat_interleave(rep, 0)
        memory = memory.repeat_interleave(rep, 0)
        actions = torch.cat([context_actions(context), plan.to(device).float()], dim=1).repeat_interleave(rep, 0)
        masks = pooled_mask(context['robot_mask'], context['robot_mask_valid'], cfg.mask_size).repeat_interleave(
            rep, 0)
        bn = b * rep
        prefix = []
        for t in range(t0):
            prefix += [tr.embed_context(ctx_ids[:, t]), tr.transition(actions[:, t], masks[:, t])]
        prefix = torch.cat(prefix, dim=1)
        seq = [prefix]                     # everything fed so far (for the reprefill / none modes)
        cache = tr.new_cache(bn) if cache_mode != 'none' else None
        h = self._feed(prefix, seq, cache, cache_mode, first=True)
        tokens = torch.zeros(bn, horizon, cfg.dynamics_tokens, dtype=torch.long, device=device)
        frames, rewards = [], []
        rewards.append(tr.predict_reward(h))
        for k in range(horizon):
            if cache_mode == 'reprefill' and k > 0:
                cache.reset()
                h = self._feed(torch.cat(seq, 1), seq, cache, 'persistent', first=True, record=False)
            for j in range(cfg.dynamics_tokens):
                ids = self._sample(tr.logits(h), temperature, top_k, gen)
                tokens[:, k, j] = ids
                if j < cfg.dynamics_tokens - 1:
                    h = self._feed(tr.embed_dynamics(ids[:, None], j), seq, cache, cache_mode)
            last = tr.embed_dynamics(tokens[:, k, -1:], cfg.dynamics_tokens - 1)
            need_frame = cfg.mask_guidance or k == horizon - 1
            if need_frame:
                frames.append(self._decode(tokens[:, k:k + 1], memory))
            if k < horizon - 1:
                if cfg.mask_guidance:
                    m = pooled_mask(frames[-1]['mask'], None, cfg.mask_size)[:, 0]
                else:
                    m = None
                s = tr.transition(actions[:, t0 + k], m)
                h = self._feed(torch.cat([last, s], dim=1), seq, cache, cache_mode)
                rewards.append(tr.predict_reward(h))
        if not cfg.mask_guidance:   # no frame was needed inside the loop: decode all at once
            frames = [self._decode(tokens, memory)]
        phys = {key: torch.cat([f[key] for f in frames], dim=1) for key in frames[0]}
        shape = (b, rep, horizon)
        reward = torch.stack(rewards, 1).view(*shape) if rewards[0] is not None else None
        return RolloutResult(
            rgb=phys['rgb'].view(*shape, *phys['rgb'].shape[2:]),
            depth=phys['depth'].view(*shape, *phys['depth'].shape[2:]) if 'depth' in phys else None,
            mask=phys['mask'].view(*shape, *phys['mask'].shape[2:]) if 'mask' in phys else None,
            tokens=tokens.view(*shape, cfg.dynamics_tokens), reward=reward)

    def _feed(self, x: torch.Tensor, seq: list[torch.Tensor], cache, mode: CacheMode, first: bool = False,
              record: bool = True) -> torch.Tensor:
        """Feed embedded tokens; returns the hidden state of the last one."""
        if record and not first:
            seq.append(x)
        if mode == 'none':
            return self.transformer.hidden(torch.cat(seq, 1))[:, -1]
        return self.transformer.step(x, cache)

    def _decode(self, ids: torch.Tensor, memory: torch.Tensor) -> dict[str, torch.Tensor]:
        z = self.tokenizer.dynamics_embed(ids)
        return self.tokenizer.to_physical(self.tokenizer.decode_dynamics(z, memory))
