"""A/B timing of a whole conversion (convert_bag + the store commit) in another source tree.

    .venv/bin/python bench/ab_bag2dataset.py /path/to/tree [--bag out/bench/bag_mcap_20s]

Run it alternately for two trees (old, new, old, new) so both see the same load; the bag is the one
bench/bag2dataset.py generates and caches (`--seconds 20` gives out/bench/bag_mcap_20s). Prints the times of
3 conversions into a fresh store and their median.
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('tree')
    p.add_argument('--bag', default='out/bench/bag_mcap_20s')
    p.add_argument('--repeats', type=int, default=3)
    args = p.parse_args()
    bag = Path(args.bag).resolve()
    sys.path.insert(0, str(Path(args.tree).resolve()))
    import rodyn_ros
    from rodyn_ros.config import load_config
    from rodyn_ros.data.bag2dataset import Bag2DatasetConfig, convert

    if not rodyn_ros.__file__.startswith(str(Path(args.tree).resolve())):
        raise SystemExit(f'imported {rodyn_ros.__file__}, not the tree {args.tree}')
    cfg = load_config(Bag2DatasetConfig, overrides={'workers': 1, 'resolution': [64, 64]})
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            out = Path(tmp) / f'ab_{i}.zarr'
            t = time.perf_counter()
            convert([bag], out, cfg, progress=False)
            times.append(time.perf_counter() - t)
            shutil.rmtree(out, ignore_errors=True)
    print(f'{args.tree}: ' + ', '.join(f'{x:.2f}' for x in times) + f' s; median {statistics.median(times):.2f} s')


if __name__ == '__main__':
    main()
