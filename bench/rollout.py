"""Benchmark: world-model rollout latency and the two speed-ups the design relies on, measured side by side.

    .venv/bin/python bench/rollout.py [--checkpoint runs/ar/world_model] [--repeats 10] [--device cpu|cuda]
    .venv/bin/python bench/rollout.py --checkpoint models/default/world_model --compiled both --threads 2
    .venv/bin/python bench/rollout.py --checkpoint A --against "blend=B" --threads 2 --skip-variants

--compiled both: eager vs the compiled fixed-shape decode step (rodyn_ros.model.fast_decode), batch 1 and 4
samples, interleaved repeat by repeat in this one process (ratios are what to compare on a loaded machine);
the compile (warm-up) time is printed. --compiled on / off: only that step. --skip-variants: no cache /
fusion variant rows (the quick latency run). --passes 2,4: token-by-token decoding vs P parallel passes per
frame (a checkpoint trained with parallel_decoding), batch 1 and 4 samples, interleaved; with --compiled on /
both also the compiled fixed-shape passes. --against NAME=CHECKPOINT: other checkpoints timed interleaved with
--checkpoint (4 samples x 8 frames, the node's default passes), for design comparisons.

    .venv/bin/python bench/rollout.py --checkpoint models/default/world_model --passes 2,4 --threads 2 --skip-variants

1. persistent KV cache vs re-prefilling the whole prefix for every new frame (iVideoGPT) vs no cache at all;
2. RD tokens (one fused grid per frame) vs naive concat (a grid per modality: 3x the tokens);
3. p50 / p95 latency of one 8-frame 64x64 rollout of the default model, batch 1 (plus 4 samples batched).
Without --checkpoint the default configs are built with random weights (latency does not depend on the
weights); with it, the trained model is timed and the variants are derived from its configs.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import interleaved, setup, timings  # noqa: E402

from rodyn_ros.config import load_config  # noqa: E402
from rodyn_ros.model import fast_decode  # noqa: E402
from rodyn_ros.model.checkpoint_kinds import load_world_model  # noqa: E402
from rodyn_ros.model.tokenizer import Tokenizer, count_parameters  # noqa: E402
from rodyn_ros.model.transformer import WorldTransformer  # noqa: E402
from rodyn_ros.model.world_model import RolloutSession, WorldModel  # noqa: E402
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
    wcfg.context_vocab, wcfg.dynamics_vocab = tcfg.context_codebook, tcfg.dynamics_vocab
    wcfg.code_tokens, wcfg.code_vocab = tcfg.code_tokens, tcfg.code_vocab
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


def compare_compiled(wm: WorldModel, which: str, repeats: int, horizon: int = 8, mode: str | None = None) -> None:
    device = next(wm.parameters()).device
    ctx, plan = inputs(wm.tokenizer.cfg.resolution, horizon, device)
    modes = {'off': [False], 'on': [True], 'both': [False, True]}[which]
    for samples in (1, 4):
        if True in modes:
            t = time.perf_counter()
            fast_decode.warm_up(wm, samples, compile_options={'mode': mode} if mode else None)
            dec = fast_decode.get_decoder(wm)
            print(f'  compile / warm-up for {samples} sample(s): {time.perf_counter() - t:.1f} s'
                  + (f' -- FAILED, eager fallback: {dec.failed}' if dec.failed else ''))

        def one(compiled, samples=samples):
            def fn(r):   # WorldModel.rollout with the decode step chosen per session
                return RolloutSession(wm, ctx, samples, 1.0, 100, max(r, 0), 'persistent', compiled).step(plan)
            return fn
        fns = {('compiled' if c else 'eager'): one(c) for c in modes}
        res = interleaved(fns, device, repeats)
        for k, ts in res.items():
            print(f'  {horizon}-frame rollout, {samples} sample(s), {k:8s}: {fmt(ts)}')
        if len(res) == 2:
            e, c = statistics.median(res['eager']), statistics.median(res['compiled'])
            same = torch.equal(fns['eager'](0).tokens, fns['compiled'](0).tokens)
            print(f'  {samples} sample(s): compiled speed-up {e / c:.2f}x (p50), tokens identical (seed 0): {same}')


def compare_passes(wm: WorldModel, passes: list[int], repeats: int, horizon: int = 8, compiled: bool = False
                   ) -> None:
    """Token-by-token (eager) vs P-pass parallel decoding (eager, and with `compiled` also the compiled
    fixed-shape passes), interleaved, and how many sequential transformer calls each makes per rollout."""
    device = next(wm.parameters()).device
    ctx, plan = inputs(wm.tokenizer.cfg.resolution, horizon, device)
    nd = wm.transformer.cfg.dynamics_tokens
    for samples in (1, 4):
        fns = {'token by token': lambda r, s=samples: wm.rollout(ctx, plan, n_samples=s, top_k=100, seed=max(r, 0))}
        for p in passes:
            fns[f'{p} passes'] = (lambda r, s=samples, p=p: RolloutSession(
                wm, ctx, s, 1.0, 100, max(r, 0), 'persistent', False, passes=p).step(plan))
            if compiled:
                t = time.perf_counter()
                fast_decode.warm_up(wm, samples, passes=p)
                print(f'  compile / warm-up of the {p}-pass decoding, {samples} sample(s): '
                      f'{time.perf_counter() - t:.1f} s')
                fns[f'{p} passes, compiled'] = (lambda r, s=samples, p=p: RolloutSession(
                    wm, ctx, s, 1.0, 100, max(r, 0), 'persistent', True, passes=p).step(plan))
        res = interleaved(fns, device, repeats)
        base = statistics.median(res['token by token'])
        for k, ts in res.items():
            calls = horizon * (nd + 1) if k == 'token by token' else horizon * int(k.split()[0])
            print(f'  {horizon}-frame rollout, {samples} sample(s), {k:24s}: {fmt(ts)}  '
                  f'({calls} sequential transformer calls, {base / statistics.median(ts):.2f}x)')


def fmt(ts: list[float]) -> str:
    return f'p50 {statistics.median(ts) * 1e3:7.1f} ms  p95 {np.percentile(ts, 95) * 1e3:7.1f} ms'


def compare_checkpoints(models: dict[str, WorldModel], repeats: int, samples: int = 4, horizon: int = 8) -> None:
    """p50 / p95 of one rollout per model (the node's decode passes), interleaved call by call."""
    from rodyn_ros.serving.compat import AUTO_PASSES

    def timed(wm: WorldModel):
        ctx, plan = inputs(wm.tokenizer.cfg.resolution, horizon, next(wm.parameters()).device)
        passes = AUTO_PASSES if wm.transformer.cfg.parallel_decoding else None
        return lambda r: wm.rollout(ctx, plan, n_samples=samples, top_k=100, seed=max(r, 0), passes=passes)

    fns = {name: timed(wm) for name, wm in models.items()}
    res = interleaved(fns, next(next(iter(models.values())).parameters()).device, repeats)
    for name, ts in res.items():
        print(f'  {name}: {samples} samples x {horizon} frames: {fmt(ts)}')


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--checkpoint')
    p.add_argument('--repeats', type=int, default=10)
    p.add_argument('--device', default='cuda' if torch.cuda.is_available() else 'cpu')
    p.add_argument('--threads', type=int, default=0)
    p.add_argument('--compiled', choices=('off', 'on', 'both'), default=None,
                   help='eager vs compiled decode step at batch 1 and 4 samples (interleaved)')
    p.add_argument('--compile-mode', choices=('default', 'reduce-overhead', 'max-autotune-no-cudagraphs'),
                   help="torch.compile mode of the decode step (GPU: reduce-overhead = CUDA graphs)")
    p.add_argument('--skip-variants', action='store_true', help='skip the cache-mode and fusion rows')
    p.add_argument('--passes', help='comma-separated parallel decoding passes to compare with token-by-token '
                                    '(a checkpoint trained with parallel_decoding)')
    p.add_argument('--against', action='append', default=[], metavar='NAME=CHECKPOINT',
                   help='also time these checkpoints, interleaved with --checkpoint (4 samples x 8 frames, the '
                        "node's default passes): design comparisons such as the motion path vs the blend")
    args = p.parse_args()
    device = setup(args.device, args.threads)
    default = load_world_model(args.checkpoint, device) if args.checkpoint else build('rd', device=device)
    print(f'default model: tokenizer {count_parameters(default.tokenizer) / 1e6:.2f}M, transformer '
          f'{count_parameters(default.transformer) / 1e6:.2f}M params; tokens per frame: context '
          f'{default.tokenizer.cfg.context_tokens}, future {default.tokenizer.cfg.dynamics_tokens}')
    print(f'load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} (1/5/15 min)')
    if args.compiled and not args.passes:
        with torch.inference_mode():
            compare_compiled(default, args.compiled, args.repeats, mode=args.compile_mode)
        print(f'load after: {os.getloadavg()[0]:.2f}')
    if args.passes:
        with torch.inference_mode():
            compare_passes(default, [int(v) for v in args.passes.split(',')], args.repeats,
                           compiled=args.compiled in ('on', 'both'))
        print(f'load after: {os.getloadavg()[0]:.2f}')
    if args.against:
        with torch.inference_mode():
            compare_checkpoints({'--checkpoint': default, **{spec.split('=', 1)[0]: load_world_model(
                spec.split('=', 1)[1], device) for spec in args.against}}, args.repeats)
        print(f'load after: {os.getloadavg()[0]:.2f}')
    if args.skip_variants:
        return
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
