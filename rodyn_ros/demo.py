"""`make demo`: the data path end to end on an embedded default recording.

Writes a D435i + A1-style rosbag2 (procedural scene, real message types and topic names, some jitter and a
few dropped frames), converts it with bag2dataset, reads training windows back and saves a preview grid.
The world-model demo (player -> predictor node -> imagined streams) replaces this once the model exists.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from .config import load_config
from .data.bag2dataset import Bag2DatasetConfig, convert
from .data.clip_dataset import ClipDataset
from .data.clip_store import ClipStore
from .data.synthetic_bag import SyntheticSpec, write_synthetic_bag
from .paths import config_path
from .viz import frame_tile, grid, save_png


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog='rodyn-demo', description=__doc__.split('\n')[0])
    p.add_argument('--out', default='out/demo', help='output folder (replaced)')
    args = p.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)

    t = time.perf_counter()
    bag = write_synthetic_bag(out / 'demo_bag', SyntheticSpec(duration_s=10.0, with_mask=True, stamp_jitter_ms=3.0,
                                                             drop_color=[40, 41, 42, 43, 44, 45]))
    print(f'[1/3] recorded {bag} (mcap, 10 s, 640x480 @ 30 Hz, pose @ 100 Hz) in {time.perf_counter() - t:.1f} s')

    cfg = load_config(Bag2DatasetConfig, config_path('bag2dataset.yaml'))
    t = time.perf_counter()
    store_path = out / 'clips.zarr'
    (report,) = convert([bag], store_path, cfg)
    dt = time.perf_counter() - t
    print(f'[2/3] bag2dataset in {dt:.2f} s ({10.0 / dt:.1f}x real time):')
    print(report.summary())

    store = ClipStore(store_path)
    ds = ClipDataset(store_path, context_frames=2, future_frames=8, split='all')
    item = ds[0]
    rows = [frame_tile(item['rgb'][k], item['depth'][k], item['robot_mask'][k]) for k in range(0, 10, 3)]
    png = save_png(out / 'preview.png', grid(rows), scale=3)
    st = store.stats
    print(f'[3/3] {store_path}: {store.n_episodes} episode(s), {store.n_frames} frames at '
          f'{store.resolution[0]}x{store.resolution[1]}; {len(ds)} windows of 2 context + 8 future frames')
    print(f'      depth {st["depth"]["min"][0]:.3f}..{st["depth"]["max"][0]:.3f} m, '
          f'{100 * st["depth"]["valid_fraction"]:.1f}% valid; action dims {store.attrs["action_names"]}')
    print(f'      action mean {np.round(st["action"]["mean"], 3).tolist()}')
    print(f'      preview (RGB | depth | robot mask): {png}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
