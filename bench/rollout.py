"""Benchmark: world-model rollout latency and the two speed-ups the design relies on, measured side by side.

    .venv/bin/python bench/rollout.py [--checkpoint runs/ar/world_model] [--repeats 10] [--device cpu|cuda]

1. persistent KV cache vs re-prefilling the whole prefix for every new frame (iVideoGPT) vs no cache at all;
2. RD tokens (one fused grid per frame) vs naive concat (a grid per modality: 3x the tokens);
3. p50 / p95 latency of one 8-frame 64x64 rollout of the default model, batch 1 (plus 4 samples batched).
Without --checkpoint the default configs are built with random weights (latency does not depend on the
weights); with it, the trained model is timed and the variants are derived from its configs.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import setup, timings  # noqa: E402

from rodyn_ros.config import load_config  # noqa: E402
from rodyn_ros.model.checkpoint_kinds import load_world_model  # noqa: E402
from rodyn_ros.model.tokenizer import Tokenizer, count_parameters  # noqa: E402
from rodyn_ros.model.transformer import WorldTransformer  # noqa: E402
from rodyn_ros.model.world_model import WorldModel  # noqa: E402
from rodyn_ros.paths import config_path  # noqa: E402
from rodyn_ros.train.ar import ARRunConfig  # noqa: E402
from rodyn_ros.train.reconstruction import TokenizerRunConfig  # noqa: E402


def build(fusion: str, patch: int | None = None, device='cpu') -> WorldModel:
    overrides = {'model.fusion': fusion}
    if patch:
        overrides['model.patch'] = patch
    tcfg = load_config(TokenizerRunConfig, config_path('tokenizer_cpu.yaml'), overrides).model
    wcfg = load_config(ARRunConfig, config_path('world_model_cpu.yaml')).model
    wcfg.context_tokens, wcfg.dynamics_tokens = tcfg.context_tokens, tcfg.dynamics_tokens
    wcfg.context_vocab, wcfg.dynamics_vocab = tcfg.context_codebook, tcfg.dynamics_codebook
    torch.manual_seed(0)
    return WorldModel(Tokenizer(tcfg), WorldTransformer(wcfg)).to(device).eval()


def inputs(res: int, horizon: int, device):
    g = torch.Generator().manual_seed(0)
    ctx = {'rgb': torch.randint(0, 255, (1, 2, res, res, 3), dtype=torch.uint8, generator=g),
           'depth': torch.rand(1, 2, res, res, generator=g) + 0.5,
           'robot_mask': (torch.rand(1, 2, res, res, generator=g) > 0.8).to(torch.uint8),
           'robot_mask_valid': torch.ones(1, 2, dtype=torch.bool),
           'ee_pose': torch.rand(1, 2, 7, generator=g), 'gripper': torch.rand(1, 2, generator=g)}
    return {k: v.to(device) for k, v in ctx.items()}, torch.rand(1, horizon, 8, generator=g).to(device)


def time_rollout(wm: WorldModel, mode: str, repeats: int, samples: int = 1, horizon: int = 8) -> list[float]:
    device = next(wm.parameters()).device
    ctx, plan = inputs(wm.tokenizer.cfg.resolution, horizon, device)
    return timings(lambda r: wm.rollout(ctx, plan, n_samples=samples, top_k=100, seed=max(r, 0),
                                         cache_mode=mode), device, repeats)


def fmt(ts: list[float]) -> str:
    return f'p50 {statistics.median(ts) * 1e3:7.1f} ms  p95 {np.percentile(ts, 95) * 1e3:7.1f} ms'


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--checkpoint')
    p.add_argument('--repeats', type=int, default=10)
    p.add_argument('--device', default='cuda' if torch.cuda.is_available() else 'cpu')
    p.add_argument('--threads', type=int, default=0)
    args = p.parse_args()
    device = setup(args.device, args.threads)
    default = load_world_model(args.checkpoint, device) if args.checkpoint else build('rd', device=device)
    print(f'default model: tokenizer {count_parameters(default.tokenizer) / 1e6:.2f}M, transformer '
          f'{count_parameters(default.transformer) / 1e6:.2f}M params; tokens per frame: context '
          f'{default.tokenizer.cfg.context_tokens}, future {default.tokenizer.cfg.dynamics_tokens}')
    with torch.inference_mode():
        res = {m: time_rollout(default, m, args.repeats if m != 'none' else max(2, args.repeats // 4))
               for m in ('persistent', 'reprefill', 'none')}
        for m, ts in res.items():
            print(f'  8-frame rollout, batch 1, {m:10s}: {fmt(ts)}')
        med = {m: statistics.median(ts) for m, ts in res.items()}
        print(f'  persistent KV cache speed-up: {med["reprefill"] / med["persistent"]:.2f}x vs re-prefill per frame, '
              f'{med["none"] / med["persistent"]:.2f}x vs no cache')
        s4 = time_rollout(default, 'persistent', args.repeats, samples=4)
        print(f'  8-frame rollout, 4 samples batched, persistent: {fmt(s4)}')
        for label, patch in (('8x8 context tokens', None), ('16x16 context tokens (patch 4)', 4)):
            rd, naive = build('rd', patch, device), build('naive_concat', patch, device)
            t_rd = time_rollout(rd, 'persistent', args.repeats)
            t_nv = time_rollout(naive, 'persistent', max(2, args.repeats // 2))
            t_rp = time_rollout(rd, 'reprefill', args.repeats)
            print(f'  {label}: rd {fmt(t_rd)} | naive concat {fmt(t_nv)} -> rd speed-up '
                  f'{statistics.median(t_nv) / statistics.median(t_rd):.2f}x; KV cache vs re-prefill '
                  f'{statistics.median(t_rp) / statistics.median(t_rd):.2f}x')


if __name__ == '__main__':
    main()
