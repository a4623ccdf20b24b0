"""`rodyn eval-rewards` (and the reward section of `rodyn evaluate`): the reward head's predicted step reward
against the store's real one on held-out windows — Pearson r and MAE, overall and per task.

Two readings per window (T0 real context frames + K future frames, windows at stride T0 + K): teacher-forced
(the transformer fed the real future tokens, as in training: how well the head reads a true history) and
imagined (the head's reward along the model's own rollout of the recorded actions: what the Gymnasium env
returns). Both score the K transitions from the newest context frame on, reward[t] = the reward summed between
frames t and t+1. A constant baseline (every prediction = the mean real reward of the group) is given for
scale. A model without a reward head, or a store without rewards, gets a "not available" line.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..cli_types import nonneg_float, nonneg_int, positive_int
from ..data.clip_dataset import ClipDataset, DataSpec
from ..model.checkpoint import CheckpointError
from ..model.world_model import WorldModel

KEYS = ['rgb', 'depth', 'robot_mask', 'robot_mask_valid', 'ee_pose', 'gripper', 'action', 'reward']


class _Windows:
    """Some windows of a ClipDataset (what train.ar's encoder reads: keys, context_frames, window, items)."""

    def __init__(self, ds: ClipDataset, idx: list[int]):
        self.ds, self.idx = ds, idx
        self.keys, self.context_frames, self.window = ds.keys, ds.context_frames, ds.window

    def __len__(self) -> int:
        return len(self.idx)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return self.ds[self.idx[i]]


def scores(pred: np.ndarray, real: np.ndarray) -> dict[str, float]:
    """Pearson r (NaN when either side is constant), MAE, and the constant-mean baseline's MAE."""
    pred, real = np.asarray(pred, np.float64).ravel(), np.asarray(real, np.float64).ravel()
    r = float(np.corrcoef(pred, real)[0, 1]) if len(pred) > 1 and pred.std() > 0 and real.std() > 0 else float('nan')
    return {'pearson_r': r, 'mae': float(np.abs(pred - real).mean()),
            'mae_mean_baseline': float(np.abs(real - real.mean()).mean()), 'real_mean': float(real.mean()),
            'real_std': float(real.std()), 'n': int(len(real))}


def not_available(model: WorldModel, data: DataSpec) -> str | None:
    """Why the reward head cannot be measured here, or None."""
    if model.transformer.reward is None:
        return 'the model has no reward head (trained on a store without rewards, or model.reward_head false)'
    ds = ClipDataset(data, 1, 0, 'all')
    if 'reward' not in ds.store.keys:
        return f'the store {data} has no rewards'
    return None


@torch.no_grad()
def evaluate_rewards(model: WorldModel, data: DataSpec, split: str = 'val', horizon: int = 8,
                     max_windows: int | None = None, imagined: bool = True, samples: int = 1,
                     temperature: float = 1.0, top_k: int | None = None, seed: int = 0,
                     batch: int = 16) -> dict[str, Any]:
    """Predicted vs real step rewards on the held-out windows (module docstring)."""
    from ..model.token_windows import batch_from, encode_windows  # the token inputs train-ar computes

    reason = not_available(model, data)
    if reason is not None:
        return {'available': False, 'reason': reason}
    tr = model.transformer
    t0 = model.context_frames
    horizon = min(horizon, tr.cfg.max_future_frames)
    ds = ClipDataset(data, t0, horizon, split, keys=KEYS, stride=t0 + horizon)
    idx = list(range(len(ds)))
    if not idx:
        return {'available': False, 'reason': f'no window of {t0 + horizon} frames in the {split} split'}
    if max_windows is not None and len(idx) > max_windows:
        idx = [idx[round(i * (len(idx) - 1) / max(1, max_windows - 1))] for i in range(max_windows)]
    windows = _Windows(ds, idx)
    tasks = [str(ds.store.episodes[int(ds.windows[i].episode)].get('task', 'all')) for i in idx]
    device = next(model.parameters()).device
    arrays = encode_windows(model.tokenizer, windows, tr.cfg.mask_size, batch, device, False, 'rewards')
    real = arrays['rewards'][:, t0 - 1:]                                   # (W, K): transitions T0-1 .. T0+K-2
    forced = []
    for start in range(0, len(idx), batch):
        b = batch_from(arrays, np.arange(start, min(start + batch, len(idx))), device)
        res = tr(b['ctx_ids'], b['dyn_ids'], b['actions'], b['masks'], b['rewards'])
        forced.append(res['reward_pred'][:, t0 - 1:].float().cpu().numpy())
    readings = {'teacher_forced': np.concatenate(forced)}
    if imagined:
        pred = []
        for n, i in enumerate(idx):
            item = ds[i]
            ctx = {k: torch.from_numpy(np.asarray(item[k][:t0]))[None] for k in KEYS[:6]}
            plan = torch.from_numpy(item['action'][t0 - 1:t0 - 1 + horizon])[None]
            r = model.rollout(ctx, plan, n_samples=samples, temperature=temperature, top_k=top_k, seed=seed + n)
            pred.append(r.reward[0].float().mean(0).cpu().numpy())
        readings['imagined'] = np.stack(pred)
    out: dict[str, Any] = {'available': True, 'split': split, 'windows': len(idx), 'context_frames': t0,
                           'horizon': horizon, 'samples': samples if imagined else 0}
    for name, pred in readings.items():
        by_task = defaultdict(list)
        for w, task in enumerate(tasks):
            by_task[task].append(w)
        out[name] = {'all': scores(pred, real),
                     'tasks': {t: scores(pred[rows], real[rows]) for t, rows in sorted(by_task.items())}}
    return out


def markdown(report: dict[str, Any]) -> str:
    if not report.get('available'):
        return f'Reward head: not available ({report["reason"]}).'
    lines = [f'Reward head: predicted vs real step reward, {report["windows"]} {report["split"]} windows x '
             f'{report["horizon"]} transitions (T0 = {report["context_frames"]}).', '',
             '| reading | task | Pearson r | MAE | MAE of the mean | real mean | real std | n |',
             '| --- | --- | --- | --- | --- | --- | --- | --- |']
    for name in ('teacher_forced', 'imagined'):
        if name not in report:
            continue
        label = name.replace('_', '-')
        for task, s in [('all', report[name]['all']), *report[name]['tasks'].items()]:
            lines.append(f'| {label} | {task} | {s["pearson_r"]:.3f} | {s["mae"]:.3f} | {s["mae_mean_baseline"]:.3f} '
                         f'| {s["real_mean"]:.3f} | {s["real_std"]:.3f} | {s["n"]} |')
    return '\n'.join(lines)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn eval-rewards', description=__doc__.split('\n')[0])
    p.add_argument('--checkpoint', required=True, help='world-model checkpoint prefix')
    p.add_argument('--data', required=True, help='clip store(s) with rewards')
    p.add_argument('--split', default='val', choices=['train', 'val', 'all'])
    p.add_argument('--horizon', type=positive_int, default=8, help='future frames per window (<= max_future_frames)')
    p.add_argument('--max-windows', type=positive_int)
    p.add_argument('--samples', type=positive_int, default=1, help='imagined rollouts per window (rewards averaged)')
    p.add_argument('--temperature', type=nonneg_float, default=1.0)
    p.add_argument('--top-k', type=nonneg_int, default=100)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--no-imagined', action='store_true', help='teacher-forced reading only (no rollouts)')
    p.add_argument('--device', default='cpu')
    p.add_argument('--out', help='folder for rewards.json and rewards.md')
    return p


def run(args: argparse.Namespace) -> int:
    from ..model.checkpoint_kinds import load_world_model

    try:
        model = load_world_model(args.checkpoint, args.device)
    except CheckpointError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    limit = model.transformer.cfg.max_future_frames
    if args.horizon > limit:   # would be cut to the limit without a word
        print(f'error: --horizon {args.horizon} exceeds the checkpoint\'s max_future_frames ({limit})',
              file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)   # before the work: a bad --out fails now
    report = evaluate_rewards(model, args.data, args.split, args.horizon, args.max_windows, not args.no_imagined,
                              args.samples, args.temperature, args.top_k, args.seed)
    table = markdown(report)
    print(table)
    if out is not None:
        (out / 'rewards.json').write_text(json.dumps({**report, 'checkpoint': args.checkpoint}, indent=2))
        (out / 'rewards.md').write_text(table + '\n')
    return 0
