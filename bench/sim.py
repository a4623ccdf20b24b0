"""Benchmark: `rodyn sim` generation speed (dataset frames per second) at 64x64 and 256x256.

    .venv/bin/python bench/sim.py [--episodes 2] [--workers 1 2]

Each frame is three renders (RGB, depth, segmentation) plus `stride` control steps of physics and the
scripted policy. Episodes of the four default tasks; timing includes process start-up of the workers.
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rodyn_ros.config import load_config  # noqa: E402
from rodyn_ros.paths import config_path  # noqa: E402
from rodyn_ros.sim.cli import generate  # noqa: E402
from rodyn_ros.sim.record import SimConfig  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--episodes', type=int, default=2, help='training episodes per task')
    p.add_argument('--workers', type=int, nargs='+', default=[1, 2])
    p.add_argument('--resolutions', type=int, nargs='+', default=[64, 256])
    args = p.parse_args()
    print(f'machine: {platform.machine()} cores={os.cpu_count()} python={platform.python_version()} '
          f'MUJOCO_GL={os.environ.get("MUJOCO_GL", "egl")}')
    for res in args.resolutions:
        for workers in args.workers:
            cfg = load_config(SimConfig, config_path('sim.yaml'), {'resolution': res, 'workers': workers,
                                                                   'episodes': args.episodes, 'val_episodes': 0})
            tmp = Path(tempfile.mkdtemp())
            try:
                s = generate(cfg, tmp / 'bench.zarr', progress=False)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
            fps = s['new_frames'] / s['seconds']
            print(f'{res}x{res} workers={workers}: {s["episodes"]} episodes, {s["new_frames"]} frames in '
                  f'{s["seconds"]:.1f} s -> {fps:.1f} frames/s ({fps * cfg.stride:.0f} control steps/s)')


if __name__ == '__main__':
    main()
