"""What the torch benchmarks share: device / thread set-up with the machine line, and synchronized timing."""
from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable

import torch


def setup(device: str, threads: int) -> torch.device:
    """Apply `threads` (0: torch default) and the allocator tuning the node and the CLI apply (off with
    RODYN_MALLOC_TUNING=0), and print the machine line every result in RESULTS.md starts with."""
    from rodyn_ros.runtime import keep_freed_memory

    tuned = keep_freed_memory()
    if threads:
        torch.set_num_threads(threads)
    dev = torch.device(device)
    print(f'machine: {platform.machine()} cores={os.cpu_count()} torch={torch.__version__} device={dev} '
          f'threads={torch.get_num_threads()} malloc_tuning={tuned}')
    return dev


def interleaved(fns: dict[str, Callable[[int], object]], device: torch.device, repeats: int
                ) -> dict[str, list[float]]:
    """Seconds per call of each fn(i), the variants alternating call by call after one warm-up each (so all
    see the same machine load); CUDA work is waited for."""
    for fn in fns.values():
        fn(-1)
    out: dict[str, list[float]] = {k: [] for k in fns}
    for i in range(repeats):
        for k, fn in fns.items():
            if device.type == 'cuda':
                torch.cuda.synchronize()
            t = time.perf_counter()
            fn(i)
            if device.type == 'cuda':
                torch.cuda.synchronize()
            out[k].append(time.perf_counter() - t)
    return out


def timings(fn: Callable[[int], object], device: torch.device, repeats: int) -> list[float]:
    """Seconds per call of fn(i) over `repeats` calls after one warm-up (CUDA work is waited for)."""
    return interleaved({'fn': fn}, device, repeats)['fn']
