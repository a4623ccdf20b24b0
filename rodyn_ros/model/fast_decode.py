"""An optional compiled, fixed-shape single-token decode step for the rollout (issue 13).

Why: on the CPU a one-token step of the default transformer costs ~1.6 ms, about half of it per-op dispatch
(~390 small ops), and a rollout runs ~128 of them. `torch.compile` of the whole rollout gains nothing (graph
breaks, Python-int shapes), but one fixed-shape step compiles into a few fused kernels.

Fixed shape: the step always attends over the cache's full `max_len`, with a mask `arange(max_len) <= pos`,
and writes the new key / value at `pos` with `index_copy_`; `pos` is a 0-d long tensor, not a Python int, so
one graph serves every position (a recompile happens only for a new flat batch size, dtype or device). The
cache holds one K and one V tensor per layer (`transformer.KVCache`), which the compiled graph updates in
place: one tensor sliced per layer makes compile copy the whole cache every step.

Use:

    from rodyn_ros.model import fast_decode
    fast_decode.enable(world_model)            # every session of this model then decodes compiled
    fast_decode.warm_up(world_model, samples)  # compile now (seconds), not in the first request
    fast_decode.disable(world_model)           # back to the eager step

or per session: `RolloutSession(..., compiled=True)`. Parallel-decoding sessions (`passes=P`) send their
passes through `FastDecoder.passes` instead: one fixed-shape graph per (batch, chunk length, committed tokens),
three per batch size (`warm_up(..., passes=P)` compiles them). Measured on the 2-core CPU (loaded, 1 thread) it
gains nothing there (342 vs 351 ms, 1196 vs 1146 ms at 4 samples): a pass over 17-33 positions is bound by its
matrix products, not by dispatch; it exists for GPUs, where launch overhead dominates.

Prefill and the multi-token chunk that opens each frame
stay eager; every single-token step (the last dynamic token of a frame and [S_t] are fed as two single
steps) goes through the graph. If compilation or a compiled call fails, the decoder logs once and the
sessions fall back to the eager `WorldTransformer.step` for good (`FastDecoder.failed`).

What compile changes (the eager path is untouched and bit-identical to before): the compiled step sums in
another order (fused kernels, softmax over the masked full length), so hidden states and logits differ from
eager by float rounding, ~1e-6 relative (max |logit diff| measured <= ~1e-5 on the default checkpoint, see
test/test_fast_decode.py). Argmax tokens and, for a fixed seed, sampled tokens came out identical in every
test here, but a sample whose uniform draw falls within ~1e-6 of a CDF boundary may flip, after which the
rollout diverges: compiled rollouts are deterministic run to run for a seed, but not guaranteed to equal the
eager ones token for token.
"""
from __future__ import annotations

import logging
import time

import torch
import torch.nn.functional as F

from .transformer import KVCache, WorldTransformer, apply_rope

log = logging.getLogger(__name__)

# One graph per (flat batch, dtype, device, grad mode) per decoder; a node serves one batch size, tests and
# benches a few. Past RECOMPILE_LIMIT shapes a decoder runs new shapes eagerly (logged once) instead of
# compiling again. Dynamo's own per-code-object limit is raised to DYNAMO_LIMIT so several models in one
# process (tests, benches) do not exhaust it.
RECOMPILE_LIMIT = 4
PASS_SHAPE_LIMIT = 12   # parallel-decoding passes: three shapes per flat batch size
DYNAMO_LIMIT = 64


def _step(tr: WorldTransformer, x: torch.Tensor, pos: torch.Tensor, ks: list[torch.Tensor],
          vs: list[torch.Tensor]) -> torch.Tensor:
    """One token x (B, 1, C) at position pos (0-d long tensor) against the full-length cache lists ks / vs
    (each (B, H, max_len, D), written at pos in place) -> the final-norm hidden state (B, C)."""
    b, _, c = x.shape
    heads = tr.cfg.heads
    max_len = ks[0].shape[2]
    idx = pos.view(1)
    cos, sin = tr.rope_cos.index_select(0, idx), tr.rope_sin.index_select(0, idx)
    mask = (torch.arange(max_len, device=x.device) <= pos).view(1, max_len)   # bool, broadcast over B, H
    for i, blk in enumerate(tr.blocks):
        attn = blk.attn
        q, k, v = attn.qkv(blk.norm1(x)).view(b, 1, 3, heads, c // heads).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        ks[i].index_copy_(2, idx, k)
        vs[i].index_copy_(2, idx, v)
        y = F.scaled_dot_product_attention(q, ks[i], vs[i], attn_mask=mask)
        x = x + attn.out(y.transpose(1, 2).reshape(b, 1, c))
        x = x + blk.mlp(blk.norm2(x))
    return tr.norm(x)[:, -1]


def _pass(tr: WorldTransformer, x: torch.Tensor, pos: torch.Tensor, commit: int, ks: list[torch.Tensor],
          vs: list[torch.Tensor]) -> torch.Tensor:
    """One parallel-decoding pass at fixed shapes (`WorldTransformer.hidden(x, cache, commit=commit)`): x (B, n, C)
    at positions pos.. (pos a 0-d long tensor); the first `commit` tokens are written into the full-length
    caches at pos.. and attend causally, the rest are a query block (not written) that sees everything up to
    pos + commit - 1 and itself. Returns the final-norm hidden states (B, n, C)."""
    b, n, c = x.shape
    heads = tr.cfg.heads
    max_len = ks[0].shape[2]
    nq = n - commit
    offs = torch.arange(n, device=x.device)
    idx = pos + offs
    cos, sin = tr.rope_cos.index_select(0, idx), tr.rope_sin.index_select(0, idx)
    last = torch.where(offs < commit, pos + offs, pos + commit - 1)          # last cache column each row sees
    mask = torch.arange(max_len, device=x.device)[None] <= last[:, None]        # (n, max_len)
    if nq:
        mask = torch.cat([mask, (offs >= commit)[:, None].expand(n, nq)], dim=1)
    widx = pos + offs[:commit]
    for i, blk in enumerate(tr.blocks):
        attn = blk.attn
        q, k, v = attn.qkv(blk.norm1(x)).view(b, n, 3, heads, c // heads).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        if commit:
            ks[i].index_copy_(2, widx, k[:, :, :commit])
            vs[i].index_copy_(2, widx, v[:, :, :commit])
        keys = torch.cat([ks[i], k[:, :, commit:]], dim=2) if nq else ks[i]
        values = torch.cat([vs[i], v[:, :, commit:]], dim=2) if nq else vs[i]
        y = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask)
        x = x + attn.out(y.transpose(1, 2).reshape(b, n, c))
        x = x + blk.mlp(blk.norm2(x))
    return tr.norm(x)


class FastDecoder:
    """The compiled step of one `WorldTransformer` with its eager fallback (module docstring)."""

    def __init__(self, transformer: WorldTransformer, compile_options: dict | None = None):
        import torch._dynamo.config as dcfg
        for name in ('recompile_limit', 'cache_size_limit'):   # bound recompiles (the name changed over time)
            if hasattr(dcfg, name):
                setattr(dcfg, name, max(getattr(dcfg, name), DYNAMO_LIMIT))
        self.transformer = transformer
        self.failed: str | None = None
        self.calls = 0
        self.shapes: set[tuple] = set()    # the (batch, dtype, device, grad mode) keys compiled so far
        self._over_limit_logged = False
        self._fn = torch.compile(_step, fullgraph=True, dynamic=False, **(compile_options or {}))
        self._pass_fn = torch.compile(_pass, fullgraph=True, dynamic=False, **(compile_options or {}))
        self.pass_shapes: set[tuple] = set()   # (batch, n, commit, dtype, device, grad mode) of compiled passes

    def __call__(self, x: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """Feed embedded tokens x (B, n, C) after what the cache holds; returns the last hidden state (B, C),
        like `WorldTransformer.step`. n > 1 is fed one token at a time."""
        tr = self.transformer
        if self.failed is None and self._shape_ok(x):
            n = x.shape[1]
            if cache.length + n > cache.max_len:
                raise ValueError(f'sequence of {cache.length + n} tokens exceeds max_len {cache.max_len} '
                                 f'(max_future_frames={tr.cfg.max_future_frames})')
            try:
                for j in range(n):
                    pos = torch.tensor(cache.length, dtype=torch.long, device=x.device)
                    xj = x if n == 1 else x[:, j:j + 1].clone(memory_format=torch.contiguous_format)
                    h = self._fn(tr, xj, pos, cache.k, cache.v)   # (B, 1, C) with one stride: one graph
                    cache.length += 1
                self.calls += 1
                return h
            except Exception as e:  # noqa: BLE001 -- any compile / runtime failure: eager from here on
                self.failed = f'{type(e).__name__}: {e}'
                log.warning('compiled decode step failed, falling back to eager for good: %s', self.failed)
                # The tokens fed before the failure stay in the cache; feed the rest eagerly.
                x = x[:, j:]
        return tr.step(x, cache)

    def passes(self, x: torch.Tensor, cache: KVCache, commit: int) -> torch.Tensor:
        """A parallel-decoding pass, like `WorldTransformer.hidden(x, cache, commit=commit)` (all hidden states,
        the cache advanced by `commit`). Each (batch, n, commit) compiles once (a frame's first pass, with and
        without the previous frame's tokens, and the later passes: three per batch size), at most
        PASS_SHAPE_LIMIT shapes; past that, or after a failure, eager."""
        tr = self.transformer
        n = x.shape[1]
        if cache.length + n > cache.max_len:
            raise ValueError(f'sequence of {cache.length + n} tokens exceeds max_len {cache.max_len} '
                             f'(max_future_frames={tr.cfg.max_future_frames})')
        key = (x.shape[0], n, commit, x.dtype, x.device, torch.is_grad_enabled(), torch.is_inference_mode_enabled())
        if self.failed is None and (key in self.pass_shapes or len(self.pass_shapes) < PASS_SHAPE_LIMIT):
            self.pass_shapes.add(key)
            try:
                pos = torch.tensor(cache.length, dtype=torch.long, device=x.device)
                h = self._pass_fn(tr, x.contiguous(), pos, commit, cache.k, cache.v)
                cache.length += commit
                self.calls += 1
                return h
            except Exception as e:  # noqa: BLE001 -- any compile / runtime failure: eager from here on
                self.failed = f'{type(e).__name__}: {e}'
                log.warning('compiled decode pass failed, falling back to eager for good: %s', self.failed)
        return tr.hidden(x, cache, commit=commit)

    def _shape_ok(self, x: torch.Tensor) -> bool:
        key = (x.shape[0], x.dtype, x.device, torch.is_grad_enabled(), torch.is_inference_mode_enabled())
        if key in self.shapes:
            return True
        if len(self.shapes) < RECOMPILE_LIMIT:
            self.shapes.add(key)
            return True
        if not self._over_limit_logged:
            self._over_limit_logged = True
            log.warning('compiled decode step: %d shapes compiled already (RECOMPILE_LIMIT), %s runs eagerly',
                        len(self.shapes), key)
        return False


def get_decoder(model, compile_options: dict | None = None) -> FastDecoder:
    """The FastDecoder of `model` (a WorldModel or its WorldTransformer), made on first use (compiles lazily)."""
    tr = getattr(model, 'transformer', model)
    dec = tr.__dict__.get('_fast_decoder')
    if dec is None:
        dec = FastDecoder(tr, compile_options)
        tr.__dict__['_fast_decoder'] = dec   # a plain attribute: not a submodule, not in the state dict
    return dec


def enable(model, compile_options: dict | None = None) -> FastDecoder:
    """Make every new `RolloutSession` of `model` decode with the compiled step (unless it says otherwise)."""
    dec = get_decoder(model, compile_options)
    getattr(model, 'transformer', model).__dict__['_fast_decode_on'] = True
    return dec


def disable(model) -> None:
    """New sessions of `model` decode eagerly again (the compiled graphs are kept for a later `enable`)."""
    getattr(model, 'transformer', model).__dict__['_fast_decode_on'] = False


def decoder_of(model) -> FastDecoder | None:
    """The decoder new sessions use by default: the FastDecoder when enabled, else None (eager)."""
    tr = getattr(model, 'transformer', model)
    return tr.__dict__.get('_fast_decoder') if tr.__dict__.get('_fast_decode_on') else None


def warm_up(model, samples: int = 1, batch: int = 1, compile_options: dict | None = None,
            passes: int | None = None) -> float:
    """Compile the step for `batch` contexts x `samples` now: one short rollout from a blank context (the
    compile takes seconds; without this it lands in the first request). Returns the seconds it took; enables
    the compiled step first if it is not (`compile_options` go to torch.compile when this makes the decoder,
    e.g. {'mode': 'reduce-overhead'} for CUDA graphs on a GPU). `passes`: warm up the parallel-decoding passes
    instead. A failed compile leaves the model on the eager step (logged)."""
    dec = enable(model, compile_options)
    wm = model
    cfg = wm.transformer.cfg
    res = wm.tokenizer.cfg.resolution
    device = next(wm.parameters()).device
    ctx = {'rgb': torch.zeros(batch, cfg.context_frames, res, res, 3, dtype=torch.uint8, device=device),
           'depth': torch.ones(batch, cfg.context_frames, res, res, device=device),
           'robot_mask': torch.zeros(batch, cfg.context_frames, res, res, device=device),
           'robot_mask_valid': torch.ones(batch, cfg.context_frames, dtype=torch.bool, device=device),
           'ee_pose': torch.zeros(batch, cfg.context_frames, 7, device=device),
           'gripper': torch.zeros(batch, cfg.context_frames, device=device)}
    plan = torch.zeros(batch, 2, cfg.action_dim, device=device)   # 2 frames: the second opens with a 2-token chunk
    t = time.perf_counter()
    with torch.no_grad():
        wm.start(ctx, n_samples=samples, seed=0, passes=passes).step(plan)
    dt = time.perf_counter() - t
    if dec.failed:
        log.warning('compiled decode unavailable (%s); the model decodes eagerly', dec.failed)
    return dt
