"""Stepwise imagination: a `RolloutSession` holds one rollout's state between actions.

`WorldModel.start(context, n_samples, ...)` encodes the T0 observed frames once (context tokens, the context
memory of the dynamics pair) and feeds the prefix Z_1^c [S_1] ... Z_T0^c into a persistent KV cache. Each
`step(actions)` then, per action a_t: feeds [S_t] = S_base + P_act(a_t) + P_mask(m_t) (m_t: the observed mask
of the newest context frame for the first step, the model's own predicted mask of the previous imagined
frame after that), reads the reward head at [S_t], samples the frame's dynamic tokens one at a time, and
decodes the frame with the dynamics decoder. `WorldModel.rollout` is one `step` with the whole plan.

Parallel decoding (`passes=P`, a model trained with `parallel_decoding`): instead of Nd single-token steps a
frame's tokens are filled in P passes over a query block (MaskGIT): every pass samples all [M] slots at once,
keeps the most confident, re-masks the rest, so the fraction still masked after pass p is cos(pi/2 * p / P).
Pass 1 also commits the previous frame's tokens and [S_t] to the cache, so a frame costs P sequential
transformer calls instead of Nd + 1. passes=None is the paper's token-by-token decoding.

Batching: B contexts x N samples are one flat batch of B*N sequences, sample n of context b at row b*N + n;
actions may be given per context (B, ...) or per sample (B, N, ...). One seeded torch.Generator draws every
sample in a fixed order, so a seed gives the same tokens whether the actions come one at a time or at once.

Past `max_future_frames` the sequence would outgrow the positions the transformer was trained on, so the
session slides its context window: the newest T0 imagined frames (their rgb, depth, mask thresholded at 0.5
and marked valid, and as EE state the actions that produced them) are re-encoded as a new context, the KV
cache is cleared and refilled with the new prefix, and stepping continues. Kept: the imagined frames, the
actions, the generator's stream. Recomputed: context tokens, the context memory (and the reference frame the
dynamics decoder blends with), the KV cache. Forgotten: everything older than the newest T0 frames.
`slide='anchored'` (the default: a fixed camera) first sets the static scene of those frames back to the
newest observed frame (`anchor_static`): what the decoder redrew of it would otherwise become the next
reference, a little further off at every slide. `slide='imagined'` re-encodes them as they are (a camera
that moves with the robot).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from . import shift_predictor
from .tokenizer import quantize_shift

# What a slide re-encodes: the newest imagined frames as they are, or with their static scene set back to the
# newest observed frame ('anchored': a fixed camera; `anchor_static`).
Slide = Literal['anchored', 'imagined']
SLIDES = ('anchored', 'imagined')
CacheMode = Literal['persistent', 'reprefill', 'none']
CACHE_MODES = ('persistent', 'reprefill', 'none')


Outputs = Literal['frames', 'scores']
OUTPUTS = ('frames', 'scores')


@dataclass
class RolloutResult:
    rgb: torch.Tensor | None   # (B, N, H, h, w, 3) uint8 (None: a scores-only session)
    depth: torch.Tensor | None  # (B, N, H, h, w) metres, NaN invalid (None: no depth, or scores only)
    mask: torch.Tensor | None   # (B, N, H, h, w) robot-mask probability
    tokens: torch.Tensor       # (B, N, H, Nd) dynamic token ids
    reward: torch.Tensor | None  # (B, N, H) predicted reward of each planned action


def ee_state(ee_pose: torch.Tensor, gripper: torch.Tensor) -> torch.Tensor:
    """(..., 7) EE poses and (...) gripper openings -> (..., 8) EE states, the layout of an action."""
    return torch.cat([ee_pose.float(), gripper.float()[..., None]], dim=-1)


def context_actions(context: dict[str, torch.Tensor]) -> torch.Tensor:
    """Actions of the transitions inside the context: a_t = [ee_pose[t+1], gripper[t+1]], t < T0 - 1."""
    return ee_state(context['ee_pose'], context['gripper'])[:, 1:]


def pooled_mask(mask: torch.Tensor, valid: torch.Tensor | None, size: int) -> torch.Tensor:
    """(B, T, H, W) mask (0/1 or probabilities) -> (B, T, size, size) area-pooled; invalid frames are zeros."""
    b, t = mask.shape[:2]
    m = F.adaptive_avg_pool2d(mask.float().reshape(b * t, 1, *mask.shape[2:]), size).view(b, t, size, size)
    if valid is not None:
        m = m * valid.float()[:, :, None, None]
    return m


CONTEXT_KEYS = ('rgb', 'depth', 'robot_mask', 'robot_mask_valid', 'ee_pose', 'gripper')


# A slide's static-scene anchor (`anchor_static`).
ANCHOR_RGB = 24.0 / 255     # largest colour channel difference under which a pixel still looks observed
ANCHOR_DEPTH = 0.04         # ... and depth difference, relative to the observed depth
ANCHOR_MARGIN = 2           # pixels around the arm and the object that always stay imagined


def dilate(region: torch.Tensor, px: int) -> torch.Tensor:
    """(N, h, w) bool region grown by px pixels (a square)."""
    if px <= 0:
        return region
    return F.max_pool2d(region.float()[:, None], 2 * px + 1, stride=1, padding=px)[:, 0] > 0


def anchor_static(frame: dict[str, torch.Tensor], anchor: dict[str, torch.Tensor], changed: torch.Tensor | None,
                  rgb_tol: float | None = None, depth_tol: float | None = None) -> dict[str, torch.Tensor]:
    """An imagined context frame (rgb (N, h, w, 3) uint8, depth (N, h, w) metres, NaN invalid) with its static
    scene set back to the observed `anchor` frame (same keys).

    Static: outside `changed` ((N, h, w) bool: where the arm or an object is or was; None: unknown), or a pixel
    that still looks like the anchor (within the tolerances; half of them snaps fully, a linear ramp to none at
    the tolerance, so no seam; None: ANCHOR_RGB, ANCHOR_DEPTH). A pixel without observed depth keeps its imagined
    depth.

    Why: past max_future_frames a slide re-encodes imagined frames as the next context, and what the decoder
    redrew of the scene (a blurred halo round the arm, a ghost of an arm that moved on) becomes the next
    reference, so it grows at every slide. With a fixed camera the scene neither the arm nor an object changed
    is the observed one."""
    rgb_tol = ANCHOR_RGB if rgb_tol is None else rgb_tol
    depth_tol = ANCHOR_DEPTH if depth_tol is None else depth_tol
    rgb, ref_rgb = frame['rgb'].float() / 255, anchor['rgb'].float() / 255
    d_rgb = (rgb - ref_rgb).abs().amax(-1) / rgb_tol
    depth, ref_depth = frame['depth'], anchor['depth']
    known = torch.isfinite(ref_depth) & (ref_depth > 0) & torch.isfinite(depth)
    d_depth = torch.where(known, (depth - ref_depth).abs() / ref_depth.clamp_min(1e-6) / depth_tol,
                          torch.zeros_like(depth))
    w = (2 - 2 * torch.maximum(d_rgb, d_depth)).clamp(0, 1)
    if changed is not None:
        w = torch.where(changed, w, torch.ones_like(w))
    out = dict(frame)
    out['rgb'] = (w[..., None] * ref_rgb + (1 - w[..., None]) * rgb).mul(255).round().clamp(0, 255).to(
        frame['rgb'].dtype)
    out['depth'] = torch.where(known, w * ref_depth + (1 - w) * depth, depth)
    return out


def sampling_probs(logits: torch.Tensor, temperature: float, top_k: int | None) -> torch.Tensor:
    """The distribution a session samples a token from: softmax(logits / temperature) over the top_k."""
    logits = logits.float() / temperature
    if top_k:
        kth = torch.topk(logits, min(top_k, logits.shape[-1]), dim=-1).values[..., -1:]
        logits = logits.masked_fill(logits < kth, float('-inf'))
    return torch.softmax(logits, dim=-1)


class RolloutSession:
    """One stepwise rollout of B contexts x N samples (see the module docstring). `model` is the
    `WorldModel` (not imported here: world_model.py imports this module)."""

    def __init__(self, model: torch.nn.Module, context: dict[str, torch.Tensor], n_samples: int = 1,
                 temperature: float = 1.0, top_k: int | None = None, seed: int | None = 0,
                 cache_mode: CacheMode = 'persistent', compiled: bool | None = None, passes: int | None = None,
                 outputs: Outputs = 'frames', slide: Slide = 'anchored'):
        cfg = model.transformer.cfg
        if slide not in SLIDES:
            raise ValueError(f'slide {slide!r} is not one of {SLIDES}')
        if outputs not in OUTPUTS:
            raise ValueError(f'outputs {outputs!r} is not one of {OUTPUTS}')
        if passes is not None:
            if not cfg.parallel_decoding:
                raise ValueError('passes needs a model trained with parallel_decoding (this one decodes token by '
                                 'token: passes=None)')
            if not 1 <= passes <= cfg.dynamics_tokens:
                raise ValueError(f'passes must be in 1..{cfg.dynamics_tokens} (dynamic tokens per frame), '
                                 f'got {passes}')
            if cache_mode != 'persistent':
                raise ValueError("parallel decoding (passes) runs with cache_mode 'persistent' only")
        if cache_mode not in CACHE_MODES:
            raise ValueError(f'cache_mode {cache_mode!r} is not one of {CACHE_MODES}')
        missing = [k for k in CONTEXT_KEYS if k not in context]
        if missing:
            raise ValueError(f'context lacks {missing}')
        t0 = context['rgb'].shape[1]
        if t0 != cfg.context_frames:
            raise ValueError(f'the model was trained with {cfg.context_frames} context frames, got {t0}')
        if n_samples < 1:
            raise ValueError(f'n_samples must be >= 1, got {n_samples}')
        self.model, self.cfg = model, cfg
        self.batch, self.samples = context['rgb'].shape[0], n_samples
        self.temperature, self.top_k, self.cache_mode = temperature, top_k, cache_mode
        self.passes = passes
        # 'scores': only the robot mask is decoded per imagined frame (what mask guidance and a planner need;
        # the tokens, so the rewards and masks, are the full rollout's); colour and depth are decoded only
        # when a slide past max_future_frames must re-encode frames as a context.
        self.heads = ('mask',) if outputs == 'scores' else None
        # The single-token steps: eager `WorldTransformer.step`, or the compiled fixed-shape step
        # (`fast_decode`): compiled=None follows `fast_decode.enable(model)`, True / False force it.
        from . import fast_decode
        dec = fast_decode.decoder_of(model) if compiled is None else (
            fast_decode.get_decoder(model) if compiled else None)
        self.decoder = dec if cache_mode != 'none' else None
        self.device = next(model.parameters()).device
        self.generator = torch.Generator(device='cpu').manual_seed(seed) if seed is not None else None
        self.frames_done = 0       # imagined frames since start (all windows)
        self.window_frames = 0     # imagined frames since the current context window began
        self.slides = 0            # context windows re-encoded so far
        self.trace: list[torch.Tensor] | None = None   # set to [] to record the logits of every sampled token
        self.slide_mode = slide
        ctx = {k: context[k].to(self.device) for k in CONTEXT_KEYS}
        # The newest T0 frames, one entry per frame with every CONTEXT_KEYS array per flat row: what a slide
        # re-encodes (imagined frames without mask guidance are kept as token ids until then).
        flat = {k: v.repeat_interleave(n_samples, 0) for k, v in ctx.items()}
        self._recent = [{k: flat[k][:, t].float() if k in ('ee_pose', 'gripper', 'robot_mask') else flat[k][:, t]
                         for k in CONTEXT_KEYS} for t in range(t0)]
        # slide 'anchored': the newest observed frame, what a slide's imagined context is anchored to
        self.anchor = {'rgb': flat['rgb'][:, -1], 'depth': flat['depth'][:, -1].float(),
                       'robot': flat['robot_mask'][:, -1] > 0.5, 'robot_valid': flat['robot_mask_valid'][:, -1]}
        self.anchor_layer = None   # the observed frame's object layer (full resolution), set by _begin_window
        self._begin_window(ctx, repeat=n_samples)

    # -- public --------------------------------------------------------------------------------------------
    @property
    def flat_batch(self) -> int:
        return self.batch * self.samples

    @torch.no_grad()
    def step(self, actions: torch.Tensor, future_masks: torch.Tensor | None = None) -> RolloutResult:
        """Imagine one frame per action. actions: (B, A) or (B, k, A) for every sample of a context, or
        (B, N, k, A) per sample; A = the model's action size (EE pose + gripper). Returns k frames per sample.

        future_masks: the robot's masks of the k imagined frames where they are known (rendered from the arm's
        model at the plan's joint positions): (B, k, h, w) or (B, N, k, h, w) in [0, 1]. Mask guidance then
        feeds these, not the model's own predicted masks, to the next transitions (and to a slide's context),
        and a tokenizer with scene_plate places the scene behind the arm by them, in colour and depth; the
        decoded `mask` output stays the model's."""
        acts = self._flat_actions(actions)
        k_total = acts.shape[1]
        given = self._flat_masks(future_masks, k_total) if future_masks is not None else None
        tokens, rewards, decoded = [], [], []
        pending_decode = []     # (token slice, memory) of frames not decoded yet (no mask guidance)
        for k in range(k_total):
            if self.window_frames >= self.cfg.max_future_frames:
                self._slide()
            ids, reward = (self._imagine_tokens(acts[:, k]) if self.passes is None else
                           self._imagine_tokens_parallel(acts[:, k]))
            tokens.append(ids)
            rewards.append(reward)
            if self.cfg.mask_guidance:   # the next transition needs this frame's predicted mask
                known = None if given is None else given[:, k:k + 1]   # (and a known one places the scene plate)
                frame = self._decode(ids[:, None], self.memory, self.heads, known)
                decoded.append(frame)
                self._frame_done(frame, acts[:, k], ids, None if given is None else given[:, k])
            else:
                pending_decode.append((ids[:, None], self.memory))
                self._frame_done(None, acts[:, k], ids)
        decoded += self._decode_many(pending_decode, self.heads)
        return self._result(decoded, torch.stack(tokens, 1), rewards, k_total)

    # -- context windows -------------------------------------------------------------------------------------
    def _begin_window(self, ctx: dict[str, torch.Tensor], repeat: int) -> None:
        """Encode T0 frames, fill the cache with Z_1^c [S_1] ... Z_T0^c; the next step feeds [S_T0].
        `repeat`: samples per row of ctx; they share the prefix, so it is prefilled once per row."""
        tok, tr = self.model.tokenizer, self.model.transformer
        enc, memory = tok.encode_context(tok.prepare(ctx))
        if tr.shift_predictor is not None:   # once per context (kept on the memory), before the samples' copies
            with torch.no_grad():
                layer = torch.sigmoid(tok.object_layer(memory).float())
            self.shift_layer = pooled_mask(layer, None, self.cfg.mask_size)[:, 0].repeat_interleave(repeat, 0)
            self.window_layer = layer[:, 0].repeat_interleave(repeat, 0)     # full resolution (a slide's anchor)
            if self.anchor_layer is None:
                self.anchor_layer = self.window_layer
            self.shift_px = torch.zeros(self.flat_batch, 2, device=self.device)     # the object's shift so far
            self.shift_prev = torch.zeros_like(self.shift_px)                        # its last step
            state = ee_state(ctx['ee_pose'][:, -1], ctx['gripper'][:, -1])
            self.shift_state = state.repeat_interleave(repeat, 0)                   # EE state of frame t
            self.shift_ref_state = self.shift_state                                 # ... of the reference frame
        self.memory = memory.repeat_interleave(repeat, 0)
        masks = pooled_mask(ctx['robot_mask'], ctx['robot_mask_valid'], self.cfg.mask_size)
        acts = context_actions(ctx)
        t0 = self.cfg.context_frames
        parts = []
        for t in range(t0):
            parts.append(tr.embed_context(enc.ids[:, t]))
            if t < t0 - 1:
                parts.append(tr.transition(acts[:, t], masks[:, t]))
        prefix = torch.cat(parts, dim=1)
        self.next_mask = masks[:, t0 - 1].repeat_interleave(repeat, 0)   # m_t of the frame the next step leaves
        self.reference_mask = self.next_mask                             # the reference frame's (shift_target total)
        self.pending = None                        # the last dynamic token of the previous frame, not fed yet
        self.seq: list[torch.Tensor] = []          # everything fed (for the reprefill / none modes)
        self.cache = tr.new_cache(self.flat_batch) if self.cache_mode != 'none' else None
        self.window_frames = 0
        if self.cache is not None and repeat > 1:
            shared = tr.new_cache(prefix.shape[0])
            tr.step(prefix, shared)
            self.cache.repeat_rows_from(shared, repeat)
            self.seq.append(prefix.repeat_interleave(repeat, 0))
        else:
            self._feed(prefix.repeat_interleave(repeat, 0))

    def _slide(self) -> None:
        """Re-encode the newest T0 imagined frames as the new context (module docstring)."""
        t0 = self.cfg.context_frames
        entries = self._recent[-t0:]
        for e in entries:
            if 'rgb' not in e:   # decoded lazily (no mask guidance): decode now
                e.update(self._as_context(self._decode(e.pop('ids'), e.pop('memory')), e['action']))
        if self.slide_mode == 'anchored':
            objects = self._object_region(entries[0]['depth'].shape[-2:])   # the same for every entry
            entries = [{**e, **anchor_static(e, self.anchor, self._changed(e, objects))} for e in entries]
        ctx = {k: torch.stack([e[k] for e in entries], dim=1) for k in CONTEXT_KEYS}
        self._recent = entries
        self._begin_window(ctx, repeat=1)
        self.slides += 1

    def _object_region(self, size: tuple[int, int]) -> torch.Tensor | None:
        """(N, h, w) bool: the object where it was observed and where it is now (the layer moved by the shift so
        far); None without an object layer."""
        if self.anchor_layer is None:
            return None
        now = shift_predictor.moved(self.window_layer, self.shift_px, self.model.tokenizer.cfg.resolution)
        objects = torch.stack([self.anchor_layer, now]).float()
        if objects.shape[-2:] != tuple(size):
            objects = F.interpolate(objects, size=tuple(size), mode='bilinear', align_corners=False)
        return (objects > 0.1).any(0)

    def _changed(self, entry: dict[str, torch.Tensor], objects: torch.Tensor | None = None) -> torch.Tensor | None:
        """Where an imagined context frame may differ from the observed anchor: the arm (there now, or in the
        anchor) and the object (`objects`, `_object_region`'s; computed here when not given), grown by
        ANCHOR_MARGIN. Not known: None without an object layer (a moved object could be anywhere); the whole
        frame of a row where either frame has no robot mask."""
        if objects is None:
            objects = self._object_region(entry['depth'].shape[-2:])
        if objects is None:
            return None
        region = (entry['robot_mask'] > 0.5) | self.anchor['robot'] | objects
        unknown = ~(entry['robot_mask_valid'].bool() & self.anchor['robot_valid'].bool())
        return dilate(region, ANCHOR_MARGIN) | unknown[:, None, None]

    def _frame_done(self, frame: dict[str, torch.Tensor] | None, action: torch.Tensor,
                    ids: torch.Tensor | None = None, known_mask: torch.Tensor | None = None) -> None:
        """Book-keeping after a frame: its mask (the known one where given, else the predicted one) feeds the
        next transition; it joins the newest T0 frames (as token ids, decoded at a slide, when the frame was not
        decoded or only its mask was)."""
        self.frames_done += 1
        self.window_frames += 1
        if known_mask is not None:
            self.next_mask = pooled_mask(known_mask[:, None], None, self.cfg.mask_size)[:, 0]
        elif frame is not None and 'mask' in frame:
            self.next_mask = pooled_mask(frame['mask'], None, self.cfg.mask_size)[:, 0]
        if frame is not None and 'rgb' in frame:
            entry = self._as_context(frame, action)
            if known_mask is not None:
                entry['robot_mask'] = (known_mask > 0.5).float()
                entry['robot_mask_valid'] = torch.ones_like(entry['robot_mask_valid'])
        else:
            entry = {'ids': ids[:, None], 'memory': self.memory, 'action': action}
        self._recent = [*self._recent[-(self.cfg.context_frames - 1):], entry]

    def _as_context(self, frame: dict[str, torch.Tensor], action: torch.Tensor) -> dict[str, torch.Tensor]:
        """An imagined frame (one per flat row) as a context frame: the predicted mask thresholded and marked
        valid (no mask head: an absent mask), the action that produced it as its EE state."""
        rgb = frame['rgb'][:, 0]
        n, h, w = rgb.shape[:3]
        mask = frame.get('mask')
        depth = frame['depth'][:, 0] if 'depth' in frame else torch.full((n, h, w), float('nan'), device=self.device)
        return {'rgb': rgb, 'depth': depth,
                'robot_mask': (mask[:, 0] > 0.5).float() if mask is not None else torch.zeros(n, h, w,
                                                                                            device=self.device),
                'robot_mask_valid': torch.full((n,), mask is not None, dtype=torch.bool, device=self.device),
                'ee_pose': action[:, :7].float(), 'gripper': action[:, 7].float(), 'action': action}

    # -- tokens ------------------------------------------------------------------------------------------
    def _imagine_tokens(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        tr, cfg = self.model.transformer, self.cfg
        s = tr.transition(action, self.next_mask if cfg.mask_guidance else None)
        chunk = s if self.pending is None else torch.cat([self.pending, s], dim=1)
        h = self._feed(chunk, incremental=True)
        reward = tr.predict_reward(h)
        if self.cache_mode == 'reprefill' and self.window_frames > 0:
            self.cache.reset()
            h = tr.step(torch.cat(self.seq, 1), self.cache)
        ids_all = torch.zeros(self.flat_batch, cfg.dynamics_tokens, dtype=torch.long, device=self.device)
        first_code = cfg.dynamics_tokens - cfg.code_tokens
        predicted = self._predict_codes(action) if tr.shift_predictor is not None else None
        for j in range(cfg.dynamics_tokens):
            logits = tr.logits(h, j)
            if self.trace is not None:
                self.trace.append(logits.float().cpu())
            if predicted is not None and j >= first_code:
                ids = predicted[:, j - first_code]
            else:
                ids = self._sample(logits, self.code_temperature if j >= first_code else None)
            ids_all[:, j] = ids
            if j < cfg.dynamics_tokens - 1:
                h = self._feed(tr.embed_dynamics(ids[:, None], j), incremental=True)
        self.pending = tr.embed_dynamics(ids_all[:, -1:], cfg.dynamics_tokens - 1)
        return ids_all, reward

    def _imagine_tokens_parallel(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """A frame's tokens in `passes` query passes (module docstring); pass 1 commits the previous frame's
        tokens and [S_t]."""
        tr, cfg = self.model.transformer, self.cfg
        nd, b = cfg.dynamics_tokens, self.flat_batch
        s = tr.transition(action, self.next_mask if cfg.mask_guidance else None)
        commit = s if self.pending is None else torch.cat([self.pending, s], dim=1)
        ids = torch.zeros(b, nd, dtype=torch.long, device=self.device)
        known = torch.zeros(b, nd, dtype=torch.bool, device=self.device)
        if tr.shift_predictor is not None:   # the code slots are given: the passes fill the rest around them
            ids[:, nd - cfg.code_tokens:] = self._predict_codes(action)
            known[:, nd - cfg.code_tokens:] = True
        reward = None
        for p in range(self.passes):
            query = tr.embed_query(ids, ~known)
            if p == 0:
                h = self._pass(torch.cat([commit, query], 1), commit.shape[1])
                self.seq.append(commit)
                reward = tr.predict_reward(h[:, commit.shape[1] - 1])
                h = h[:, commit.shape[1]:]
            else:
                h = self._pass(query, 0)
            logits = tr.logits(h)                                            # (B, Nd, V)
            sampled, conf = self._sample_frame_with_confidence(logits.flatten(0, 1))
            sampled, conf = sampled.view(b, nd), conf.view(b, nd).masked_fill(known, float('inf'))
            still_masked = int(nd * math.cos(math.pi / 2 * (p + 1) / self.passes))   # 0 after the last pass
            reveal = nd - still_masked                                       # slots known after this pass
            order = conf.argsort(dim=-1, descending=True, stable=True)
            newly = torch.zeros_like(known).scatter_(1, order[:, :reveal], True) & ~known
            ids = torch.where(newly, sampled, ids)
            known |= newly
        self.pending = tr.embed_dynamics(ids, 0)
        return ids, reward

    def _predict_codes(self, action: torch.Tensor) -> torch.Tensor:
        """model.shift_predictor: the object's shift in the frame this action leads to -> the frame's code ids (B, 2).
        'step': its step out of the current frame (from where the object is now, the mask m_t and the action), added
        to its shift so far; 'total': its shift from the reference, from the reference's layer and mask, m_t and the
        EE's displacement since the reference."""
        tr, tcfg = self.model.transformer, self.model.tokenizer.cfg
        res = tcfg.resolution
        limit = max(abs(v) for v in tcfg.shift_values)
        if tr.shift_predictor.target == 'total':
            layer = self.shift_layer
            vec = shift_predictor.total_vector(action, self.shift_ref_state, tr.action_mean, tr.action_std,
                                               tr.shift_delta_std)
            total = tr.shift_predictor(layer, self.next_mask, vec, ref_mask=self.reference_mask)
            self.shift_px = (total * shift_predictor.layer_present(layer, res)[:, None]).clamp(-limit, limit)
        else:
            layer = shift_predictor.moved(self.shift_layer, self.shift_px, res)
            vec = shift_predictor.step_vector(action, self.shift_state, self.shift_prev, tr.action_mean,
                                              tr.action_std, tr.shift_delta_std)
            step = tr.shift_predictor(layer, self.next_mask, vec) * shift_predictor.layer_present(layer, res)[:, None]
            self.shift_px = (self.shift_px + step).clamp(-limit, limit)
            self.shift_prev = step
        self.shift_state = action.float()
        return quantize_shift(self.shift_px, tcfg.shift_values) + tcfg.dynamics_codebook

    def _pass(self, x: torch.Tensor, commit: int) -> torch.Tensor:
        """One parallel-decoding pass through the compiled fixed-shape pass when the session has one."""
        if self.decoder is not None:
            return self.decoder.passes(x, self.cache, commit)
        return self.model.transformer.hidden(x, self.cache, commit=commit)

    @property
    def code_temperature(self) -> float:
        """The temperature of object_code's slots: the model's `code_temperature`, never above the session's."""
        return min(self.temperature, self.model.transformer.cfg.code_temperature)

    def _sample_frame_with_confidence(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`_sample_with_confidence` of whole frames' logits (b * Nd, V), the code slots at code_temperature."""
        cfg = self.model.transformer.cfg
        if not cfg.code_tokens:
            return self._sample_with_confidence(logits)
        nd = cfg.dynamics_tokens
        code = (torch.arange(nd, device=logits.device) >= nd - cfg.code_tokens).repeat(logits.shape[0] // nd)
        ids = torch.zeros(logits.shape[0], dtype=torch.long, device=logits.device)
        conf = torch.zeros(logits.shape[0], device=logits.device)
        ids[~code], conf[~code] = self._sample_with_confidence(logits[~code])
        ids[code], conf[code] = self._sample_with_confidence(logits[code], self.code_temperature)
        return ids, conf

    def _sample_with_confidence(self, logits: torch.Tensor, temperature: float | None = None
                                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Token ids (M,) from logits (M, V) as `_sample` draws them, and each one's sampling probability."""
        temperature = self.temperature if temperature is None else temperature
        if temperature <= 0:
            probs = torch.softmax(logits.float(), dim=-1)
            ids = probs.argmax(-1)
        else:
            probs = sampling_probs(logits, temperature, self.top_k)
            ids = self._draw(probs)
        return ids, probs.gather(1, ids[:, None]).squeeze(1)

    def _feed(self, x: torch.Tensor, incremental: bool = False) -> torch.Tensor:
        """Feed embedded tokens; returns the hidden state of the last one. `incremental`: one or two tokens
        after the cached prefix (the compiled step takes those when the session has one; prefills stay eager)."""
        self.seq.append(x)
        if self.cache_mode == 'none':
            return self.model.transformer.hidden(torch.cat(self.seq, 1))[:, -1]
        if incremental and self.decoder is not None:
            return self.decoder(x, self.cache)
        return self.model.transformer.step(x, self.cache)

    def _sample(self, logits: torch.Tensor, temperature: float | None = None) -> torch.Tensor:
        """Token ids (B,) from logits (B, V): argmax at temperature 0, else a draw from sampling_probs."""
        temperature = self.temperature if temperature is None else temperature
        if temperature <= 0:
            return logits.argmax(-1)
        return self._draw(sampling_probs(logits, temperature, self.top_k))

    def _draw(self, probs: torch.Tensor) -> torch.Tensor:
        """One id per row of probs (M, V), from the session's generator (subclasses change only this)."""
        gen = self.generator
        return torch.multinomial(probs.cpu() if gen is not None and gen.device.type == 'cpu' else probs, 1,
                                 generator=gen).squeeze(-1).to(probs.device)

    # -- frames ------------------------------------------------------------------------------------------
    def _decode(self, ids: torch.Tensor, memory, outputs=None, known_masks=None) -> dict[str, torch.Tensor]:
        tok = self.model.tokenizer
        return tok.to_physical(tok.decode_ids(ids, memory, outputs=outputs, known_masks=known_masks))

    def _decode_many(self, pending: list[tuple[torch.Tensor, object]], outputs=None) -> list[dict[str, torch.Tensor]]:
        """Frames of one context window decode together (one batched decoder call per window)."""
        out, i = [], 0
        while i < len(pending):
            j = i
            while j < len(pending) and pending[j][1] is pending[i][1]:
                j += 1
            out.append(self._decode(torch.cat([p[0] for p in pending[i:j]], 1), pending[i][1], outputs))
            i = j
        return out

    def _flat_masks(self, masks: torch.Tensor, k: int) -> torch.Tensor:
        """(B, k, h, w) or (B, N, k, h, w) known masks -> (B*N, k, h, w) float, checked."""
        if not self.cfg.mask_guidance:
            raise ValueError('future_masks: this model has no mask guidance (P_mask) to feed them to')
        m = masks.to(self.device).float()
        size = self.model.tokenizer.cfg.resolution
        if m.dim() == 4 and m.shape[:2] == (self.batch, k):
            m = m.repeat_interleave(self.samples, 0)
        elif m.dim() == 5 and m.shape[:3] == (self.batch, self.samples, k):
            m = m.flatten(0, 1)
        else:
            raise ValueError(f'future_masks must be (B={self.batch}, k={k}, h, w) or (B, N={self.samples}, k, h, w), '
                             f'got {tuple(masks.shape)}')
        if tuple(m.shape[-2:]) != (size, size):
            raise ValueError(f'future_masks are {tuple(m.shape[-2:])}, the model predicts {size}x{size}')
        if not torch.isfinite(m).all():
            raise ValueError('future_masks contain NaN or inf')
        return m.clamp(0, 1)

    def _flat_actions(self, actions: torch.Tensor) -> torch.Tensor:
        a = actions.to(self.device).float()
        dim = self.cfg.action_dim
        if a.shape[-1] != dim:
            raise ValueError(f'actions have {a.shape[-1]} values, the model takes {dim}')
        if a.dim() == 2:
            a = a[:, None]
        if a.dim() == 3:
            if a.shape[0] != self.batch:
                raise ValueError(f'actions for {a.shape[0]} contexts, the session has {self.batch}')
            a = a.repeat_interleave(self.samples, 0)
        elif a.dim() == 4:
            if a.shape[:2] != (self.batch, self.samples):
                raise ValueError(f'per-sample actions must be (B={self.batch}, N={self.samples}, k, {dim}), '
                                 f'got {tuple(a.shape)}')
            a = a.flatten(0, 1)
        else:
            raise ValueError(f'actions must be (B, A), (B, k, A) or (B, N, k, A), got {tuple(a.shape)}')
        if a.shape[1] < 1:
            raise ValueError('no actions given')
        if not torch.isfinite(a).all():
            raise ValueError('actions contain NaN or inf')
        return a

    def _result(self, decoded: list[dict[str, torch.Tensor]], tokens: torch.Tensor,
                rewards: list[torch.Tensor | None], k: int) -> RolloutResult:
        phys = {key: torch.cat([f[key] for f in decoded], dim=1) for key in decoded[0]}
        shape = (self.batch, self.samples, k)
        reward = torch.stack(rewards, 1).view(*shape) if rewards[0] is not None else None
        view = lambda key: phys[key].view(*shape, *phys[key].shape[2:]) if key in phys else None  # noqa: E731
        return RolloutResult(rgb=view('rgb'), depth=view('depth'), mask=view('mask'),
                             tokens=tokens.view(*shape, self.cfg.dynamics_tokens), reward=reward)
