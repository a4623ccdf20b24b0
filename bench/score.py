"""Benchmark: scoring K candidate plans (`WorldModel.score`: rewards and robot masks only) beside the full
rollout of the same K plans and the node's 4-sample rollout, interleaved call by call in one process.

    .venv/bin/python bench/score.py --checkpoint models/default/world_model --threads 2 [--plans 16] [--repeats 10]

Rows: score(K plans x 1 sample x H frames); the same K x 1 futures with colour and depth decoded (one session,
per-sample plans); one plan x 4 samples (what the predictor serves). Parallel decoding with the checkpoint's
pass count when it was trained with it (--passes overrides; 0 = token by token). Prints p50 / p95 in ms and
the machine line; results go to bench/RESULTS.md with the CPU model.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import interleaved, setup  # noqa: E402
from rollout import inputs  # noqa: E402

from rodyn_ros.model.checkpoint_kinds import load_world_model  # noqa: E402
from rodyn_ros.serving.compat import AUTO_PASSES  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--checkpoint', default='models/default/world_model')
    p.add_argument('--plans', type=int, default=16)
    p.add_argument('--horizon', type=int, default=8)
    p.add_argument('--repeats', type=int, default=10)
    p.add_argument('--passes', type=int, help='parallel passes per frame (default: the node default; 0: token by '
                                              'token)')
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--device', default='cpu')
    args = p.parse_args()
    dev = setup(args.device, args.threads)
    wm = load_world_model(args.checkpoint, dev)
    cfg = wm.transformer.cfg
    passes = args.passes if args.passes is not None else (AUTO_PASSES if cfg.parallel_decoding else 0)
    passes = passes or None
    ctx, plan = inputs(wm.tokenizer.cfg.resolution, args.horizon, dev)
    g = torch.Generator().manual_seed(1)
    plans = plan.repeat(args.plans, 1, 1) + 0.02 * torch.randn(args.plans, args.horizon, 8, generator=g).to(dev)
    k = args.plans
    fns = {
        f'score: {k} plans x 1 sample (rewards + masks)':
            lambda r: wm.score(ctx, plans, seed=max(r, 0), top_k=100, passes=passes),
        f'full rollout: {k} plans x 1 sample (rgb + depth + mask)':
            lambda r: wm.start(ctx, k, seed=max(r, 0), top_k=100, passes=passes).step(plans[None]),
        'full rollout: 1 plan x 4 samples (the node)':
            lambda r: wm.rollout(ctx, plan, n_samples=4, seed=max(r, 0), top_k=100, passes=passes),
    }
    res = interleaved(fns, dev, args.repeats)
    print(f'checkpoint {args.checkpoint}, {args.horizon} frames, passes={passes}, {args.repeats} repeats')
    print('| rollout | p50 ms | p95 ms |\n| --- | --- | --- |')
    for name, t in res.items():
        t = sorted(t)
        p95 = t[min(len(t) - 1, round(0.95 * (len(t) - 1)))]
        print(f'| {name} | {1000 * statistics.median(t):.0f} | {1000 * p95:.0f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
