"""What training, evaluation and serving share about where and how tensors run: torchrun / DDP set-up,
devices and precision, and the clip-window data loaders.

Conventions: fp32 on CPU (this kind of CPU has no fast bf16), bf16 autocast on CUDA; DDP when started by
`torchrun` (env RANK / WORLD_SIZE / LOCAL_RANK), NCCL on CUDA and gloo on CPU; only rank 0 writes files.
Nothing here imports the training code, so `eval/` and the node can use it.
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler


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


def check_device(device: str | torch.device) -> torch.device:
    """`device` as a torch.device ('auto': CUDA if present, else CPU); ConfigError when it is not a device
    name or not on this machine (instead of torch's RuntimeError mid-run)."""
    from .config import ConfigError

    if device == 'auto':
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f'device {device!r} is not a device (cpu, cuda, cuda:N)') from exc
    if dev.type == 'cuda' and not torch.cuda.is_available():
        raise ConfigError(f'device {str(device)!r} requested but CUDA is not available on this machine')
    if dev.type == 'cuda' and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(f'device {str(device)!r}: this machine has {torch.cuda.device_count()} CUDA device(s)')
    if dev.type not in ('cpu', 'cuda'):
        raise ConfigError(f'device {str(device)!r}: only cpu and cuda are supported')
    return dev


def setup_distributed(device: str = 'auto') -> Dist:
    """Initialise DDP when launched by torchrun; pick the device (`auto`: CUDA if present)."""
    want_cuda = check_device(device).type == 'cuda'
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


def loader(ds: Dataset, batch_size: int, d: Dist, seed: int, num_workers: int = 0, shuffle: bool = True,
           drop_last: bool = True) -> DataLoader:
    if len(ds) == 0:
        episodes, window = len(getattr(ds, 'episodes', ())), getattr(ds, 'window', '?')
        raise ValueError(f'no training windows: {episodes} episode(s) in the split, none has {window} '
                         'consecutive frames')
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


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def all_reduce_mean(values: dict[str, float], d: Dist) -> dict[str, float]:
    if not d.enabled:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=d.device)
    dist.all_reduce(t)
    return {k: float(v) / d.world for k, v in zip(keys, t.tolist())}
