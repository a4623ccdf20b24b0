"""`rodyn train-mask`: train the learned robot-mask extractor on a clip store's masks (frames with a mask)."""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..config import to_dict
from ..data.clip_dataset import ClipDataset
from ..eval.metrics import mask_iou
from ..model import checkpoint as ckpt
from ..model.losses import dice_loss
from ..model.mask_net import MaskNet, MaskNetConfig
from . import engine

KIND = 'mask_net'
KEYS = ['rgb', 'depth', 'robot_mask', 'robot_mask_valid']


def load_mask_net(prefix: str | Path, device: torch.device | str = 'cpu') -> MaskNet:
    meta, tensors = ckpt.load(prefix, KIND)
    net = MaskNet(ckpt.config_of(MaskNetConfig, meta, prefix))
    ckpt.load_into(net, tensors, 'model.')
    return net.to(device).eval()


def train(data: str | Path, out: str | Path, steps: int = 1500, batch_size: int = 32, lr: float = 2e-3,
          channels: int = 16, seed: int = 0, device: str = 'auto', progress: bool = True) -> dict[str, Any]:
    d = engine.setup_distributed(device)
    torch.manual_seed(seed)
    train_ds = ClipDataset(data, 1, 0, 'train', keys=KEYS)
    val_ds = ClipDataset(data, 1, 0, 'val', keys=KEYS, stride=3)
    train_ds.windows = [w for w in train_ds.windows if train_ds.store.data['robot_mask_valid'][w.start]]
    if not train_ds.windows:
        raise ValueError(f'{data} has no frame with a robot mask to learn from')
    st = train_ds.stats.get('depth', {'mean': [1.0], 'std': [0.5]})
    cfg = MaskNetConfig(resolution=train_ds.store.resolution[0], channels=channels,
                        depth_mean=float(st['mean'][0]), depth_std=max(float(st['std'][0]), 1e-3))
    net = MaskNet(cfg).to(d.device)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    dl = engine.infinite(engine.loader(train_ds, batch_size, d, seed))
    bar = tqdm(range(steps), desc='mask net', unit='step', disable=not progress)
    for step in bar:
        _, b = next(dl)
        b = engine.to_device(b, d.device)
        for g in opt.param_groups:
            g['lr'] = engine.lr_at(step, lr, 50, steps)
        logits = net(net.inputs(b['rgb'][:, 0], b['depth'][:, 0]))
        target = b['robot_mask'][:, 0].float()
        ones = torch.ones_like(target)[:, None]
        loss = F.binary_cross_entropy_with_logits(logits, target) + dice_loss(logits[:, None], target[:, None], ones)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 20 == 0:
            bar.set_postfix(loss=f'{float(loss.detach()):.4f}')
    iou = evaluate(net, val_ds if len(val_ds) else train_ds, d.device)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    ckpt.save(out, KIND, dataclasses.asdict(cfg), {f'model.{k}': v for k, v in net.state_dict().items()},
              {'steps': steps, 'data': str(data), 'val_iou': iou})
    engine.teardown(d)
    return {'checkpoint': str(out), 'val_iou': iou, 'config': to_dict(cfg)}


@torch.no_grad()
def evaluate(net: MaskNet, ds: ClipDataset, device, max_frames: int = 512) -> float:
    net.eval()
    ious = []
    for i in range(min(len(ds), max_frames)):
        it = ds[i]
        if not it['robot_mask_valid'][0]:
            continue
        p = net.predict(torch.from_numpy(it['rgb']).to(device), torch.from_numpy(it['depth']).to(device))
        ious.append(float(mask_iou(p.cpu(), torch.from_numpy(it['robot_mask']))[0]))
    return float(np.mean(ious)) if ious else float('nan')


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn train-mask', description=__doc__.split('\n')[0])
    p.add_argument('--data', required=True)
    p.add_argument('--out', required=True, help='checkpoint prefix, e.g. runs/mask/mask_net')
    p.add_argument('--steps', type=int, default=1500)
    p.add_argument('--batch-size', type=int, default=32)
    p.add_argument('--lr', type=float, default=2e-3)
    p.add_argument('--channels', type=int, default=16)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--device', default='auto')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    try:
        r = train(args.data, args.out, args.steps, args.batch_size, args.lr, args.channels, args.seed, args.device,
                  not args.no_progress)
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    print(f'{r["checkpoint"]}: validation mask IoU {r["val_iou"]:.3f}')
    return 0
