"""What training, evaluation and serving share about where and how tensors run: torchrun / DDP set-up,
devices and precision, and the clip-window data loaders.

Conventions: fp32 on CPU (this kind of CPU has no fast bf16), bf16 autocast on CUDA; DDP when started by
`torchrun` (env RANK / WORLD_SIZE / LOCAL_RANK), NCCL on CUDA and gloo on CPU; only rank 0 writes files.
Nothing here imports the training code, so `eval/` and the node can use it.
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import platform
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


# glibc's malloc hands a freed block above its mmap threshold (and a heap top above its trim threshold) back to
# the OS at once, so the next tensor of that size page-faults every page again. For the decoder's 64x64 pixel
# layers at 16 rows that was 10 ms of page faults around 1-2 ms of arithmetic per convolution on the 2-core CPU
# (bench/RESULTS.md, 2026-12-22): the allocators PyTorch's CPU tuning guides recommend (jemalloc, tcmalloc) keep
# freed memory instead, and these two settings make glibc do the same. The cost: the process keeps its peak heap.
MALLOC_TRIM_THRESHOLD = 512 << 20   # bytes of free heap top kept before any is returned to the OS
MALLOC_MMAP_THRESHOLD = 32 << 20    # blocks up to this come from the heap (glibc's largest: 32 MiB on 64-bit)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3   # mallopt parameter numbers (malloc.h)
_allocator_tuned: bool | None = None


def keep_freed_memory() -> bool:
    """Tune glibc's malloc to keep freed tensor memory (above); once per process, True when applied. Off with
    RODYN_MALLOC_TUNING=0, and left alone where MALLOC_TRIM_THRESHOLD_ / MALLOC_MMAP_THRESHOLD_ are set (the
    user's own tuning) or the C library is not glibc."""
    global _allocator_tuned
    if _allocator_tuned is not None:
        return _allocator_tuned
    _allocator_tuned = False
    if (os.environ.get('RODYN_MALLOC_TUNING', '1') == '0' or platform.system() != 'Linux'
            or platform.libc_ver()[0] != 'glibc'
            or any(k in os.environ for k in ('MALLOC_TRIM_THRESHOLD_', 'MALLOC_MMAP_THRESHOLD_'))):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _allocator_tuned = bool(mallopt(_M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD)
                            and mallopt(_M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD))
    return _allocator_tuned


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
