"""Benchmark: `rodyn synthesize` throughput, imagined frames per second at 64x64, end to end (context encoding,
the stepwise rollout with its window slides, decoding, and the clip-store commits), per batch size.

    .venv/bin/python bench/synthesize.py [--checkpoint models/default/world_model] [--batch 1 8 32]
        [--samples 4] [--episodes 0-11] [--threads 2] [--device cpu|cuda] [--compiled] [--decode-passes P]

Each batch size imagines the same rows (--episodes x --samples of samples/metaworld_64.zarr) into a fresh
temporary store; frames/s counts imagined frames only (not the real context frames, not padding). Target
on the 2-core CPU: >= 50 frames/s batched. Smoke run (~10 s): --episodes 0 --samples 2 --batch 2.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import setup  # noqa: E402

from rodyn_ros.synth.synthesize import SynthConfig, parse_episodes, synthesize  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--checkpoint', default=str(REPO / 'models/default/world_model'))
    p.add_argument('--data', default=str(REPO / 'samples/metaworld_64.zarr'))
    p.add_argument('--batch', type=int, nargs='+', default=[1, 8, 32])
    p.add_argument('--samples', type=int, default=4)
    p.add_argument('--episodes', default='0-11')
    p.add_argument('--threads', type=int, default=0)
    p.add_argument('--device', default='cpu')
    p.add_argument('--compiled', action='store_true')
    p.add_argument('--decode-passes', type=int, help='parallel decoding passes per frame (default: token by token)')
    args = p.parse_args()
    dev = setup(args.device, args.threads)
    episodes = parse_episodes(args.episodes)
    print(f'checkpoint={args.checkpoint} data={args.data} episodes={args.episodes} samples={args.samples}')
    print('| batch | rows | imagined frames | seconds | frames/s |')
    print('| --- | --- | --- | --- | --- |')
    for b in args.batch:
        with tempfile.TemporaryDirectory() as tmp:
            cfg = SynthConfig(samples=args.samples, batch=b, episodes=episodes, compiled=args.compiled,
                              decode_passes=args.decode_passes)
            s = synthesize(args.data, args.checkpoint, Path(tmp) / 'imagined.zarr', cfg, str(dev), progress=False)
        if dev.type == 'cuda':
            torch.cuda.synchronize()
        print(f'| {b} | {s["new_episodes"]} | {s["new_frames"]} | {s["seconds"]:.1f} | '
              f'{s["new_frames"] / s["seconds"]:.1f} |', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
