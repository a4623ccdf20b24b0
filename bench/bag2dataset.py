"""Benchmark: bag2dataset throughput on 60 s of 30 Hz 640x480 rgb8 + 16UC1 depth + 100 Hz pose.

    .venv/bin/python bench/bag2dataset.py [--seconds 60] [--repeats 3] [--storage mcap] [--resolution 64]

Prints input colour frames per second and the real-time factor (recorded seconds converted per second).
The bag is generated once (synthetic_bag, realistic topic layout) and cached under out/bench/.
"""
from __future__ import annotations

import argparse
import platform
import resource
import shutil
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rodyn_ros.config import load_config  # noqa: E402
from rodyn_ros.data.bag2dataset import Bag2DatasetConfig, convert, convert_bag  # noqa: E402
from rodyn_ros.data.synthetic_bag import SyntheticSpec, write_synthetic_bag  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--seconds', type=float, default=60.0)
    p.add_argument('--repeats', type=int, default=3)
    p.add_argument('--storage', choices=['mcap', 'sqlite3'], default='mcap')
    p.add_argument('--resolution', type=int, default=64)
    p.add_argument('--cache', default='out/bench')
    args = p.parse_args()

    bag = Path(args.cache) / f'bag_{args.storage}_{args.seconds:g}s'
    if not bag.exists():
        t = time.perf_counter()
        write_synthetic_bag(bag, SyntheticSpec(duration_s=args.seconds, storage=args.storage))
        print(f'wrote {bag} in {time.perf_counter() - t:.1f} s')
    size_gb = sum(f.stat().st_size for f in bag.iterdir()) / 1e9
    cfg = load_config(Bag2DatasetConfig, overrides={'workers': 1, 'resolution': [args.resolution] * 2})
    n_color = int(round(args.seconds * 30))

    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        result = convert_bag(bag, cfg)
        times.append(time.perf_counter() - t)
    kept = result.report.frames_kept
    out = Path(args.cache) / 'bench.zarr'
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    convert([bag], out, cfg, progress=False)
    end_to_end = time.perf_counter() - t
    shutil.rmtree(out, ignore_errors=True)
    med = statistics.median(times)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f'machine: {platform.machine()} {platform.processor() or ""} cores={__import__("os").cpu_count()} '
          f'python={platform.python_version()}')
    print(f'bag: {args.seconds:g} s, {args.storage}, {size_gb:.2f} GB, {n_color} colour + {n_color} depth frames, '
          f'{int(args.seconds * 100)} poses; output {kept} frames at {args.resolution}x{args.resolution}')
    print(f'convert_bag: median {med:.2f} s over {args.repeats} (min {min(times):.2f}, max {max(times):.2f})'
          f' -> {n_color / med:.0f} input colour frames/s, {args.seconds / med:.1f}x real time')
    print(f'end to end incl. zarr write: {end_to_end:.2f} s -> {args.seconds / end_to_end:.1f}x real time')
    print(f'peak RSS: {rss:.0f} MB')


if __name__ == '__main__':
    main()
