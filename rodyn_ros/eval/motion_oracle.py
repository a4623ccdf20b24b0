"""`rodyn motion-oracle`: how much could moving the reference frame gain on the objects that move?

The dynamics decoder draws a future frame from the newest context frame (the reference), moved by a
displacement field, then gated against new content (model/tokenizer.py). Whether a motion path can beat
copy-last-frame on moved objects by a margin depends on the data: a pushed puck that slides is a translation,
a hammer lifted and turned, or an object half hidden by the gripper, is not. This command answers it from the
data alone, without a model, on the same windows and with the same scores as `rodyn evaluate`:

- `copy-last-frame`: the reference as it is (evaluate's baseline);
- `centroid shift`: the object pixels of each future frame take the reference at p - d, d the shift of the
  object mask's centroid (what `loss.flow_object` teaches the flow; a per-object displacement given exactly);
- `best shift`: the single translation of the reference, searched over a grid (`--search-px`, `--step`), that
  scores best on that frame's object pixels (an upper bound for any one-vector-per-object motion path, and
  unreachable for a model: it looks at the answer).

Every other pixel copies the reference, so whole-frame figures are not the point; the object columns are.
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

from ..cli_types import positive_int
from ..data.clip_dataset import ClipDataset
from ..model.tokenizer import sampling_grid
from . import metrics
from .rollouts import frame_scores

ROWS = ('copy-last-frame', 'centroid shift', 'best shift')
KEYS = ['rgb', 'robot_mask', 'robot_mask_valid', 'object_mask', 'object_mask_valid']
COLUMNS = {'psnr_object_moved': 'object PSNR, moved', 'psnr_object_changed': 'changed object pixels, pooled PSNR'}


class OracleInputError(ValueError):
    """The store or the options cannot give an oracle figure (no object masks, no window)."""


def shift_grid(search_px: float, step: float) -> torch.Tensor:
    """(S, 2) candidate translations (dx, dy) in pixels, the zero shift included."""
    n = int(round(search_px / step))
    r = torch.arange(-n, n + 1, dtype=torch.float64) * step
    return torch.stack(torch.meshgrid(r, r, indexing='xy'), dim=-1).reshape(-1, 2)


def translate(ref: torch.Tensor, shifts: torch.Tensor) -> torch.Tensor:
    """ref (H, W, 3) uint8, shifts (S, 2) pixels -> (S, H, W, 3) float in [0, 255]: output pixel p takes the
    reference at p - shift (bilinear, border repeated), i.e. the content moved by +shift."""
    h, w = ref.shape[:2]
    img = ref.permute(2, 0, 1)[None].double().expand(len(shifts), -1, -1, -1)
    off = torch.stack([shifts[:, 0] * 2 / w, shifts[:, 1] * 2 / h], dim=-1)        # pixels -> grid units
    grid = sampling_grid(-off[:, :, None, None].expand(-1, -1, h, w))             # pull from p - shift
    out = torch.nn.functional.grid_sample(img, grid, mode='bilinear', padding_mode='border', align_corners=False)
    return out.permute(0, 2, 3, 1)


def centroid(mask: torch.Tensor) -> torch.Tensor | None:
    """(x, y) pixel centroid of a (H, W) bool mask, None when it is empty."""
    ys, xs = torch.nonzero(mask, as_tuple=True)
    if len(xs) == 0:
        return None
    return torch.stack([xs.double().mean(), ys.double().mean()])


def oracle_frames(ref: torch.Tensor, ref_obj: torch.Tensor, real_obj: torch.Tensor, real_rgb: torch.Tensor,
                  shifts: torch.Tensor) -> dict[str, torch.Tensor]:
    """The three rows' frames (K, H, W, 3) uint8 for one window: ref (H, W, 3) the newest context frame,
    ref_obj (H, W) its object mask, real_obj (K, H, W) / real_rgb (K, H, W, 3) the real future."""
    k = real_rgb.shape[0]
    copy = ref.expand(k, -1, -1, -1)
    cen, best = copy.clone(), copy.clone()
    c_ref = centroid(ref_obj)
    moved = translate(ref, shifts)                                                 # (S, H, W, 3)
    for j in range(k):
        m = real_obj[j]
        if not m.any():
            continue
        c = centroid(m)
        if c_ref is not None:
            cen[j][m] = translate(ref, (c - c_ref)[None])[0].round().clamp(0, 255).to(torch.uint8)[m]
        err = (moved - real_rgb[j].double()).pow(2).sum(-1)                        # (S, H, W)
        s = int(err[:, m].sum(1).argmin())
        best[j][m] = moved[s].round().clamp(0, 255).to(torch.uint8)[m]
    return {'copy-last-frame': copy, 'centroid shift': cen, 'best shift': best}


def evaluate_oracle(data: str | Path, split: str = 'val', context_frames: int = 2, horizon: int = 8,
                    max_windows: int | None = 40, search_px: float = 8.0, step: float = 0.5,
                    progress: bool = True) -> dict[str, Any]:
    """Scores of the three rows, overall and per task, on evaluate's windows (the same selection)."""
    from tqdm import tqdm

    store_keys = ClipDataset(data, 1, 0, 'all').store.keys
    if 'object_mask' not in store_keys:
        raise OracleInputError(f'{data} has no object_mask: the oracle scores the movable object '
                               '(rodyn sim writes it; bag2dataset with an object_mask topic)')
    ds = ClipDataset(data, context_frames, horizon, split=split, keys=KEYS, stride=context_frames + horizon)
    if len(ds) == 0:
        raise OracleInputError(f'no window of {context_frames + horizon} frames in the {split} split of {data}')
    idx = list(range(len(ds)))
    if max_windows is not None and len(idx) > max_windows:
        idx = [idx[round(i * (len(idx) - 1) / max(1, max_windows - 1))] for i in range(max_windows)]
    shifts = shift_grid(search_px, step)
    t0 = context_frames
    per: dict[str, list[dict[str, float]]] = defaultdict(list)
    by_task: dict[str, dict[str, list[dict[str, float]]]] = defaultdict(lambda: defaultdict(list))
    displaced = []   # per moved frame: the centroid's shift in pixels
    for i in tqdm(idx, desc='motion oracle', unit='win', disable=not progress):
        item = ds[i]
        task = str(ds.store.episodes[int(item['episode'])].get('task', 'all'))
        b = {k: torch.from_numpy(np.asarray(v)) for k, v in item.items() if k not in ('episode', 'start')}
        valid = b['object_mask_valid']
        obj = (b['object_mask'] > 0) & valid[:, None, None]
        ref, real = b['rgb'][t0 - 1], {k: v[t0:] for k, v in b.items()}
        frames = oracle_frames(ref, obj[t0 - 1], obj[t0:], real['rgb'], shifts)
        last = ref.expand_as(real['rgb'])
        c_ref = centroid(obj[t0 - 1])
        moved = metrics.object_moved(real['rgb'], last, obj[t0:]) & obj[t0:].flatten(1).any(1)
        for j in torch.nonzero(moved).flatten().tolist():
            c = centroid(obj[t0 + j])
            if c is not None and c_ref is not None:
                displaced.append(float((c - c_ref).norm()))
        for name, pred in frames.items():
            s = frame_scores({'rgb': pred}, real, last_rgb=last)
            per[name].append(s)
            by_task[task][name].append(s)

    def mean(rows: list[dict[str, float]]) -> dict[str, float]:
        out = {}
        for key in COLUMNS:
            v = [r[key] for r in rows if key in r and np.isfinite(r[key])]
            out[key] = float(np.mean(v)) if v else float('nan')
            out[f'{key}_windows'] = len(v)
        return out

    d = np.asarray(displaced) if displaced else np.zeros(0)
    return {'data': str(data), 'split': split, 'windows': len(idx), 'context_frames': t0, 'horizon': horizon,
            'search_px': search_px, 'step': step,
            'overall': {name: mean(rows) for name, rows in per.items()},
            'by_task': {t: {name: mean(rows) for name, rows in rows_by.items()}
                        for t, rows_by in sorted(by_task.items())},
            'moved_frames': int(len(d)),
            'centroid_shift_px': {'median': float(np.median(d)) if len(d) else float('nan'),
                                  'p90': float(np.percentile(d, 90)) if len(d) else float('nan'),
                                  'under_half_px': float((d < 0.5).mean()) if len(d) else float('nan')}}


def markdown(report: dict[str, Any]) -> str:
    cols = list(COLUMNS)
    lines = [f"Motion oracle on {report['data']} ({report['split']}, {report['windows']} windows, "
             f"{report['horizon']} frames; best shift searched over +-{report['search_px']} px in "
             f"{report['step']} px steps)", '',
             '| rows | row | ' + ' | '.join(COLUMNS[c] for c in cols) + ' |',
             '| --- | --- | ' + ' | '.join('---' for _ in cols) + ' |']
    groups = [('all', report['overall'])] + list(report['by_task'].items())
    for group, rows in groups:
        for n, name in enumerate(ROWS):
            r = rows[name]
            cells = [f"{r[c]:.2f}" if np.isfinite(r[c]) else '-' for c in cols]
            lines.append(f"| {group if n == 0 else ''} | {name} | " + ' | '.join(cells) + ' |')
    c = report['centroid_shift_px']
    lines += ['', f"Moved frames: {report['moved_frames']}; the object mask's centroid moved by a median "
              f"{c['median']:.2f} px (90th percentile {c['p90']:.2f}); {100 * c['under_half_px']:.0f}% of them by "
              'under half a pixel (the arm passed over the object, or its shading changed).']
    return '\n'.join(lines) + '\n'


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn motion-oracle', description=__doc__.split('\n\n')[0])
    p.add_argument('--data', required=True, help='clip store (with object_mask, as rodyn sim writes)')
    p.add_argument('--split', default='val', choices=['train', 'val', 'all'])
    p.add_argument('--context-frames', type=positive_int, default=2, help="the model's T0 (the reference is the last)")
    p.add_argument('--horizon', type=positive_int, default=8, help='future frames per window')
    p.add_argument('--max-windows', type=positive_int, default=40, help="windows, spread as rodyn evaluate's")
    p.add_argument('--search-px', type=float, default=8.0, help='best shift: largest |dx|, |dy| in pixels')
    p.add_argument('--step', type=float, default=0.5, help='best shift: grid step in pixels')
    p.add_argument('--out', type=Path, default=None, help='folder for report.json and table.md')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    if not (0 < args.step <= args.search_px <= 64):
        print('error: need 0 < --step <= --search-px <= 64', file=sys.stderr)
        return 2
    try:
        report = evaluate_oracle(args.data, args.split, args.context_frames, args.horizon, args.max_windows,
                                 args.search_px, args.step, progress=not args.no_progress)
    except OracleInputError as e:
        print(f'error: {e}', file=sys.stderr)
        return 2
    table = markdown(report)
    print(table, end='')
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / 'report.json').write_text(json.dumps(report, indent=2))
        (args.out / 'table.md').write_text(table)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
