"""`rodyn eval-tokenizer`: reconstruction quality of a tokenizer checkpoint on held-out windows.

Context frames go through (E_c, D_c), future frames through (E_p, D_p); metrics are reported for both:
PSNR, SSIM (see metrics.py), depth AbsRel / RMSE / delta<1.25 on valid pixels, robot-mask IoU, PSNR inside
the real robot mask and inside the movable-object mask (where the store has one), and LPIPS only
when backbone and LPIPS weights are given by path (otherwise reported as skipped, never estimated).
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from contextlib import contextmanager, nullcontext
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..cli_types import positive_int
from ..data.clip_dataset import ClipDataset
from ..model.checkpoint import CheckpointError
from ..model.tokenizer import TokenizerConfig
from ..viz import frame_tile, grid, save_png
from . import metrics

KEYS = ['rgb', 'depth', 'robot_mask', 'robot_mask_valid']
OBJECT_KEYS = ['object_mask', 'object_mask_valid']   # scored where the store has them (rodyn sim writes them)


def keys_for(data, keys: list[str] = KEYS) -> list[str]:
    """`keys` plus the movable-object mask arrays when the clip store at `data` has them."""
    store_keys = ClipDataset(data, 1, 0, 'all').store.keys
    return [*keys, *(k for k in OBJECT_KEYS if k in store_keys and k not in keys)]


@torch.no_grad()
def reconstruct(model, batch: dict[str, torch.Tensor], context_frames: int) -> dict[str, dict[str, torch.Tensor]]:
    """{'context': physical outputs (B, T0, ...), 'dynamics': (B, K, ...)} for one batch."""
    out = model(model.prepare(batch), context_frames)
    res = {'context': model.to_physical(out['context'])}
    if 'dynamics' in out:
        res['dynamics'] = model.to_physical(out['dynamics'])
        if out['dynamics_enc'].shift is not None:   # object_code: the encoder's coded shift, grid units
            res['code_shift'] = out['dynamics_enc'].shift
    return res


def mask_shifts(batch: dict[str, torch.Tensor], context_frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The object masks' centroid shift (pixels, (B * K, 2)) from the newest context frame to each future frame,
    and whether the frame counts (`losses.centroid_shift`)."""
    from ..model.losses import centroid_shift

    om = (batch['object_mask'] * batch['object_mask_valid'][:, :, None, None]).float()
    t0 = context_frames
    fut = om[:, t0:].flatten(0, 1)[:, None]
    ref = om[:, t0 - 1:t0].expand(-1, om.shape[1] - t0, -1, -1).flatten(0, 1)[:, None]
    return centroid_shift(fut, ref)


def code_shift_errors(shift: torch.Tensor, batch: dict[str, torch.Tensor], context_frames: int, resolution: int
                      ) -> dict[str, list[float]]:
    """object_code's coded shift (B, K, 2, grid units) against the object masks' centroid shift: the mean L1
    error in pixels on frames where the object moved more than a pixel ('object_code_error_px'), and whether a
    still object (under a quarter pixel) was coded as moved ('object_code_still_moved', 0 / 1 per frame)."""
    target, ok = mask_shifts(batch, context_frames)
    coded = shift.flatten(0, 1).float().cpu() * (resolution / 2)
    moved, still = ok & (target.abs().amax(1) > 1), ok & (target.abs().amax(1) < 0.25)
    return {'object_code_error_px': (coded - target).abs().mean(1)[moved].tolist(),
            'object_code_still_moved': (coded[still].abs().amax(1) > 0).float().tolist()}


def frame_metrics(phys: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], sl: slice,
                  lpips_fn=None) -> dict[str, list[float]]:
    """Per-frame metric values for one part (context or dynamics) of a batch."""
    real_rgb = batch['rgb'][:, sl].flatten(0, 1)
    fake_rgb = phys['rgb'].flatten(0, 1).cpu()
    vals: dict[str, list[float]] = {'psnr': metrics.psnr(fake_rgb, real_rgb).tolist(),
                                    'ssim': metrics.ssim(fake_rgb, real_rgb).tolist()}
    if 'depth' in phys:
        de = metrics.depth_errors(phys['depth'].flatten(0, 1).cpu(), batch['depth'][:, sl].flatten(0, 1))
        vals.update({f'depth_{k}': v.tolist() for k, v in de.items()})
    present = batch['robot_mask_valid'][:, sl].flatten(0, 1)
    if 'mask' in phys and present.any():
        iou = metrics.mask_iou(phys['mask'].flatten(0, 1).cpu()[present],
                               batch['robot_mask'][:, sl].flatten(0, 1)[present])
        vals['mask_iou'] = iou.tolist()
    if present.any():
        robot = batch['robot_mask'][:, sl].flatten(0, 1) > 0
        vals['psnr_robot'] = [v for v in metrics.masked_psnr(fake_rgb, real_rgb, robot)[present].tolist()
                              if np.isfinite(v)]
    if 'object_mask' in batch:   # PSNR inside the movable objects: what a scene-erasing model loses
        has = batch['object_mask_valid'][:, sl].flatten(0, 1)
        obj = batch['object_mask'][:, sl].flatten(0, 1) > 0
        per = metrics.masked_psnr(fake_rgb, real_rgb, obj)
        vals['psnr_object'] = [v for v in per[has].tolist() if np.isfinite(v)]
        if sl.start:   # future frames: split into object moved / still against the newest context frame
            k = real_rgb.shape[0] // batch['rgb'].shape[0]
            last = batch['rgb'][:, sl.start - 1, None].expand(-1, k, *batch['rgb'].shape[2:]).flatten(0, 1)
            moved = metrics.object_moved(real_rgb, last, obj)
            for key, sel in (('psnr_object_moved', moved), ('psnr_object_still', ~moved)):
                vals[key] = [v for v in per[has & sel].tolist() if np.isfinite(v)]
            changed = metrics.changed_object_pixels(real_rgb, last, obj & has[:, None, None])
            pooled = [metrics.pooled_psnr(f, r, c) for f, r, c in zip(
                fake_rgb.split(k), real_rgb.split(k), changed.split(k))]     # one value per window, as evaluate
            vals['psnr_object_changed'] = [v for v in pooled if np.isfinite(v)]
    if lpips_fn is not None:
        vals['lpips'] = lpips_fn(fake_rgb, real_rgb).tolist()
    return vals


def summarize(values: dict[str, list[float]]) -> dict[str, float]:
    return {k: float(np.nanmean(v)) if len(v) else float('nan') for k, v in values.items()}


@torch.no_grad()
@contextmanager
def oracle_object_shift(model, batch: dict[str, torch.Tensor], context_frames: int):
    """Within it, model.object_motion's shift is the object masks' centroid shift (losses.centroid_shift) in
    every future frame where that counts, the model's own elsewhere: the design's ceiling with a perfect shift
    read-out, the layer and everything else as trained."""
    dec = model.dynamics_decoder
    h, w = batch['object_mask'].shape[-2:]
    target, ok = mask_shifts(batch, context_frames)
    exact = target / target.new_tensor([w / 2, h / 2])
    own = dec.object_shift

    def shift(x, layer):
        s = own(x, layer)
        return torch.where(ok[:, None].to(s.device), exact.to(s.device, s.dtype), s)

    dec.object_shift = shift
    try:
        yield
    finally:
        del dec.object_shift


def evaluate(model, loader, context_frames: int, device: torch.device, max_batches: int | None = None,
             lpips_fn=None, object_shift: str = 'model') -> dict[str, dict[str, float]]:
    """object_shift='oracle': model.object_motion's shift replaced by the masks' (`oracle_object_shift`)."""
    model.eval()
    acc: dict[str, dict[str, list[float]]] = {'context': defaultdict(list), 'dynamics': defaultdict(list)}
    for i, batch in enumerate(loader):
        if max_batches is not None and i >= max_batches:
            break
        with oracle_object_shift(model, batch, context_frames) if object_shift == 'oracle' else nullcontext():
            rec = reconstruct(model, {k: v.to(device) for k, v in batch.items()}, context_frames)
        for part, sl in (('context', slice(0, context_frames)), ('dynamics', slice(context_frames, None))):
            if part in rec:
                for k, v in frame_metrics(rec[part], batch, sl, lpips_fn).items():
                    acc[part][k].extend(v)
        if 'code_shift' in rec and 'object_mask' in batch:
            for k, v in code_shift_errors(rec['code_shift'], batch, context_frames, model.cfg.resolution).items():
                acc['dynamics'][k].extend(v)
    return {part: summarize(v) for part, v in acc.items() if v}


@torch.no_grad()
def save_grid(model, batch: dict[str, torch.Tensor], context_frames: int, path: Path, rows: int = 4) -> Path:
    """PNG: per sample, [real | reconstructed] (RGB | depth | mask) for the first context and last future frame.
    `batch` is on the CPU; the model runs on its own device."""
    device = next(model.parameters()).device
    rec = reconstruct(model, {k: v.to(device) for k, v in batch.items()}, context_frames)
    lines = []
    for b in range(min(rows, batch['rgb'].shape[0])):
        tiles = []
        for part, t_real, t_rec in (('context', 0, 0), ('dynamics', batch['rgb'].shape[1] - 1, -1)):
            if part not in rec:
                continue
            d_real = batch['depth'][b, t_real].numpy()
            vals = d_real[np.isfinite(d_real)]
            rng = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
            real = frame_tile(batch['rgb'][b, t_real].numpy(), d_real, batch['robot_mask'][b, t_real].numpy(), rng)
            p = rec[part]
            dep = p['depth'][b, t_rec].cpu().numpy() if 'depth' in p else np.full(d_real.shape, np.nan)
            msk = (p['mask'][b, t_rec].cpu().numpy() > 0.5) if 'mask' in p else None
            fake = frame_tile(p['rgb'][b, t_rec].cpu().numpy(), dep, msk, rng)
            tiles += [real, np.full((real.shape[0], 2, 3), 255, np.uint8), fake,
                      np.full((real.shape[0], 6, 3), 255, np.uint8)]
        lines.append(np.concatenate(tiles[:-1], axis=1))
    return save_png(path, grid(lines), scale=2)


def format_table(results: dict[str, dict[str, float]]) -> str:
    keys = sorted({k for r in results.values() for k in r})
    lines = ['| frames | ' + ' | '.join(keys) + ' |', '|' + ' --- |' * (len(keys) + 1)]
    for part, r in results.items():
        lines.append(f'| {part} | ' + ' | '.join(f'{r[k]:.4f}' if k in r else '-' for k in keys) + ' |')
    return '\n'.join(lines)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn eval-tokenizer', description=__doc__.split('\n')[0])
    p.add_argument('--checkpoint', required=True,
                   help="tokenizer checkpoint prefix (e.g. runs/tok/tokenizer), or a world model's (its tokenizer "
                        'half, e.g. models/default/world_model)')
    p.add_argument('--data', required=True, help='clip store (.zarr)')
    p.add_argument('--split', default='val', choices=['train', 'val', 'all'])
    p.add_argument('--context-frames', type=positive_int, default=2)
    p.add_argument('--future-frames', type=positive_int, default=2)
    p.add_argument('--batch-size', type=positive_int, default=16)
    p.add_argument('--max-batches', type=positive_int, help='evaluate at most this many batches')
    p.add_argument('--lpips-vgg', help='torchvision vgg16 weights (.pth / .safetensors) for LPIPS')
    p.add_argument('--lpips-lin', help="LPIPS linear-layer weights (the lpips package's weights/v0.1/vgg.pth)")
    p.add_argument('--object-shift', choices=['model', 'oracle', 'code'], default='model',
                   help="model.object_motion's shift: the model's own; the object masks' centroid shift (the "
                        "design's ceiling with a perfect read-out; stores with object_mask); or 'code', the "
                        "encoder's block-matched shift coded as object_code does (for a checkpoint trained "
                        "without it)")
    p.add_argument('--object-min-shift', type=float, metavar='PX',
                   help="override model.object_min_shift: object shifts under PX pixels count as none")
    p.add_argument('--device', default='auto')
    p.add_argument('--out', help='write the results as JSON here (and a PNG grid beside it)')
    return p


def run(args: argparse.Namespace) -> int:
    from ..model.checkpoint_kinds import load_tokenizer_with_meta
    from ..runtime import loader, setup_distributed

    d = setup_distributed(args.device)
    try:
        model, _ = load_tokenizer_with_meta(args.checkpoint, d.device)
    except CheckpointError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    if args.object_shift != 'model' or args.object_min_shift is not None:
        if not model.dynamics_decoder.object_motion:
            print(f'error: --object-shift / --object-min-shift: {args.checkpoint} has no model.object_motion',
                  file=sys.stderr)
            return 2
        if args.object_shift == 'oracle' and model.cfg.object_code:
            print(f'error: --object-shift oracle replaces the read-out of the shift; {args.checkpoint} codes it '
                  '(model.object_code)', file=sys.stderr)
            return 2
        if args.object_shift == 'code':
            model.cfg.object_code = True   # the encoder and decoder share this config
        if args.object_min_shift is not None:
            try:
                checked = TokenizerConfig(**{**asdict(model.cfg), 'object_min_shift': args.object_min_shift})
                model.cfg.object_min_shift = checked.object_min_shift   # the decoder shares this config
            except ValueError as exc:
                print(f'error: --object-min-shift: {exc}', file=sys.stderr)
                return 2
    if args.object_shift == 'oracle' and 'object_mask' not in keys_for(args.data):
        print(f'error: --object-shift oracle needs a store with object_mask; {args.data} has none', file=sys.stderr)
        return 2
    lpips_fn = None
    if args.lpips_vgg or args.lpips_lin:
        if not (args.lpips_vgg and args.lpips_lin):
            print('error: LPIPS needs both --lpips-vgg and --lpips-lin', file=sys.stderr)
            return 2
        from .lpips import LPIPS
        lpips_fn = LPIPS(args.lpips_vgg, args.lpips_lin)
    ds = ClipDataset(args.data, args.context_frames, args.future_frames, split=args.split,
                     keys=keys_for(args.data), stride=args.context_frames + args.future_frames)
    dl = loader(ds, args.batch_size, d, seed=0, shuffle=False, drop_last=False)
    results = evaluate(model, dl, args.context_frames, d.device, args.max_batches, lpips_fn, args.object_shift)
    print(f'{args.checkpoint} on {args.data} [{args.split}]: {len(ds)} windows')
    print(format_table(results))
    if lpips_fn is None:
        print('LPIPS: skipped (needs --lpips-vgg and --lpips-lin weights; none are downloaded)')
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        payload: dict[str, Any] = {'checkpoint': args.checkpoint, 'data': args.data, 'split': args.split,
                                   'windows': len(ds), 'results': results, 'object_shift': args.object_shift,
                                   'object_min_shift': getattr(model.cfg, 'object_min_shift', 0.0),
                                   'object_code': bool(getattr(model.cfg, 'object_code', False)),
                                   'lpips': 'computed' if lpips_fn else 'skipped'}
        out.write_text(json.dumps(payload, indent=2))
        save_grid(model, next(iter(dl)), args.context_frames, out.with_suffix('.png'))
    return 0
