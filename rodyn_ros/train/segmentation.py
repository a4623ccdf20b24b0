"""`rodyn train-mask`: train the learned robot-mask extractor on a clip store's masks (frames with a mask).

Config: config/mask_net_cpu.yaml (model / train). `--out` is the checkpoint prefix the node loads
(e.g. runs/mask/mask_net -> mask_net.{safetensors,json}); `<prefix>_last.*` holds model + optimizer + step, so
rerunning the same command resumes. Single frames: the network sees one RGB + depth frame at a time.
"""
from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel as DDP

from ..config import from_dict, to_dict
from ..data.clip_dataset import ClipDataset
from ..eval.metrics import mask_iou
from ..model import checkpoint as ckpt
from ..model.checkpoint_kinds import MASK_NET as KIND
from ..model.checkpoint_kinds import save_mask_net, state_tensors
from ..model.losses import dice_loss
from ..model.mask_net import MaskNet, MaskNetConfig
from ..runtime import infinite, loader, setup_distributed, to_device
from . import engine

KEYS = ['rgb', 'depth', 'robot_mask', 'robot_mask_valid']


@dataclass
class MaskTrainConfig:
    steps: int = 1500
    batch_size: int = 32             # frames per process
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 50
    log_every: int = 20
    val_every: int = 500
    val_frames: int = 512            # validation frames scored (IoU) at each validation
    ckpt_every: int = 500
    seed: int = 0
    val_fraction: float = 0.1
    device: str = 'auto'

    def __post_init__(self) -> None:
        engine.check_train_section(self, ('steps', 'batch_size', 'log_every', 'val_every', 'val_frames',
                                          'ckpt_every'), ('warmup_steps',), ('lr',), ('val_fraction',))


@dataclass
class MaskRunConfig:
    model: MaskNetConfig = field(default_factory=MaskNetConfig)   # resolution and depth stats come from the data
    train: MaskTrainConfig = field(default_factory=MaskTrainConfig)


def train(cfg: MaskRunConfig, data: str | Path, out: str | Path, progress: bool = True) -> dict[str, Any]:
    tc = cfg.train
    cadence = engine.Cadence(tc.steps, tc.log_every, tc.val_every, tc.ckpt_every, tc.lr, tc.warmup_steps)
    d = setup_distributed(tc.device)
    torch.manual_seed(tc.seed + d.rank)
    out = Path(out)
    last = out.with_name(out.name + '_last')
    train_ds = ClipDataset(data, 1, 0, 'train', tc.val_fraction, tc.seed, keys=KEYS)
    val_ds = ClipDataset(data, 1, 0, 'val', tc.val_fraction, tc.seed, keys=KEYS, stride=3)
    valid = train_ds.store.data['robot_mask_valid']
    train_ds.windows = [w for w in train_ds.windows if valid[w.start]]
    if not train_ds.windows:
        raise ValueError(f'{data} has no frame with a robot mask to learn from')
    resume = ckpt.paths(last)[1].is_file()
    step = 0
    if resume:
        meta, tensors = ckpt.load(last, KIND)
        saved = from_dict(MaskRunConfig, meta['config'], where=f'{last} config')
        if saved.model.channels != cfg.model.channels:
            raise ckpt.CheckpointError(f'{last} holds a run with channels={saved.model.channels} (yours: '
                                       f'{cfg.model.channels}); use a new --out or the same config')
        cfg = dataclasses.replace(cfg, model=saved.model)
        step = int(meta['extra']['step'])
    else:
        st = train_ds.stats.get('depth', {'mean': [1.0], 'std': [0.5]})
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(
            cfg.model, resolution=train_ds.store.resolution[0], depth_mean=float(st['mean'][0]),
            depth_std=max(float(st['std'][0]), 1e-3)))
    net = MaskNet(cfg.model).to(d.device)
    opt = torch.optim.AdamW(net.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    if resume:
        ckpt.load_into(net, tensors, 'model.')
        ckpt.load_optimizer(opt, tensors, meta['extra']['optim'], 'optim.')
    ddp = DDP(net) if d.enabled else net
    if d.main:
        out.parent.mkdir(parents=True, exist_ok=True)
    log = engine.JsonlLog(out.with_name(out.name + '_log.jsonl'), d.main)
    if d.main and not resume:
        log.write(event='start', config=to_dict(cfg), train_frames=len(train_ds), val_frames=len(val_ds),
                  world=d.world)
    dl = loader(train_ds, tc.batch_size, d, tc.seed)
    batches = infinite(dl, step)   # the epoch index only re-seeds distributed shuffles

    def step_fn(step: int, lr: float) -> tuple[dict[str, float], int]:
        _, b = next(batches)
        b = to_device(b, d.device)
        net.train()
        logits = ddp(net.inputs(b['rgb'][:, 0], b['depth'][:, 0]))
        target = b['robot_mask'][:, 0].float()
        ones = torch.ones_like(target)[:, None]
        loss = F.binary_cross_entropy_with_logits(logits, target) + dice_loss(logits[:, None], target[:, None], ones)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return {'loss': float(loss.detach())}, dl.batch_size

    def validate(step: int) -> dict[str, Any]:
        return {'val_iou': evaluate(net, val_ds if len(val_ds) else train_ds, d.device, tc.val_frames)}

    def save(step: int, results: dict[str, Any]) -> None:
        if not d.main:
            return
        ot, ometa = ckpt.optimizer_tensors(opt)
        ckpt.save(last, KIND, to_dict(cfg), {**state_tensors(net, 'model.'), **ot},
                  {'step': step, 'optim': ometa, 'data': str(data)})
        save_mask_net(out, net, {'steps': step, 'data': str(data), 'val_iou': results.get('val_iou')})

    step, results = engine.run_loop('mask net', cadence, step, step_fn, d=d, log=log, optimizers=[opt], save=save,
                                    validate=validate, progress=progress)
    return {'step': step, 'checkpoint': str(out), 'val_iou': results.get('val_iou', float('nan')),
            'config': to_dict(cfg.model), 'results': results}


@torch.no_grad()
def evaluate(net: MaskNet, ds: ClipDataset, device, max_frames: int = 512) -> float:
    """Mean IoU of the thresholded prediction over up to `max_frames` frames that have a real mask."""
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
    p.add_argument('--config', help='YAML (model / train); default: config/mask_net_cpu.yaml')
    p.add_argument('--data', required=True, help='clip store (.zarr)')
    p.add_argument('--out', required=True, help='checkpoint prefix, e.g. runs/mask/mask_net; resumes from '
                                                '<prefix>_last.*')
    p.add_argument('--steps', type=int, help='override train.steps')
    p.add_argument('--batch-size', type=int, help='override train.batch_size (per process)')
    p.add_argument('--lr', type=float, help='override train.lr')
    p.add_argument('--channels', type=int, help='override model.channels')
    p.add_argument('--seed', type=int, help='override train.seed')
    p.add_argument('--device', help='auto | cpu | cuda (override train.device)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='override any config key')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    code, summary = engine.run_command(args, MaskRunConfig, 'mask_net_cpu.yaml', train, {
        'train.steps': args.steps, 'train.batch_size': args.batch_size, 'train.lr': args.lr,
        'model.channels': args.channels, 'train.seed': args.seed, 'train.device': args.device})
    if summary:
        print(f'  validation mask IoU {summary["val_iou"]:.3f}')
    return code
