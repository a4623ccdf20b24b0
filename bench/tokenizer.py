"""Benchmark: tokenizer encode / decode time per frame (rd vs naive concat) and training images/s.

    .venv/bin/python bench/tokenizer.py [--config config/tokenizer_cpu.yaml] [--device cpu|cuda] [--threads N]

Encode = context encoder + quantizer for T0 = 2 context frames, or dynamics encoder + quantizer for one
future frame given that context; decode likewise. Batch 1 (serving) and batch 16 (throughput) are timed.
Training: full forward + backward + AdamW step on batches of T0 + K = 4 frames per window.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import setup, timings  # noqa: E402

from rodyn_ros.config import load_config  # noqa: E402
from rodyn_ros.model.losses import LossConfig  # noqa: E402
from rodyn_ros.model.tokenizer import Tokenizer, count_parameters  # noqa: E402
from rodyn_ros.paths import config_path  # noqa: E402
from rodyn_ros.runtime import autocast  # noqa: E402
from rodyn_ros.train.reconstruction import TokenizerRunConfig, compute_loss  # noqa: E402


def fake_batch(b: int, t: int, res: int, device) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {'rgb': torch.randint(0, 255, (b, t, res, res, 3), dtype=torch.uint8, generator=g).to(device),
            'depth': (torch.rand(b, t, res, res, generator=g) + 0.5).to(device),
            'robot_mask': (torch.rand(b, t, res, res, generator=g) > 0.7).to(torch.uint8).to(device),
            'robot_mask_valid': torch.ones(b, t, dtype=torch.bool).to(device)}


def timeit(fn, device, repeats: int) -> float:
    return statistics.median(timings(lambda _: fn(), device, repeats))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--config', default=str(config_path('tokenizer_cpu.yaml')))
    p.add_argument('--device', default='cuda' if torch.cuda.is_available() else 'cpu')
    p.add_argument('--threads', type=int, default=0, help='torch threads (0: torch default)')
    p.add_argument('--repeats', type=int, default=10)
    p.add_argument('--train-steps', type=int, default=10)
    args = p.parse_args()
    device = setup(args.device, args.threads)
    base = load_config(TokenizerRunConfig, args.config)
    for fusion in ('rd', 'naive_concat'):
        cfg = load_config(TokenizerRunConfig, args.config, {'model.fusion': fusion})
        print('\n'.join(bench_variant(cfg, base.train.batch_size, device, args)))


def bench_variant(cfg: TokenizerRunConfig, train_batch: int, device: torch.device, args) -> list[str]:
    model = Tokenizer(cfg.model).to(device).eval()
    res = cfg.model.resolution
    lines = [f'{cfg.model.fusion:12s} params={count_parameters(model) / 1e6:.2f}M tokens/frame context='
             f'{cfg.model.context_tokens} future={cfg.model.dynamics_tokens}']
    for b in (1, 16):
        inputs = model.prepare(fake_batch(b, 3, res, device))
        ctx = {m: v[:, :2] for m, v in inputs.items()}
        fut = {m: v[:, 2:] for m, v in inputs.items()}
        with torch.no_grad():
            enc, memory = model.encode_context(ctx)
            dyn = model.encode_dynamics(fut, memory)
            t_ec = timeit(lambda c=ctx: model.encode_context(c), device, args.repeats) / (2 * b)
            t_dc = timeit(lambda z=enc.z_q: model.decode_context(z), device, args.repeats) / (2 * b)
            t_ed = timeit(lambda f=fut, m=memory: model.encode_dynamics(f, m), device, args.repeats) / b
            t_dd = timeit(lambda i=dyn.ids, m=memory: model.decode_ids(i, m), device,
                          args.repeats) / b
        lines.append(f'  batch {b:2d} per frame: context enc {t_ec * 1e3:.2f} ms, dec {t_dc * 1e3:.2f} ms; '
                     f'future enc {t_ed * 1e3:.2f} ms, dec {t_dd * 1e3:.2f} ms')
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch = fake_batch(train_batch, 4, res, device)
    run_cfg = TokenizerRunConfig(model=cfg.model, loss=LossConfig(), train=cfg.train)

    def step():
        with autocast(device):
            inputs = model.prepare(batch)
            loss, _ = compute_loss(model, model(inputs, 2), inputs, batch, run_cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()

    t = timeit(step, device, args.train_steps)
    lines.append(f'  training: batch {train_batch} x 4 frames, {t * 1e3:.0f} ms/step -> '
                 f'{train_batch * 4 / t:.0f} images/s')
    return lines

if __name__ == '__main__':
    main()
