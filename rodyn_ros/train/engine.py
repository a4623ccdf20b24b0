"""What every training command shares: one training loop (`run_loop`: LR schedule, log / validate /
checkpoint cadence, resume, save on Ctrl-C, teardown), progress bars, JSONL logs, `--set` overrides and the
command body. Each command supplies only its step function, its validation and its save; devices, DDP and
loaders live in `rodyn_ros.runtime`.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from ..config import ConfigError, load_config
from ..model.checkpoint import CheckpointError
from ..paths import config_path
from ..runtime import Dist, all_reduce_mean, teardown


def lr_at(step: int, base: float, warmup: int, total: int, min_ratio: float = 0.1) -> float:
    """Linear warm-up then cosine decay to `min_ratio * base`."""
    if step < warmup:
        return base * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return base * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


@dataclass
class Cadence:
    """How long to train and how often to log, validate and checkpoint (in optimizer steps)."""
    steps: int
    log_every: int = 10
    val_every: int = 250
    ckpt_every: int = 250
    lr: float = 1e-3
    warmup_steps: int = 100

    def __post_init__(self) -> None:
        for name in ('steps', 'log_every', 'val_every', 'ckpt_every'):
            if getattr(self, name) < 1:
                raise ConfigError(f'train.{name} must be >= 1, got {getattr(self, name)}')
        if not self.lr > 0 or self.warmup_steps < 0:
            raise ConfigError(f'train.lr must be > 0 and train.warmup_steps >= 0 (got {self.lr}, '
                              f'{self.warmup_steps})')


def check_train_section(cfg: Any, at_least_1: tuple[str, ...] = (), at_least_0: tuple[str, ...] = (),
                        positive: tuple[str, ...] = (), fraction: tuple[str, ...] = ()) -> None:
    """The numbers of a `train:` section, checked when the config is built (before any run folder exists):
    integers >= 1 / >= 0, finite floats > 0, fractions in [0, 1). ConfigError naming the key otherwise."""
    for name in at_least_1 + at_least_0:
        value, low = getattr(cfg, name), 1 if name in at_least_1 else 0
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ConfigError(f'train.{name} must be an integer >= {low}, got {value!r}')
    for name in positive:
        value = getattr(cfg, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError(f'train.{name} must be a finite number > 0, got {value!r}')
    for name in fraction:
        value = getattr(cfg, name)
        if not (isinstance(value, (int, float)) and 0 <= value < 1):
            raise ConfigError(f'train.{name} must be in [0, 1), got {value!r}')


StepFn = Callable[[int, float], tuple[dict[str, float], int]]


def run_loop(name: str, cadence: Cadence, start_step: int, step_fn: StepFn, *, d: Dist, log: JsonlLog,
             optimizers: Sequence[torch.optim.Optimizer], save: Callable[[int, dict[str, Any]], None],
             validate: Callable[[int], dict[str, Any]] | None = None, progress: bool = True,
             rate_unit: str = 'images_per_s', postfix: Callable[[dict[str, float], float], dict] | None = None,
             ) -> tuple[int, dict[str, Any]]:
    """Train from `start_step` to `cadence.steps`; returns (final step, last validation results).

    step_fn(step, lr) runs one optimizer step and returns (scalar logs, items processed for the throughput).
    The loop sets the learning rate (warm-up + cosine) on `optimizers`, reduces logs across ranks every
    `log_every` steps, calls `validate(step)` every `val_every` and `save(step, results)` every
    `ckpt_every` steps and at the end; on Ctrl-C it saves, then re-raises; it always tears DDP down.
    """
    bar = tqdm(total=cadence.steps, initial=start_step, desc=name, unit='step', disable=not (progress and d.main))
    speed = Throughput()
    results: dict[str, Any] = {}
    step = start_step
    try:
        while step < cadence.steps:
            lr = lr_at(step, cadence.lr, cadence.warmup_steps, cadence.steps)
            for opt in optimizers:
                for g in opt.param_groups:   # a group may scale the schedule (heads trained from scratch)
                    g['lr'] = lr * g.get('lr_scale', 1.0)
            logs, items = step_fn(step, lr)
            step += 1
            speed.add(items * d.world)
            if step % cadence.log_every == 0 or step == cadence.steps:
                logs = all_reduce_mean(logs, d)
                rate = speed.rate()
                shown = postfix(logs, rate) if postfix else {'loss': f'{logs.get("loss", float("nan")):.4f}'}
                bar.set_postfix(**shown)
                log.write(event='train', step=step, lr=lr, **{rate_unit: rate}, **logs)
            bar.update(1)
            if validate is not None and (step % cadence.val_every == 0 or step == cadence.steps):
                results = validate(step)
                log.write(event='val', step=step, **flatten(results))
            if step % cadence.ckpt_every == 0 or step == cadence.steps:
                save(step, results)
    except KeyboardInterrupt:
        save(step, results)
        raise
    finally:
        bar.close()
        teardown(d)
    return step, results


def flatten(results: dict[str, Any], prefix: str = '') -> dict[str, Any]:
    """{'dynamics': {'psnr': 20}} -> {'dynamics/psnr': 20}."""
    out: dict[str, Any] = {}
    for k, v in results.items():
        if isinstance(v, dict):
            out.update(flatten(v, f'{prefix}{k}/'))
        else:
            out[f'{prefix}{k}'] = v
    return out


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


class Terminated(KeyboardInterrupt):
    """SIGTERM during a single-process training run: handled like Ctrl-C (save `last`, then stop)."""


@contextlib.contextmanager
def terminate_saves():
    """While training, SIGTERM (`kill`, a scheduler's preemption, a session ending) saves `last` as Ctrl-C does,
    instead of losing the steps since the last checkpoint. Single-process runs only: under torchrun the launcher
    sends SIGTERM to every worker when one fails, and the ranks must not diverge into saving."""
    if (threading.current_thread() is not threading.main_thread()
            or int(os.environ.get('WORLD_SIZE', '1')) > 1):
        yield
        return

    def raise_terminated(signum, frame):
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """`--set a.b=VALUE` pairs (VALUE parsed as YAML, with the limits of `parse_yaml`) -> {'a.b': value}."""
    import yaml

    from ..config import parse_yaml

    out = {}
    for pair in pairs:
        if '=' not in pair:
            raise ConfigError(f'--set expects KEY=VALUE, got {pair!r}')
        k, v = pair.split('=', 1)
        try:
            out[k.strip()] = parse_yaml(v, f'--set {k.strip()}')
        except yaml.YAMLError as exc:
            raise ConfigError(f'--set {k.strip()}: the value is not YAML: {" ".join(str(exc).split())}') from None
    return out


def run_command(args: argparse.Namespace, cfg_cls: type, default_yaml: str, train_fn, flags: dict[str, Any]
                ) -> tuple[int, dict[str, Any] | None]:
    """The shared body of the train-* commands: config + overrides, train, report interruption and errors."""
    overrides = parse_overrides(args.set)
    overrides.update({k: v for k, v in flags.items() if v is not None})
    cfg = load_config(cfg_cls, args.config or config_path(default_yaml), overrides)
    out = Path(args.out)
    new_folder = not out.exists()
    try:
        with terminate_saves():
            summary = train_fn(cfg, args.data, args.out, progress=not args.no_progress)
    except (CheckpointError, ValueError) as exc:   # bad checkpoints, configs or data: a message, not a traceback
        if new_folder and out.is_dir() and not any(out.iterdir()):
            out.rmdir()   # refused before anything was written: no empty run folder left behind
        print(f'error: {exc}', file=sys.stderr)
        return 2, None
    except KeyboardInterrupt as exc:
        why = 'terminated (SIGTERM)' if isinstance(exc, Terminated) else 'interrupted'
        print(f'\n{why}: the last checkpoint is in {args.out}; run the same command to resume.', file=sys.stderr)
        return (143 if isinstance(exc, Terminated) else 130), None
    print(f'trained to step {summary["step"]}: {summary["checkpoint"]}')
    return 0, summary
