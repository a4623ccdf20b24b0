"""A/B timing of one world-model rollout in another source tree (e.g. a `git worktree` of an older commit).

    .venv/bin/python bench/ab_rollout.py /path/to/tree [THREADS] [--checkpoint models/default/world_model]

Run it alternately for the two trees (old, new, old, new) so both see the same machine load; it prints the
median of 8 rollouts (8 frames, 64x64, top-k 100) for 1 and 4 samples. Works with trees from before the
checkpoint loaders moved to `rodyn_ros.model.checkpoint_kinds`.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

DEFAULT = str(Path(__file__).resolve().parents[1] / 'models' / 'default' / 'world_model')


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('tree', help='source tree whose rodyn_ros is timed')
    p.add_argument('threads', type=int, nargs='?', default=2)
    p.add_argument('--checkpoint', default=DEFAULT)
    args = p.parse_args()
    sys.path.insert(0, str(Path(args.tree).resolve()))
    import torch

    import rodyn_ros
    try:
        from rodyn_ros.model.checkpoint_kinds import load_world_model
    except ImportError:   # trees from before the structure refactor
        from rodyn_ros.train.world_model import load_world_model
    if not rodyn_ros.__file__.startswith(str(Path(args.tree).resolve())):
        raise SystemExit(f'imported {rodyn_ros.__file__}, not the tree {args.tree}')
    torch.set_num_threads(args.threads)
    wm = load_world_model(args.checkpoint)
    g = torch.Generator().manual_seed(0)
    ctx = {'rgb': torch.randint(0, 255, (1, 2, 64, 64, 3), dtype=torch.uint8, generator=g),
           'depth': torch.rand(1, 2, 64, 64, generator=g) + 0.5, 'robot_mask': torch.zeros(1, 2, 64, 64),
           'robot_mask_valid': torch.ones(1, 2, dtype=torch.bool), 'ee_pose': torch.zeros(1, 2, 7),
           'gripper': torch.zeros(1, 2)}
    ctx['ee_pose'][..., 6] = 1
    plan = torch.zeros(1, 8, 8)
    plan[..., 6] = 1
    out = {}
    with torch.inference_mode():
        for n in (1, 4):
            wm.rollout(ctx, plan, n_samples=n, top_k=100, seed=0)      # warm-up
            times = []
            for r in range(8):
                t = time.perf_counter()
                wm.rollout(ctx, plan, n_samples=n, top_k=100, seed=r)
                times.append(time.perf_counter() - t)
            out[n] = statistics.median(times) * 1e3
    print(f'{args.tree}: rollout p50 {out[1]:.1f} ms (1 sample), {out[4]:.1f} ms (4 samples), '
          f'{args.threads} threads')


if __name__ == '__main__':
    main()
