"""`rodyn evaluate`: the paper's table on held-out windows — imagined futures vs the real ones.

For every window: T0 real context frames and the recorded actions -> N stochastic rollouts of K frames.
Reported per model: the mean over the N samples, and the best of N (for each window and metric, the best
sample: max PSNR / SSIM / IoU, min AbsRel / LPIPS), for PSNR, SSIM, depth AbsRel, mask IoU, PSNR inside the
real robot mask (where the dynamics are) and inside the movable-object mask (where the store has one: what a
scene-erasing model loses). Baselines in the same run: copy-last-frame, the tokenizer's own reconstruction of
the real future (the ceiling the world model can reach; one row per distinct tokenizer among the models), and
any ablation checkpoints. The same table per
task when the episodes name their task (evaluate a store of tasks never trained on to get held-out rows).
Action following: each window is also rolled out with the current pose held and with the recorded motion
mirrored about it; the predicted robot mask is scored against the real future mask for all three plans.
LPIPS and FVD only with weight files given by path (`--lpips-*`, `--i3d-weights`); otherwise reported as not
computed, never estimated.
Decoding rows: `--passes P` (repeatable) adds a row of the same checkpoint decoded in P parallel passes per frame
(a model trained with parallel_decoding, issue 13), to compare with its token-by-token row in one table.
Long horizons: `--horizon` past the checkpoint's max_future_frames steps a rollout session, which slides its
context window over its own imagined frames (model/rollout.py), as `rodyn synthesize` does for whole episodes.
Every horizon past 8 frames also gets a curve: the metrics of the frames in each bucket (1-8, 9-16, 17-32,
33-64, ...), copy-last-frame beside the models, as a table and horizon.png. The tokenizer's reconstruction row
exists only within max_future_frames (the dynamics pair never encodes farther offsets).
Writes results.json, table.md, grid.png and rollout.gif (and horizon.png) into --out.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..cli_types import nonneg_float, nonneg_int, positive_int
from ..data.clip_dataset import ClipDataset
from ..model.checkpoint import CheckpointError
from ..model.rollout import SLIDES
from ..viz import frame_tile, grid, save_png
from . import metrics
from .reconstruction import keys_for

KEYS = ['rgb', 'depth', 'robot_mask', 'robot_mask_valid', 'ee_pose', 'gripper', 'action']
HIGHER_IS_BETTER = {'psnr': True, 'ssim': True, 'psnr_robot': True, 'psnr_object': True, 'mask_iou': True,
                    'psnr_object_moved': True, 'psnr_object_still': True, 'psnr_object_changed': True,
                    'depth_absrel': False, 'lpips': False}
PLANS = ('recorded', 'hold', 'mirrored')   # the action-following check (module docstring)


def counterfactual_plans(plan: torch.Tensor, state: torch.Tensor) -> dict[str, torch.Tensor]:
    """The recorded plan (B, H, 8), the current state held (B, 8) and the recorded motion mirrored about it.

    Mirrored: positions p_k -> 2 p_now - p_k; orientation and gripper stay as recorded, so only the
    direction of travel changes (no out-of-range gripper values, no quaternion arithmetic)."""
    hold = state[:, None].expand_as(plan).clone()
    mirrored = plan.clone()
    mirrored[..., :3] = 2 * state[:, None, :3] - plan[..., :3]
    return {'recorded': plan, 'hold': hold, 'mirrored': mirrored}


def frame_scores(pred: dict[str, torch.Tensor], real: dict[str, torch.Tensor], lpips_fn=None,
                 last_rgb: torch.Tensor | None = None) -> dict[str, float]:
    """Mean over the K frames of one predicted clip; tensors (K, ...) on the CPU. With `last_rgb` (K, H, W, 3),
    the newest context frame repeated, object PSNR is also split into frames where the object moved (or was
    passed over) and frames where it stood still (metrics.object_moved)."""
    out = {'psnr': float(metrics.psnr(pred['rgb'], real['rgb']).mean()),
           'ssim': float(metrics.ssim(pred['rgb'], real['rgb']).mean())}
    robot = real['robot_mask'] > 0
    if bool(real['robot_mask_valid'].all()) and robot.any():
        out['psnr_robot'] = float(np.nanmean(metrics.masked_psnr(pred['rgb'], real['rgb'], robot).numpy()))
    if 'object_mask' in real:
        obj = (real['object_mask'] > 0) & real['object_mask_valid'][:, None, None]
        if obj.any():
            per = metrics.masked_psnr(pred['rgb'], real['rgb'], obj)
            out['psnr_object'] = float(np.nanmean(per.numpy()))
            if last_rgb is not None:
                moved = metrics.object_moved(real['rgb'], last_rgb, obj) & obj.flatten(1).any(1)
                still = ~moved & obj.flatten(1).any(1)
                for key, sel in (('psnr_object_moved', moved), ('psnr_object_still', still)):
                    if sel.any():
                        out[key] = float(np.nanmean(per[sel].numpy()))
                changed = metrics.changed_object_pixels(real['rgb'], last_rgb, obj)
                if changed.any():
                    out['psnr_object_changed'] = metrics.pooled_psnr(pred['rgb'], real['rgb'], changed)
    if pred.get('depth') is not None:
        out['depth_absrel'] = float(np.nanmean(metrics.depth_errors(pred['depth'], real['depth'])['absrel'].numpy()))
    if pred.get('mask') is not None and bool(real['robot_mask_valid'].all()):
        out['mask_iou'] = float(metrics.mask_iou(pred['mask'], real['robot_mask']).mean())
    if lpips_fn is not None:
        out['lpips'] = float(lpips_fn(pred['rgb'], real['rgb']).mean())
    return out


def aggregate(per_window: list[list[dict[str, float]]]) -> dict[str, dict[str, float]]:
    """per_window[i][s] = scores of sample s of window i -> {'mean': ..., 'best': ...} over windows."""
    mean, best = defaultdict(list), defaultdict(list)
    for samples in per_window:
        for key in samples[0]:
            vals = [s[key] for s in samples if key in s and np.isfinite(s[key])]
            if not vals:
                continue
            mean[key].append(np.mean(vals))
            best[key].append(max(vals) if HIGHER_IS_BETTER[key] else min(vals))
    return {'mean': {k: float(np.mean(v)) for k, v in mean.items()},
            'best': {k: float(np.mean(v)) for k, v in best.items()}}


class PassesDecoding:
    """A world model whose rollouts decode each frame in `passes` parallel passes (an evaluate row)."""

    def __init__(self, model, passes: int):
        if not model.transformer.cfg.parallel_decoding:
            raise ValueError(f'--passes {passes}: the checkpoint was not trained with parallel_decoding')
        if not 1 <= passes <= model.transformer.cfg.dynamics_tokens:
            raise ValueError(f'--passes must be in 1..{model.transformer.cfg.dynamics_tokens}, got {passes}')
        self.model, self.passes = model, passes

    def rollout(self, *args, **kwargs):
        return self.model.rollout(*args, passes=self.passes, **kwargs)

    def start(self, *args, **kwargs):
        return self.model.start(*args, passes=self.passes, **kwargs)

    def __getattr__(self, name: str):
        # everything else (context_frames, transformer, tokenizer, tokenizer_sha256) is the model's
        if name == 'model':
            raise AttributeError(name)
        return getattr(self.model, name)


HORIZON_EDGES = (8, 16, 32, 64, 128, 256, 512)


def horizon_buckets(horizon: int) -> list[tuple[int, int]]:
    """(first, last) frame numbers (1-based, inclusive) of each curve bucket: 1-8, 9-16, 17-32, ... up to
    `horizon` (the last bucket ends there)."""
    edges = [e for e in HORIZON_EDGES if e < horizon] + [horizon]
    return [(1 if i == 0 else edges[i - 1] + 1, e) for i, e in enumerate(edges)]


def tokenizer_sha(model) -> str | None:
    """The SHA-256 of the tokenizer a world model was trained on (None when its checkpoint does not say):
    rows of models on another tokenizer get their own ceiling row."""
    return getattr(getattr(model, 'model', model), 'tokenizer_sha256', None)


def frames_of(clip: dict[str, Any], sl: slice) -> dict[str, Any]:
    """The frames `sl` of a clip (per-frame tensors (K, ...); None entries stay None)."""
    return {k: v[sl] if torch.is_tensor(v) and v.dim() > 0 else v for k, v in clip.items()}


def imagine(model, ctx: dict[str, torch.Tensor], plan: torch.Tensor, future_masks=None, slide: str = 'anchored',
            **kwargs):
    """model.rollout within max_future_frames; past it, a session stepped through the whole plan (it slides
    its context window over its own imagined frames, as `slide` says). future_masks: known masks for mask
    guidance."""
    if plan.shape[1] <= model.transformer.cfg.max_future_frames:
        return model.rollout(ctx, plan, future_masks=future_masks, **kwargs)
    return model.start(ctx, slide=slide, **kwargs).step(plan, future_masks)


def depth_uncertainty(depth: torch.Tensor, real: torch.Tensor, rng: np.random.Generator, per_window: int = 2000
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The samples' disagreement against the error, per pixel: depth (N, K, h, w) of N samples, real (K, h, w)
    -> (spread, error) at up to `per_window` random pixels valid in every sample and the real frame: spread =
    standard deviation over the samples (what the node publishes on future_uncertainty), error = |mean over the
    samples - real|."""
    d, r = depth.double(), real.double()
    valid = torch.isfinite(d).all(0) & torch.isfinite(r)
    if not bool(valid.any()):
        return np.zeros(0), np.zeros(0)
    spread = d.std(0, unbiased=False)[valid].numpy()
    error = (d.mean(0) - r).abs()[valid].numpy()
    if spread.size > per_window:
        keep = rng.choice(spread.size, per_window, replace=False)
        spread, error = spread[keep], error[keep]
    return spread, error


FUTURE_MASKS = ('predicted', 'rendered', 'both')
RENDERED = ', rendered masks'    # the row suffix of a model guided by the known future masks


class EvaluationInputError(ValueError):
    """The models and the data cannot be evaluated together (a one-line error, exit 2)."""


@torch.no_grad()
def evaluate(models: dict[str, Any], data: str | Path, split: str = 'val', horizon: int = 8, samples: int = 4,
             temperature: float = 1.0, top_k: int | None = None, seed: int = 0, max_windows: int | None = None,
             stride: int | None = None, lpips_fn=None, progress: bool = True, action_following: bool = True,
             i3d=None, i3d_size: int = 224, future_masks: str = 'predicted', slide: str = 'anchored'
             ) -> dict[str, Any]:
    """Scores of every model (name -> WorldModel) and of the baselines on the windows of `split`, overall and
    per task (where the episodes name one), plus the action-following check.

    future_masks: what mask guidance is fed for the imagined frames: the model's own predicted masks, the
    clip's recorded future masks ('rendered': on sim data the exact masks stand in for masks rendered from the
    arm's model at the plan's joint positions), or 'both' (a second row per model, named '<model>, rendered
    masks'). Action following of a rendered row: the recorded plan with the recorded masks, the held pose with
    the newest context mask repeated (a held arm's rendering); the mirrored plan has no known mask (no IK).
    slide: how a session past max_future_frames re-encodes its context (`RolloutSession`: 'anchored' or
    'imagined')."""
    from tqdm import tqdm

    if future_masks not in FUTURE_MASKS:
        raise EvaluationInputError(f'future_masks must be one of {FUTURE_MASKS}, got {future_masks!r}')
    if slide not in SLIDES:
        raise EvaluationInputError(f'slide must be one of {SLIDES}, got {slide!r}')
    modes = {'predicted': [False], 'rendered': [True], 'both': [False, True]}[future_masks]

    first = next(iter(models.values()))
    t0 = first.context_frames
    for name, m in models.items():
        if m.context_frames != t0:
            raise EvaluationInputError(f'{name}: {m.context_frames} context frames, the others {t0}')
    ds = ClipDataset(data, t0, horizon, split=split, keys=keys_for(data, KEYS), stride=stride or (t0 + horizon))
    if len(ds) == 0:
        raise EvaluationInputError(f'no window of {t0 + horizon} frames ({t0} context + {horizon} imagined) in the '
                                   f'{split} split of {data}: a shorter --horizon, or longer episodes')
    idx = list(range(len(ds)))
    if max_windows is not None and len(idx) > max_windows:
        idx = [idx[round(i * (len(idx) - 1) / max(1, max_windows - 1))] for i in range(max_windows)]
    buckets = horizon_buckets(horizon)
    curve: dict[str, dict[int, list[list[dict[str, float]]]]] = defaultdict(lambda: defaultdict(list))
    with_ceiling = horizon <= min(m.transformer.cfg.max_future_frames for m in models.values())
    ceiling_rows = [name for name, m in list(models.items())[1:] if tokenizer_sha(m) != tokenizer_sha(first)]
    scores: dict[str, list[list[dict[str, float]]]] = defaultdict(list)
    by_task: dict[str, dict[str, list[list[dict[str, float]]]]] = defaultdict(lambda: defaultdict(list))
    follow: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    latency: dict[str, list[float]] = defaultdict(list)
    unc_rng = np.random.default_rng(seed)
    uncertainty: dict[str, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)   # per window, samples > 1
    clips: dict[str, list[torch.Tensor]] = defaultdict(list)   # rgb clips for FVD (first sample of each model)
    examples = []
    for n, i in enumerate(tqdm(idx, desc='evaluate', unit='win', disable=not progress)):
        item = ds[i]
        task = str(ds.store.episodes[int(item['episode'])].get('task', 'all'))
        batch = {k: torch.from_numpy(np.asarray(v))[None] for k, v in item.items() if k not in ('episode', 'start')}
        ctx = {k: v[:, :t0] for k, v in batch.items() if k in KEYS and k != 'action'}
        plan = batch['action'][:, t0 - 1:t0 - 1 + horizon]
        real = {k: v[0, t0:] for k, v in batch.items()}
        last = {'rgb': batch['rgb'][0, t0 - 1].expand_as(real['rgb']),
                'depth': batch['depth'][0, t0 - 1].expand_as(real['depth']),
                'mask': batch['robot_mask'][0, t0 - 1].float().expand_as(real['depth'])}
        window_scores = {'copy-last-frame': [frame_scores(last, real, lpips_fn, last['rgb'])]}
        window_clips = {'copy-last-frame': [last]}
        shown = {'real': real}
        state = torch.cat([batch['ee_pose'][:, t0 - 1].float(), batch['gripper'][:, t0 - 1, None].float()], -1)
        plans = counterfactual_plans(plan.float(), state)
        if modes[-1] and not bool(real['robot_mask_valid'].all()):
            raise EvaluationInputError(f'--future-masks {future_masks}: window {n} has future frames without a '
                                       'recorded robot mask (rendered guidance needs them)')
        for (base, model), rendered in ((item, r) for item in models.items() for r in modes):
            name = base + RENDERED if rendered and len(modes) == 2 else base
            known = real['robot_mask'][None].float() if rendered else None
            if rendered and not model.transformer.cfg.mask_guidance:
                raise EvaluationInputError(f'--future-masks {future_masks}: {base} has no mask guidance')
            t = time.perf_counter()
            r = imagine(model, ctx, plan, known, slide, n_samples=samples, temperature=temperature, top_k=top_k,
                        seed=seed + n)
            latency[name].append(time.perf_counter() - t)
            per, preds = [], []
            for s in range(samples):
                pred = {'rgb': r.rgb[0, s].cpu(), 'depth': None if r.depth is None else r.depth[0, s].cpu(),
                        'mask': None if r.mask is None else r.mask[0, s].cpu()}
                per.append(frame_scores(pred, real, lpips_fn, last['rgb']))
                preds.append(pred)
                if s == 0:
                    shown[name] = pred
            window_scores[name] = per
            window_clips[name] = preds
            if samples > 1 and r.depth is not None:
                uncertainty[name].append(depth_uncertainty(r.depth[0].cpu(), real['depth'], unc_rng))
            if action_following and r.mask is not None and bool(real['robot_mask_valid'].all()):
                # a held arm's rendering: the newest context mask, every frame
                held = batch['robot_mask'][:, t0 - 1:t0].float().expand(-1, horizon, -1, -1) if rendered else None
                for kind in PLANS:
                    if rendered and kind == 'mirrored':
                        continue      # no known mask for a plan nobody executed
                    rr = r if kind == 'recorded' else imagine(
                        model, ctx, plans[kind], held, slide, n_samples=samples,
                        temperature=temperature, top_k=top_k, seed=seed + n)
                    iou = metrics.mask_iou(rr.mask[0].flatten(0, 1).cpu(),
                                           real['robot_mask'].repeat(samples, 1, 1)).mean()
                    follow[name][kind].append(float(iou))
        rec = reconstruct_future(first, batch, t0) if with_ceiling else None
        if rec is not None:
            window_scores['tokenizer reconstruction'] = [frame_scores(rec, real, lpips_fn, last['rgb'])]
            for name in ceiling_rows:    # the other models' own tokenizers (`ceiling_rows`)
                other = reconstruct_future(models[name], batch, t0)
                window_scores[f'tokenizer reconstruction ({name})'] = [
                    frame_scores(other, real, lpips_fn, last['rgb'])]
        if len(buckets) > 1:
            for name, preds in window_clips.items():
                for lo, hi in buckets:
                    sl = slice(lo - 1, hi)
                    curve[name][hi].append([frame_scores(frames_of(p, sl), frames_of(real, sl), None,
                                                         last['rgb'][sl]) for p in preds])
        if i3d is not None:
            rows = [('real', real['rgb']), ('copy-last-frame', last['rgb'])]
            rows += [('tokenizer reconstruction', rec['rgb'])] if rec is not None else []
            for name, clip in (*rows, *((k, shown[k]['rgb']) for k in models)):
                clips[name].append(clip.contiguous())
        for name, sc in window_scores.items():
            scores[name].append(sc)
            by_task[task][name].append(sc)
        if len(examples) < 4:
            examples.append(shown)
    table = {name: aggregate(s) for name, s in scores.items()}
    tasks = {task: {name: aggregate(s) for name, s in rows.items()} for task, rows in sorted(by_task.items())}
    following = {}
    for name, kinds in follow.items():
        f = {kind: float(np.mean(v)) for kind, v in kinds.items()}
        f['recorded_minus_hold'] = f['recorded'] - f['hold']
        if 'mirrored' in f:
            f['recorded_minus_mirrored'] = f['recorded'] - f['mirrored']
        f['windows'] = len(kinds['recorded'])
        following[name] = f
    from .ranking import spearman
    unc = {}
    for name, parts in uncertainty.items():
        spread, error = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        per = [spearman(s, e) for s, e in parts if s.size > 10]
        unc[name] = {'spearman_pooled': spearman(spread, error) if spread.size > 10 else float('nan'),
                     'spearman_per_window_mean': float(np.nanmean(per)) if per else float('nan'),
                     'pixels': int(spread.size), 'windows': len(parts),
                     'mean_spread_m': float(spread.mean()) if spread.size else float('nan'),
                     'mean_error_m': float(error.mean()) if error.size else float('nan')}
    horizon_curve = {'buckets': buckets, 'rows': {
        name: {str(hi): aggregate(per_bucket[hi])['mean'] for hi in per_bucket} for name, per_bucket in curve.items()}
    } if curve else None
    return {'windows': len(idx), 'context_frames': t0, 'horizon': horizon, 'samples': samples,
            'future_masks': future_masks, 'slide': slide,
            'temperature': temperature, 'top_k': top_k, 'results': table, 'tasks': tasks,
            'action_following': following, 'horizon_curve': horizon_curve, 'depth_uncertainty': unc,
            'rollout_seconds': {k: {'mean': float(np.mean(v)), 'p95': float(np.percentile(v, 95))}
                                for k, v in latency.items()},
            'examples': examples, 'fvd': fvd_table(i3d, clips, i3d_size) if i3d is not None else
            'not computed (needs --i3d-weights, an I3D safetensors file)',
            'lpips': 'computed' if lpips_fn is not None else 'skipped (no weights given)'}


def fvd_table(i3d, clips: dict[str, list[torch.Tensor]], size: int = 224) -> dict[str, float]:
    """FVD of every row's clips against the real future clips (one clip per window; see eval/fvd.py)."""
    from .fvd import fvd_from_features, i3d_features

    real = i3d_features(i3d, torch.stack(clips['real']), size=size)
    return {name: fvd_from_features(real, i3d_features(i3d, torch.stack(c), size=size))
            for name, c in clips.items() if name != 'real'}


@torch.no_grad()
def reconstruct_future(model, batch: dict[str, torch.Tensor], t0: int) -> dict[str, torch.Tensor]:
    """The real future frames through the model's own tokenizer (dynamics pair): the ceiling of a rollout."""
    tok = model.tokenizer
    device = next(tok.parameters()).device
    inputs = tok.prepare({k: v.to(device) for k, v in batch.items() if k in KEYS})
    enc, memory = tok.encode_context({m: v[:, :t0] for m, v in inputs.items()})
    dyn = tok.encode_dynamics({m: v[:, t0:] for m, v in inputs.items()}, memory)
    phys = tok.to_physical(tok.decode_dynamics(dyn.z_q, memory, shift=dyn.shift))
    return {'rgb': phys['rgb'][0].cpu(), 'depth': phys['depth'][0].cpu() if 'depth' in phys else None,
            'mask': phys['mask'][0].cpu() if 'mask' in phys else None}


HEAD = {'psnr': 'PSNR ↑', 'ssim': 'SSIM ↑', 'depth_absrel': 'depth AbsRel ↓', 'mask_iou': 'mask IoU ↑',
        'psnr_robot': 'PSNR in robot mask ↑', 'psnr_object': 'PSNR in object mask ↑',
        'psnr_object_moved': 'object PSNR, moved ↑', 'psnr_object_still': 'object PSNR, still ↑',
        'psnr_object_changed': 'changed object pixels, pooled PSNR ↑', 'lpips': 'LPIPS ↓'}


def _rows(results: dict[str, Any], samples: int, cols: list[str], prefix: str = '', best: bool = True
          ) -> list[str]:
    lines = []
    for name, r in results.items():
        kinds = [('mean', r['mean'])] if name == 'copy-last-frame' or name.startswith('tokenizer reconstruction') else [
            (f'mean of {samples}', r['mean'])] + ([(f'best of {samples}', r['best'])] if best else [])
        for label, vals in kinds:
            row = prefix + (name if label == 'mean' else f'{name} ({label})')
            lines.append(f'| {row} | ' + ' | '.join(f'{vals[c]:.4f}' if c in vals else '-' for c in cols) + ' |')
    return lines


def markdown(report: dict[str, Any]) -> str:
    cols = [c for c in HEAD if any(c in r['mean'] for r in report['results'].values())]
    n = report['samples']
    fvd = report['fvd']
    fvd_note = 'see the FVD table' if isinstance(fvd, dict) else fvd
    lines = [f'{report["windows"]} held-out windows, T0 = {report["context_frames"]} context frames, '
             f'{report["horizon"]} imagined frames, N = {n} samples '
             f'(temperature {report["temperature"]}, top-k {report["top_k"]}). FVD: {fvd_note}; '
             f'LPIPS: {report["lpips"]}.', '',
             '| model | ' + ' | '.join(HEAD[c] for c in cols) + ' |', '|' + ' --- |' * (len(cols) + 1)]
    lines += _rows(report['results'], n, cols)
    if len(report.get('tasks', {})) > 1:
        lines += ['', 'Per task (mean of N samples):', '',
                  '| task / model | ' + ' | '.join(HEAD[c] for c in cols) + ' |', '|' + ' --- |' * (len(cols) + 1)]
        for task, rows in report['tasks'].items():
            lines += _rows(rows, n, cols, prefix=f'{task}: ', best=False)
    if report.get('action_following'):
        lines += ['', 'Action following: predicted-mask IoU against the real future robot mask when the same '
                  'windows are rolled out with the recorded plan, the current pose held, and the recorded motion '
                  'mirrored about the current pose (a model that ignores actions scores all three alike).', '',
                  '| model | recorded | hold | mirrored | recorded - hold | recorded - mirrored |',
                  '| --- | --- | --- | --- | --- | --- |']
        num = lambda f, k: f'{f[k]:.4f}' if k in f else '-'  # noqa: E731 - rendered rows have no mirrored plan
        for name, f in report['action_following'].items():
            lines.append(f'| {name} | {num(f, "recorded")} | {num(f, "hold")} | {num(f, "mirrored")} | '
                         f'{num(f, "recorded_minus_hold")} | {num(f, "recorded_minus_mirrored")} |')
    if report.get('depth_uncertainty'):
        lines += ['', 'Depth uncertainty: the per-pixel standard deviation of depth over the N samples (the node\'s '
                  'future_uncertainty) against the per-pixel error of the samples\' mean depth, Spearman rho over '
                  'valid pixels (up to 2000 per window).', '',
                  '| model | rho, pooled | rho, mean per window | mean spread (m) | mean error (m) | pixels |',
                  '| --- | --- | --- | --- | --- | --- |']
        for name, u in report['depth_uncertainty'].items():
            lines.append(f'| {name} | {u["spearman_pooled"]:.3f} | {u["spearman_per_window_mean"]:.3f} | '
                         f'{u["mean_spread_m"]:.4f} | {u["mean_error_m"]:.4f} | {u["pixels"]} |')
    if isinstance(fvd, dict):
        lines += ['', f'FVD (I3D features, one clip per window, {report["windows"]} clips; lower is better):', '',
                  '| model | FVD ↓ |', '| --- | --- |'] + [f'| {k} | {v:.1f} |' for k, v in fvd.items()]
    if report.get('horizon_curve'):
        lines += ['', horizon_markdown(report)]
    lines += ['', '| model | rollout time (mean) | p95 |', '| --- | --- | --- |']
    for name, lat in report.get('rollout_seconds', {}).items():
        lines.append(f'| {name} | {lat["mean"] * 1000:.0f} ms | {lat["p95"] * 1000:.0f} ms |')
    return '\n'.join(lines)


CURVE_METRICS = ('psnr', 'ssim', 'depth_absrel', 'mask_iou', 'psnr_object_moved', 'psnr_object_changed')


def horizon_markdown(report: dict[str, Any]) -> str:
    """The long-horizon curve: one row per model and bucket of imagined frames (mean of N samples)."""
    hc = report['horizon_curve']
    cols = [c for c in CURVE_METRICS if any(c in b for r in hc['rows'].values() for b in r.values())]
    lines = [f'Quality by horizon (the frames of each bucket, mean of {report["samples"]} samples; past '
             'max_future_frames the session slides its context over its own imagined frames):', '',
             '| model | frames | ' + ' | '.join(HEAD[c] for c in cols) + ' |', '|' + ' --- |' * (len(cols) + 2)]
    for name, per in hc['rows'].items():
        for lo, hi in hc['buckets']:
            vals = per.get(str(hi), {})
            lines.append(f'| {name} | {lo}-{hi} | ' + ' | '.join(
                f'{vals[c]:.4f}' if c in vals else '-' for c in cols) + ' |')
    return '\n'.join(lines)


def save_horizon_plot(report: dict[str, Any], path: Path) -> Path:
    """horizon.png: one panel per metric, x = the last frame of each bucket, a line per model."""
    from ..viz import line_chart

    hc = report['horizon_curve']
    panels = []
    for c in CURVE_METRICS:
        series = {name: [(hi, per.get(str(hi), {}).get(c, float('nan'))) for _, hi in hc['buckets']]
                  for name, per in hc['rows'].items()}
        if any(np.isfinite(y) for pts in series.values() for _, y in pts):
            panels.append(line_chart(series, HEAD[c], 'imagined frames (bucket end)', size=(480, 300)))
    pairs = [np.concatenate(panels[i:i + 2], axis=1) if i + 1 < len(panels) else panels[i]
             for i in range(0, len(panels), 2)]
    return save_png(path, grid(pairs))


def save_visuals(report: dict[str, Any], out: Path) -> tuple[Path, Path | None]:
    """grid.png: per example, rows real / each model (RGB | depth | mask per frame); rollout.gif: frame by frame."""
    rows, gif_frames = [], []
    for ex in report['examples']:
        real = ex['real']
        vals = real['depth'][torch.isfinite(real['depth'])]
        rng = (float(vals.min()), float(vals.max())) if vals.numel() else (0.0, 1.0)
        k = real['rgb'].shape[0]
        for name, clip in ex.items():
            mask = clip['robot_mask'] if name == 'real' else clip.get('mask')
            depth = clip['depth'] if clip.get('depth') is not None else torch.full(real['depth'].shape, float('nan'))
            tiles = [frame_tile(clip['rgb'][t].numpy(), depth[t].numpy(),
                                None if mask is None else (mask[t].numpy() > 0.5), rng) for t in range(k)]
            rows.append(np.concatenate(tiles, axis=1))
        depths = {n: c['depth'] if c.get('depth') is not None else real['depth'] for n, c in ex.items()}
        gif_frames.append([np.concatenate([frame_tile(c['rgb'][t].numpy(), depths[n][t].numpy(), None, rng)
                                           for n, c in ex.items()], axis=0) for t in range(k)])
    png = save_png(out / 'grid.png', grid(rows), scale=1)
    gif = None
    if gif_frames:
        from PIL import Image

        frames = [Image.fromarray(np.concatenate([g[t] for g in gif_frames], axis=1))
                  for t in range(len(gif_frames[0]))]
        gif = out / 'rollout.gif'
        frames[0].save(gif, save_all=True, append_images=frames[1:], duration=300, loop=0)
    return png, gif


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn evaluate', description=__doc__.split('\n')[0])
    p.add_argument('--checkpoint', required=True, help='world-model checkpoint prefix (runs/ar/world_model)')
    p.add_argument('--ablation', action='append', default=[], metavar='NAME=CHECKPOINT',
                   help='another world-model checkpoint to evaluate in the same run (repeatable)')
    p.add_argument('--passes', action='append', type=int, default=[], metavar='P',
                   help='also a row of --checkpoint decoded in P parallel passes per frame (repeatable; models '
                        'trained with model.parallel_decoding)')
    p.add_argument('--data', required=True)
    p.add_argument('--split', default='val', choices=['train', 'val', 'all'])
    p.add_argument('--horizon', type=positive_int, default=8,
                   help='imagined frames per window; past max_future_frames the session slides its context, and '
                        'past 8 a per-horizon curve is added (horizon.png)')
    p.add_argument('--samples', type=positive_int, default=4, help='stochastic rollouts per window (N)')
    p.add_argument('--temperature', type=nonneg_float, default=1.0)
    p.add_argument('--top-k', type=nonneg_int, default=100)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--max-windows', type=positive_int, help='evaluate at most this many windows (evenly spread)')
    p.add_argument('--lpips-vgg')
    p.add_argument('--lpips-lin')
    p.add_argument('--i3d-weights', help='I3D weights (.safetensors) for FVD; without them FVD is not computed')
    p.add_argument('--device', default='auto')
    p.add_argument('--out', required=True, help='folder for results.json, table.md, grid.png, rollout.gif')
    p.add_argument('--future-masks', choices=FUTURE_MASKS, default='predicted',
                   help="mask guidance of the imagined frames: the model's predicted masks, the clips' recorded "
                   "future masks ('rendered': what a joint-space plan and the arm's model give), or both rows")
    p.add_argument('--slide', choices=SLIDES, default='anchored',
                   help="past max_future_frames (--horizon beyond it): what a slide re-encodes as the next context: "
                   "the imagined frames with their static scene set back to the newest observed frame ('anchored', "
                   "a fixed camera), or as imagined ('imagined', a camera that moves)")
    p.add_argument('--no-action-following', action='store_true',
                   help='skip the hold / mirrored-plan rollouts (3x fewer rollouts)')
    p.add_argument('--no-rewards', action='store_true',
                   help='skip the reward-head section (predicted vs real step reward, rodyn_ros.eval.rewards)')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    from ..model.checkpoint_kinds import load_world_model
    from ..runtime import setup_distributed

    d = setup_distributed(args.device)
    try:
        models = {'RoDyn': load_world_model(args.checkpoint, d.device)}
        for spec in args.ablation:
            if '=' not in spec:
                print(f'error: --ablation expects NAME=CHECKPOINT, got {spec!r}', file=sys.stderr)
                return 2
            name, path = spec.split('=', 1)
            models[name] = load_world_model(path, d.device)
        for passes in args.passes:
            models[f'RoDyn, {passes} passes'] = PassesDecoding(models['RoDyn'], passes)
    except (CheckpointError, ValueError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    out = Path(args.out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)   # before the rollouts: a bad --out fails now, not after them
    i3d = None
    if args.i3d_weights:
        from .fvd import load_i3d
        try:
            i3d = load_i3d(args.i3d_weights, d.device)
        except CheckpointError as exc:
            print(f'error: {exc}', file=sys.stderr)
            return 2
    lpips_fn = None
    if args.lpips_vgg and args.lpips_lin:
        from .lpips import LPIPS
        lpips_fn = LPIPS(args.lpips_vgg, args.lpips_lin)
    try:
        report = evaluate(models, args.data, args.split, args.horizon, args.samples, args.temperature, args.top_k,
                          args.seed, args.max_windows, lpips_fn=lpips_fn, progress=not args.no_progress,
                          action_following=not args.no_action_following, i3d=i3d,
                          future_masks=args.future_masks, slide=args.slide)
    except EvaluationInputError as exc:
        if created and not any(out.iterdir()):
            out.rmdir()                      # refused: leave no empty folder behind
        print(f'error: {exc}', file=sys.stderr)
        return 2
    png, gif = save_visuals(report, out)
    if report.get('horizon_curve'):
        save_horizon_plot(report, out / 'horizon.png')
    table = markdown(report)
    payload = {k: v for k, v in report.items() if k != 'examples'}
    if not args.no_rewards:
        from . import rewards
        within = min(args.horizon, models['RoDyn'].transformer.cfg.max_future_frames)   # the head's horizon
        payload['reward'] = rewards.evaluate_rewards(models['RoDyn'], args.data, args.split, within,
                                                     args.max_windows, seed=args.seed, top_k=args.top_k,
                                                     temperature=args.temperature)
        table += '\n\n' + rewards.markdown(payload['reward'])
    (out / 'table.md').write_text(table + '\n')
    payload['checkpoints'] = {'RoDyn': args.checkpoint, **dict(s.split('=', 1) for s in args.ablation)}
    (out / 'results.json').write_text(json.dumps(payload, indent=2))
    print(table)
    for name, lat in report['rollout_seconds'].items():
        print(f'{name}: {lat["mean"]:.3f} s per rollout of {args.samples} x {args.horizon} frames '
              f'(p95 {lat["p95"]:.3f})')
    print(f'wrote {out / "results.json"}, {out / "table.md"}, {png}' + (f', {gif}' if gif else ''))
    return 0
