"""What every training command shares: torchrun/DDP setup, devices and precision, the data loader, the
learning-rate schedule, progress bars, JSONL logs and resumable checkpoints.

Conventions: fp32 on CPU (this kind of CPU has no fast bf16), bf16 autocast on CUDA; DDP when started by
`torchrun` (env RANK / WORLD_SIZE / LOCAL_RANK), NCCL on CUDA and gloo on CPU; only rank 0 writes files.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler

from ..config import ConfigError, load_config
from ..data.clip_dataset import ClipDataset
from ..model.checkpoint import CheckpointError
from ..paths import config_path


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device('cpu')

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1 or dist.is_initialized()


def setup_distributed(device: str = 'auto') -> Dist:
    """Initialise DDP when launched by torchrun; pick the device (`auto`: CUDA if present)."""
    want_cuda = torch.cuda.is_available() if device == 'auto' else device.startswith('cuda')
    if want_cuda and not torch.cuda.is_available():
        raise RuntimeError(f'device {device!r} requested but CUDA is not available')
    if 'RANK' in os.environ and 'WORLD_SIZE' in os.environ:
        rank, world = int(os.environ['RANK']), int(os.environ['WORLD_SIZE'])
        local = int(os.environ.get('LOCAL_RANK', 0))
        if want_cuda:
            torch.cuda.set_device(local)
        if not dist.is_initialized():
            dist.init_process_group('nccl' if want_cuda else 'gloo')
        dev = torch.device(f'cuda:{local}') if want_cuda else torch.device('cpu')
        return Dist(rank, world, local, dev)
    dev = torch.device('cuda') if want_cuda else torch.device(device if device not in ('auto',) else 'cpu')
    return Dist(device=dev)


def teardown(d: Dist) -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def autocast(device: torch.device):
    """bf16 autocast on CUDA; plain fp32 elsewhere."""
    if device.type == 'cuda':
        return torch.autocast('cuda', dtype=torch.bfloat16)
    return contextlib.nullcontext()


def loader(ds: ClipDataset, batch_size: int, d: Dist, seed: int, num_workers: int = 0, shuffle: bool = True,
           drop_last: bool = True) -> DataLoader:
    if len(ds) == 0:
        raise ValueError(f'no training windows: {len(ds.episodes)} episode(s) in the split, none has '
                         f'{ds.window} consecutive frames')
    if d.enabled:
        sampler = DistributedSampler(ds, num_replicas=d.world, rank=d.rank, shuffle=shuffle, seed=seed,
                                     drop_last=drop_last)
    elif shuffle:
        sampler = RandomSampler(ds, generator=torch.Generator().manual_seed(seed))
    else:
        sampler = None
    bs = min(batch_size, max(1, len(ds) // d.world))
    return DataLoader(ds, batch_size=bs, sampler=sampler, shuffle=False, num_workers=num_workers,
                      drop_last=drop_last and len(ds) >= bs * d.world, persistent_workers=num_workers > 0,
                      collate_fn=collate)


def collate(items: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.stack([np.asarray(it[k]) for it in items])) for k in items[0]}


def infinite(dl: DataLoader, start_epoch: int = 0):
    """Batches forever, re-seeding distributed shuffles each epoch; yields (epoch, batch)."""
    epoch = start_epoch
    while True:
        if isinstance(dl.sampler, DistributedSampler):
            dl.sampler.set_epoch(epoch)
        for batch in dl:
            yield epoch, batch
        epoch += 1


def lr_at(step: int, base: float, warmup: int, total: int, min_ratio: float = 0.1) -> float:
    """Linear warm-up then cosine decay to `min_ratio * base`."""
    if step < warmup:
        return base * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return base * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def all_reduce_mean(values: dict[str, float], d: Dist) -> dict[str, float]:
    if not d.enabled:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=d.device)
    dist.all_reduce(t)
    return {k: float(v) / d.world for k, v in zip(keys, t.tolist())}


class JsonlLog:
    """Append-only metrics log (rank 0); survives resumes."""

    def __init__(self, path: Path, enabled: bool):
        self.path, self.enabled = path, enabled

    def write(self, **record: Any) -> None:
        if self.enabled:
            with self.path.open('a') as f:
                f.write(json.dumps({'time': time.time(), **record}) + '\n')


class Throughput:
    def __init__(self):
        self.t, self.n = time.perf_counter(), 0

    def add(self, n: int) -> None:
        self.n += n

    def rate(self) -> float:
        now = time.perf_counter()
        r = self.n / max(now - self.t, 1e-9)
        self.t, self.n = now, 0
        return r


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """`--set a.b=VALUE` pairs (VALUE parsed as YAML) -> {'a.b': value}."""
    import yaml

    out = {}
    for pair in pairs:
        if '=' not in pair:
            raise ConfigError(f'--set expects KEY=VALUE, got {pair!r}')
        k, v = pair.split('=', 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def run_command(args: argparse.Namespace, cfg_cls: type, default_yaml: str, train_fn, flags: dict[str, Any]
                ) -> tuple[int, dict[str, Any] | None]:
    """The shared body of the train-* commands: config + overrides, train, report interruption and errors."""
    overrides = parse_overrides(args.set)
    overrides.update({k: v for k, v in flags.items() if v is not None})
    cfg = load_config(cfg_cls, args.config or config_path(default_yaml), overrides)
    try:
        summary = train_fn(cfg, args.data, args.out, progress=not args.no_progress)
    except CheckpointError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2, None
    except KeyboardInterrupt:
        print(f'\ninterrupted: the last checkpoint is in {args.out}; run the same command to resume.',
              file=sys.stderr)
        return 130, None
    print(f'trained to step {summary["step"]}: {summary["checkpoint"]}')
    return 0, summary
