"""The mask-guided autoregressive transformer (paper section III-B), LLaMA style, with a persistent KV cache.

Sequence for T0 context and K future frames (T = T0 + K):

    Z_1^c [S_1] Z_2^c [S_2] ... Z_T0^c [S_T0] Z_{T0+1}^d [S_{T0+1}] ... Z_T^d

[S_t] = S_base + P_act(a_t) + P_mask(m_t): the transition from frame t to t+1, carrying the action taken at t
(normalized with the dataset statistics) and the robot mask of frame t. Cross-entropy is applied to the
dynamic tokens only; context tokens are a read-only prompt. `[E]` pads sequences with fewer future frames.
An optional reward head reads the hidden state at each [S_t] (reward of the transition t -> t+1).

Parallel decoding (`parallel_decoding: true`, issue 13): besides the next-token stream above, training adds a
masked "query" copy of every future frame after the sequence: the frame's Nd slots at the same RoPE positions as
its tokens, some holding their token and the rest a learned [M] embedding (MaskGIT's cosine schedule of masked
fractions). A query block sees the clean sequence up to and including the [S_t] before its frame, and itself
bidirectionally, never other query blocks; the clean stream never sees a query block, so its next-token loss is
the plain model's. Loss: cross-entropy at the [M] slots. A rollout can then fill a frame's Nd tokens in a few
passes (`RolloutSession(passes=P)`) instead of Nd sequential single-token steps.
Read top to bottom: config, RoPE, attention with cache, block, mask encoder, model (forward, then the
incremental `step` the rollout uses).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from .layers import RMSNorm, SwiGLU
from .shift_predictor import SHIFT_TARGETS, ShiftPredictor


@dataclass
class TransformerConfig:
    width: int = 256
    depth: int = 6
    heads: int = 8
    mlp_ratio: float = 2.67
    dropout: float = 0.0
    mask_guidance: bool = True     # P_mask on (the paper) or off (ablation)
    mask_size: int = 16            # P_mask reads the mask pooled to mask_size x mask_size
    reward_head: bool = True     # used only when the store has rewards
    reward_scale: float = 1.0    # rewards are regressed in units of this (set to their std when training starts)
    rope_base: float = 10000.0
    max_future_frames: int = 8
    parallel_decoding: bool = False  # also train the masked query stream (module docstring): P-pass decoding
    parallel_weight: float = 1.0     # weight of the query stream's cross-entropy in the loss
    # Set from the tokenizer and the dataset when training starts:
    context_frames: int = 2
    context_tokens: int = 64
    dynamics_tokens: int = 16
    context_vocab: int = 1024
    dynamics_vocab: int = 1024
    # the tokenizer's object_code: the last code_tokens of a future frame's tokens code the object's shift, with ids in
    # the vocabulary's last code_vocab entries; the others are the codebook's. Each slot's logits are limited to its
    # own kind, so a rollout never draws a codebook id where a shift goes, or the reverse.
    code_tokens: int = 0
    code_vocab: int = 0
    # The sampling temperature of those slots (never above the rollout's; 0: the most likely shift). A still object
    # moved by a sampled shift costs more than a moved one left in place: sampled at the rollout's temperature 1,
    # still objects fell from 84 to 61 dB (docs/model.md "A coded shift").
    code_temperature: float = 0.0
    # model.shift_predictor (needs the two code tokens): the code slots are predicted by `ShiftPredictor` from the
    # object layer, the mask and the action (model/shift_predictor.py), not drawn from the logits
    shift_predictor: bool = False
    shift_width: int = 32              # its conv channels
    shift_target: str = 'step'         # what it predicts: 'step' (the shift's change out of each frame, added up) or
                                       #   'total' (the shift from the reference itself, every frame on its own)
    shift_delta_std: list[float] = field(default_factory=lambda: [1.0] * 8)   # spread of a_t - state_t (set
                                                                                #   from the training data)
    action_dim: int = 8
    action_mean: list[float] = field(default_factory=lambda: [0.0] * 8)
    action_std: list[float] = field(default_factory=lambda: [1.0] * 8)

    def __post_init__(self) -> None:
        from . import limits as L  # bounds documented there; checked first so nothing below can divide by 0
        L.check_int('width', self.width, 1, L.MAX_WIDTH)
        L.check_int('depth', self.depth, 1, L.MAX_LAYERS)
        L.check_int('heads', self.heads, 1, min(L.MAX_HEADS, self.width))
        L.check_float('mlp_ratio', self.mlp_ratio, 0.0, L.MAX_MLP_RATIO, lo_open=True)
        if int(self.width * self.mlp_ratio) < 1:
            raise ValueError(f'width {self.width} * mlp_ratio {self.mlp_ratio} gives an empty MLP')
        L.check_float('dropout', self.dropout, 0.0, 0.99)
        L.check_int('mask_size', self.mask_size, 1, L.MAX_RESOLUTION)
        L.check_float('reward_scale', self.reward_scale, 0.0, L.MAX_ABS_VALUE, lo_open=True)
        L.check_float('rope_base', self.rope_base, 1.0, 1e12, lo_open=True)
        L.check_int('max_future_frames', self.max_future_frames, 1, L.MAX_FRAMES)
        L.check_float('parallel_weight', self.parallel_weight, 0.0, L.MAX_ABS_VALUE)
        L.check_int('context_frames', self.context_frames, 1, L.MAX_FRAMES)
        L.check_int('context_tokens', self.context_tokens, 1, L.MAX_TOKENS)
        L.check_int('dynamics_tokens', self.dynamics_tokens, 1, L.MAX_TOKENS)
        L.check_int('context_vocab', self.context_vocab, 1, L.MAX_CODEBOOK)
        L.check_int('dynamics_vocab', self.dynamics_vocab, 1, L.MAX_CODEBOOK)
        L.check_int('code_tokens', self.code_tokens, 0, self.dynamics_tokens - 1)
        L.check_int('code_vocab', self.code_vocab, 0, self.dynamics_vocab - 1)
        L.check_float('code_temperature', self.code_temperature, 0.0, L.MAX_ABS_VALUE)
        if (self.code_tokens == 0) != (self.code_vocab == 0):
            raise ValueError(f'code_tokens {self.code_tokens} and code_vocab {self.code_vocab}: both or neither')
        L.check_int('action_dim', self.action_dim, 1, L.MAX_ACTION_DIM)
        L.check_int('shift_width', self.shift_width, 1, L.MAX_WIDTH)
        if self.shift_target not in SHIFT_TARGETS:
            raise ValueError(f'shift_target {self.shift_target!r} is not one of {SHIFT_TARGETS}')
        if self.shift_predictor and not self.mask_guidance:
            raise ValueError('shift_predictor reads the robot mask m_t that mask guidance feeds: it needs '
                             'mask_guidance')
        L.check_floats('shift_delta_std', self.shift_delta_std, 0.0, L.MAX_ABS_VALUE)
        if len(self.shift_delta_std) != self.action_dim:
            raise ValueError(f'shift_delta_std needs {self.action_dim} values')
        L.check_floats('action_mean', self.action_mean, -L.MAX_ABS_VALUE, L.MAX_ABS_VALUE)
        L.check_floats('action_std', self.action_std, 0.0, L.MAX_ABS_VALUE)
        if self.max_len > L.MAX_SEQUENCE:
            raise ValueError(f'sequence length {self.max_len} (context_frames * (context_tokens + 1) + '
                             f'max_future_frames * (dynamics_tokens + 1)) exceeds {L.MAX_SEQUENCE}')
        if self.width % self.heads or (self.width // self.heads) % 2:
            raise ValueError(f'width {self.width} / heads {self.heads} must give an even head size')
        if len(self.action_mean) != self.action_dim or len(self.action_std) != self.action_dim:
            raise ValueError(f'action_mean / action_std need {self.action_dim} values')

    @property
    def pad_id(self) -> int:
        return self.context_vocab + self.dynamics_vocab

    @property
    def max_len(self) -> int:
        return self.context_frames * (self.context_tokens + 1) + self.max_future_frames * (self.dynamics_tokens + 1)


def rope_tables(length: int, head_dim: int, base: float, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    inv = 1.0 / (base ** (torch.arange(0, head_dim, 2, device=device).float() / head_dim))
    ang = torch.outer(torch.arange(length, device=device).float(), inv)
    return ang.cos(), ang.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x (B, H, L, D) with tables (L, D/2): rotate pairs (x[2i], x[2i+1])."""
    x1, x2 = x[..., 0::2], x[..., 1::2]
    out = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
    return out.flatten(-2).type_as(x)


class KVCache:
    """Keys and values of everything fed so far, written in place: one (B, H, max_len, D) tensor per layer
    for keys (`k[layer]`) and one for values (`v[layer]`). Separate tensors per layer (not one tensor sliced per
    layer) let a compiled fixed-shape decode step (`fast_decode`) update each layer's cache in place without
    copying it."""

    def __init__(self, layers: int, batch: int, heads: int, max_len: int, head_dim: int, device, dtype):
        shape = (batch, heads, max_len, head_dim)
        self.k = [torch.zeros(shape, device=device, dtype=dtype) for _ in range(layers)]
        self.v = [torch.zeros(shape, device=device, dtype=dtype) for _ in range(layers)]
        self.length = 0

    @property
    def max_len(self) -> int:
        return self.k[0].shape[2]

    def reset(self) -> None:
        self.length = 0

    def repeat_rows_from(self, other: KVCache, repeat: int) -> None:
        """Fill this cache (batch B * repeat) with `other`'s (batch B), each row `repeat` times in a row (as
        repeat_interleave): the samples of one context share its prefix, so it is computed once."""
        n = other.length
        for dst, src in ((self.k, other.k), (self.v, other.v)):
            for d, s in zip(dst, src):
                d[:, :, :n] = s[:, :, :n].repeat_interleave(repeat, 0)
        self.length = n


class CausalAttention(nn.Module):
    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.heads = cfg.heads
        self.qkv = nn.Linear(cfg.width, 3 * cfg.width, bias=False)
        self.out = nn.Linear(cfg.width, cfg.width, bias=False)
        self.dropout = cfg.dropout

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, cache: KVCache | None = None,
                layer: int = 0, attn_mask: torch.Tensor | None = None, commit: int | None = None) -> torch.Tensor:
        """Without a cache: causal attention over x, or `attn_mask` (bool (n, n), True = attend) when given.
        With a cache: the first `commit` tokens of x (all when None) are written after the cached prefix and
        attend causally; the rest are a query block, not written, that sees the whole prefix, the committed
        tokens and itself (parallel decoding)."""
        b, n, c = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        if cache is None:
            drop = self.dropout if self.training else 0.0
            if attn_mask is None:
                y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=drop)
            else:
                y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=drop)
        else:
            start = cache.length
            c_n = n if commit is None else commit
            ck, cv = cache.k[layer], cache.v[layer]
            # the query block's keys go in the slots after the committed ones as scratch (the length does not
            # count them; the next commit overwrites them), so attention reads one view of the cache instead of
            # a copy of it concatenated with the queries (~8% of a 16-plan score on the CPU)
            ck[:, :, start:start + n] = k
            cv[:, :, start:start + n] = v
            keys, values = ck[:, :, :start + n], cv[:, :, :start + n]
            if n == 1:
                y = F.scaled_dot_product_attention(q, keys, values)
            else:   # committed rows: causal within the chunk, full view of the prefix; query rows see all
                mask = torch.ones(n, start + n, dtype=torch.bool, device=x.device).tril(diagonal=start)
                mask[c_n:] = True
                y = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, n, c))


class Block(nn.Module):
    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.norm1 = RMSNorm(cfg.width)
        self.attn = CausalAttention(cfg)
        self.norm2 = RMSNorm(cfg.width)
        self.mlp = SwiGLU(cfg.width, int(cfg.width * cfg.mlp_ratio))

    def forward(self, x, cos, sin, cache=None, layer=0, attn_mask=None, commit=None):
        x = x + self.attn(self.norm1(x), cos, sin, cache, layer, attn_mask, commit)
        return x + self.mlp(self.norm2(x))


class MaskEncoder(nn.Module):
    """P_mask: a (mask_size x mask_size) robot mask -> one width-d vector (small conv net)."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        ch = 32
        layers: list[nn.Module] = [nn.Conv2d(1, ch, 3, padding=1), nn.SiLU()]
        size = cfg.mask_size
        while size > 4:
            layers += [nn.Conv2d(ch, ch, 4, stride=2, padding=1), nn.SiLU()]
            size //= 2
        self.conv = nn.Sequential(*layers)
        self.proj = nn.Linear(ch * size * size, cfg.width)

    def forward(self, mask: torch.Tensor) -> torch.Tensor:
        """(..., S, S) in [0, 1] -> (..., width)."""
        lead = mask.shape[:-2]
        x = self.conv(mask.reshape(-1, 1, *mask.shape[-2:]).float())
        return self.proj(x.flatten(1)).view(*lead, -1)


class WorldTransformer(nn.Module):
    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.width
        self.token_embed = nn.Embedding(cfg.context_vocab + cfg.dynamics_vocab + 1, c)   # + [E]
        self.context_slot = nn.Parameter(torch.zeros(cfg.context_tokens, c))   # position inside a frame
        self.dynamics_slot = nn.Parameter(torch.zeros(cfg.dynamics_tokens, c))
        self.s_base = nn.Parameter(torch.zeros(c))
        # [M]: a masked slot of a query block (parallel decoding only; absent otherwise, so older checkpoints load)
        self.mask_embed = nn.Parameter(torch.zeros(c)) if cfg.parallel_decoding else None
        self.p_act = nn.Sequential(nn.Linear(cfg.action_dim, c), nn.SiLU(), nn.Linear(c, c))
        self.p_mask = MaskEncoder(cfg) if cfg.mask_guidance else None
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = RMSNorm(c)
        self.head = nn.Linear(c, cfg.dynamics_vocab, bias=False)
        self.reward = nn.Sequential(RMSNorm(c), nn.Linear(c, 1)) if cfg.reward_head else None
        if cfg.shift_predictor and cfg.code_tokens != 2:   # checked here: a config's token counts come later
            raise ValueError('shift_predictor predicts object_code\'s two shift tokens (x, y): it needs code_tokens 2, '
                             f'got {cfg.code_tokens} (a tokenizer with object_code)')
        self.shift_predictor = (ShiftPredictor(cfg.action_dim, cfg.shift_width, cfg.shift_target)
                                if cfg.shift_predictor else None)
        if cfg.shift_predictor:
            self.register_buffer('shift_delta_std', torch.tensor(cfg.shift_delta_std, dtype=torch.float32).clamp(
                min=1e-6))
        else:
            self.shift_delta_std = None
        self.register_buffer('action_mean', torch.tensor(cfg.action_mean, dtype=torch.float32))
        self.register_buffer('action_std', torch.tensor(cfg.action_std, dtype=torch.float32).clamp(min=1e-6))
        if cfg.code_tokens:   # (Nd, V) True where a slot's logit may not go: the other kind of id (code_tokens)
            n, split = cfg.dynamics_tokens - cfg.code_tokens, cfg.dynamics_vocab - cfg.code_vocab
            barred = torch.zeros(cfg.dynamics_tokens, cfg.dynamics_vocab, dtype=torch.bool)
            barred[:n, split:] = True
            barred[n:, :split] = True
            self.register_buffer('slot_barred', barred, persistent=False)
        else:
            self.slot_barred = None
        cos, sin = rope_tables(cfg.max_len, c // cfg.heads, cfg.rope_base)
        self.register_buffer('rope_cos', cos, persistent=False)
        self.register_buffer('rope_sin', sin, persistent=False)
        self.apply(self._init)
        for name, p in self.named_parameters():   # nanoGPT: scaled init of residual projections
            if name.endswith('out.weight') or name.endswith('w2.weight'):
                nn.init.normal_(p, std=0.02 / math.sqrt(2 * cfg.depth))
        nn.init.normal_(self.context_slot, std=0.02)
        nn.init.normal_(self.dynamics_slot, std=0.02)
        if self.mask_embed is not None:
            nn.init.normal_(self.mask_embed, std=0.02)

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)

    # -- embeddings --------------------------------------------------------------------------------------
    def embed_context(self, ids: torch.Tensor) -> torch.Tensor:
        """(B, Nc) context ids -> (B, Nc, C)."""
        return self.token_embed(ids) + self.context_slot

    def embed_dynamics(self, ids: torch.Tensor, start: int = 0) -> torch.Tensor:
        """(B, n) dynamics ids (or pad_id) for slots start..start+n-1 -> (B, n, C)."""
        tok = torch.where(ids == self.cfg.pad_id, ids, ids + self.cfg.context_vocab)
        return self.token_embed(tok) + self.dynamics_slot[start:start + ids.shape[1]]

    def transition(self, action: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """[S_t] = S_base + P_act(a_t) + P_mask(m_t); action (B, A) raw, mask (B, S, S) -> (B, 1, C)."""
        s = self.s_base + self.p_act((action.float() - self.action_mean) / self.action_std)
        if self.p_mask is not None:
            s = s + self.p_mask(mask)
        return s[:, None]

    def sequence(self, ctx_ids: torch.Tensor, dyn_ids: torch.Tensor, actions: torch.Tensor,
                 masks: torch.Tensor | None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Embedded training sequence and the positions of interest.

        ctx_ids (B, T0, Nc), dyn_ids (B, K, Nd), actions (B, T-1, A), masks (B, T-1, S, S) -> (B, L, C),
        {'predict': positions whose output predicts each dynamic token (K*Nd,), 'transitions': [S_t] positions}
        """
        cfg = self.cfg
        t0, k = ctx_ids.shape[1], dyn_ids.shape[1]
        parts, predict, transitions = [], [], []
        pos = 0
        for t in range(t0 + k):
            if t < t0:
                parts.append(self.embed_context(ctx_ids[:, t]))
                pos += cfg.context_tokens
            else:
                predict.extend(range(pos - 1, pos - 1 + cfg.dynamics_tokens))   # the previous position predicts
                parts.append(self.embed_dynamics(dyn_ids[:, t - t0]))
                pos += cfg.dynamics_tokens
            if t < t0 + k - 1:
                parts.append(self.transition(actions[:, t], None if masks is None else masks[:, t]))
                transitions.append(pos)
                pos += 1
        dev = ctx_ids.device
        return torch.cat(parts, dim=1), {'predict': torch.tensor(predict, device=dev),
                                         'transitions': torch.tensor(transitions, device=dev)}

    # -- full forward (training) -------------------------------------------------------------------------
    def hidden(self, x: torch.Tensor, cache: KVCache | None = None, positions: torch.Tensor | None = None,
               attn_mask: torch.Tensor | None = None, commit: int | None = None) -> torch.Tensor:
        """Final-norm hidden states of x (B, n, C). Without a cache: positions 0..n-1 (or `positions`, (n,)),
        causal (or `attn_mask`). With one: after the cached prefix, committing the first `commit` tokens
        (all when None; the rest are a query block, see CausalAttention)."""
        start = cache.length if cache is not None else 0
        n = x.shape[1] if positions is None else int(positions.max()) + 1 - start
        if start + n > self.rope_cos.shape[0]:
            raise ValueError(f'sequence of {start + n} tokens exceeds max_len {self.rope_cos.shape[0]} '
                             f'(max_future_frames={self.cfg.max_future_frames})')
        if positions is None:
            cos, sin = self.rope_cos[start:start + n], self.rope_sin[start:start + n]
        else:
            cos, sin = self.rope_cos[positions], self.rope_sin[positions]
        for i, blk in enumerate(self.blocks):
            x = blk(x, cos, sin, cache, i, attn_mask, commit)
        if cache is not None:
            cache.length += n if commit is None else commit
        return self.norm(x)

    def forward(self, ctx_ids, dyn_ids, actions, masks=None, rewards=None, frame_valid=None,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Losses: `ce` over dynamic tokens of valid future frames (frame_valid (B, K); padded frames carry
        pad_id and are ignored), `reward` (MSE at [S_t]) when a reward head and rewards are given, and with
        parallel decoding `ce_parallel` at the masked query slots (masks drawn with `generator`)."""
        cfg = self.cfg
        x, where = self.sequence(ctx_ids, dyn_ids, actions, masks if cfg.mask_guidance else None)
        ignore = dyn_ids == cfg.pad_id
        if frame_valid is not None:
            ignore |= ~frame_valid[:, :, None].expand_as(ignore)
        n_clean = x.shape[1]
        if cfg.parallel_decoding:
            q, masked = self.query_stream(dyn_ids, generator)
            starts = where['predict'][::cfg.dynamics_tokens] + 1               # first slot of each future frame
            positions, attn_mask = query_layout(n_clean, starts, cfg.dynamics_tokens, x.device)
            h = self.hidden(torch.cat([x, q], 1), positions=positions, attn_mask=attn_mask)
        else:
            h = self.hidden(x)
        logits = self.logits(h[:, where['predict']])                      # (B, K*Nd, V_d)
        target = dyn_ids.flatten(1).masked_fill(ignore.flatten(1), -100)
        out = {'ce': F.cross_entropy(logits.flatten(0, 1).float(), target.flatten(), ignore_index=-100),
               'logits': logits}
        if cfg.parallel_decoding:
            q_logits = self.logits(h[:, n_clean:])                          # (B, K*Nd, V_d)
            q_target = target.masked_fill(~masked.flatten(1), -100)
            out['ce_parallel'] = F.cross_entropy(q_logits.flatten(0, 1).float(), q_target.flatten(),
                                                 ignore_index=-100)
            out['logits_parallel'], out['masked'] = q_logits, masked
        if self.reward is not None and rewards is not None:
            r = self.reward(h[:, where['transitions']]).squeeze(-1)        # (B, T-1), in reward_scale units
            out['reward'] = F.mse_loss(r.float(), rewards.float() / cfg.reward_scale)
            out['reward_pred'] = r * cfg.reward_scale
        return out

    def query_stream(self, dyn_ids: torch.Tensor, generator: torch.Generator | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """The masked query copy of every future frame: (B, K*Nd, C) embeddings and the (B, K, Nd) [M] slots.
        Per frame a masked fraction cos(u pi / 2), u ~ U(0, 1) (MaskGIT), at least one slot."""
        b, k, nd = dyn_ids.shape
        dev = dyn_ids.device
        u = torch.rand(b, k, generator=generator, device='cpu' if generator is not None else dev).to(dev)
        n_mask = (torch.cos(u * math.pi / 2) * nd).ceil().clamp(1, nd)
        scores = torch.rand(b, k, nd, generator=generator, device='cpu' if generator is not None else dev).to(dev)
        masked = scores.argsort(-1).argsort(-1) < n_mask[..., None]
        return self.embed_query(dyn_ids.flatten(1), masked.flatten(1)), masked

    def embed_query(self, ids: torch.Tensor, masked: torch.Tensor) -> torch.Tensor:
        """(B, m*Nd) ids and [M] flags of whole frames -> query embeddings (B, m*Nd, C)."""
        nd = self.cfg.dynamics_tokens
        tok = torch.where(ids == self.cfg.pad_id, ids, ids + self.cfg.context_vocab)
        emb = torch.where(masked[..., None], self.mask_embed.to(self.token_embed.weight.dtype),
                          self.token_embed(tok))
        return emb + self.dynamics_slot.repeat(ids.shape[1] // nd, 1)

    # -- incremental (serving) ---------------------------------------------------------------------------
    def new_cache(self, batch: int, device=None, dtype=None) -> KVCache:
        p = next(self.parameters())
        return KVCache(self.cfg.depth, batch, self.cfg.heads, self.cfg.max_len, self.cfg.width // self.cfg.heads,
                       device or p.device, dtype or p.dtype)

    def step(self, x: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """Feed embedded tokens (B, n, C) after what the cache holds; returns the last hidden state (B, C)."""
        return self.hidden(x, cache)[:, -1]

    def logits(self, h: torch.Tensor, slot: int | None = None) -> torch.Tensor:
        """Logits over the dynamics vocabulary: of hidden states (B, C) predicting slot `slot` of a frame, or (B, m*Nd,
        C) predicting whole frames' slots in order. With code tokens (TokenizerConfig.object_code) each slot's
        logits outside its own kind of id are set to a floor any dtype holds."""
        out = self.head(h)
        if self.slot_barred is None:
            return out
        if h.dim() == 2:
            if slot is None:
                raise ValueError('this model has code tokens: logits of one hidden state need its slot')
            barred = self.slot_barred[slot]
        else:
            barred = self.slot_barred.repeat(h.shape[1] // self.cfg.dynamics_tokens, 1)
        return out.masked_fill(barred, -1e4)

    def predict_reward(self, h: torch.Tensor) -> torch.Tensor | None:
        return None if self.reward is None else self.reward(h).squeeze(-1) * self.cfg.reward_scale


def query_layout(n_clean: int, starts: torch.Tensor, nd: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """RoPE positions and the attention mask (True = attend) of a clean sequence of n_clean tokens followed by
    one query block of nd slots per future frame (frame f's tokens start at starts[f] in the clean sequence):
    clean tokens attend causally among themselves; query block f sees clean positions < starts[f] and itself."""
    k = starts.shape[0]
    n = n_clean + k * nd
    slot = torch.arange(nd, device=device)
    positions = torch.cat([torch.arange(n_clean, device=device), (starts[:, None] + slot).flatten()])
    mask = torch.zeros(n, n, dtype=torch.bool, device=device)
    mask[:n_clean, :n_clean] = torch.ones(n_clean, n_clean, dtype=torch.bool, device=device).tril()
    frame = torch.arange(k, device=device).repeat_interleave(nd)
    mask[n_clean:, :n_clean] = torch.arange(n_clean, device=device)[None] < starts[frame][:, None]
    mask[n_clean:, n_clean:] = frame[:, None] == frame[None]
    return positions, mask
