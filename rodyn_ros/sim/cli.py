"""`rodyn sim`: scripted Meta-World demonstrations into a clip store (and optionally one rosbag2 per episode).

Episodes run in parallel processes; the parent alone writes the store, one committed episode at a time, and
skips episodes already in it, so an interrupted run resumes where it stopped.
"""
from __future__ import annotations

import argparse
import shutil
import signal
import sys
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..config import load_config
from ..data.actions import ACTION_DEFINITION, ACTION_NAMES
from ..data.clip_store import ClipStore, EpisodeData
from ..paths import config_path
from .record import EpisodeSpec, SimConfig, bag_name, record_episode


def episode_specs(cfg: SimConfig) -> list[EpisodeSpec]:
    specs = [EpisodeSpec(t, i, 'train') for t in cfg.tasks for i in range(cfg.episodes)]
    return specs + [EpisodeSpec(t, i, 'val') for t in cfg.tasks for i in range(cfg.val_episodes)]


def _record(spec: EpisodeSpec, cfg: SimConfig, bag_dir: str | None) -> EpisodeData:
    """Worker: record one episode; write its bag atomically (a temporary folder renamed when complete)."""
    rec = record_episode(spec, cfg, with_bag=bag_dir is not None)
    if bag_dir is not None:
        from .sim_bag import write_sim_bag

        final = Path(bag_dir) / bag_name(spec, cfg.seed)
        staging = final.with_name(f'.{final.name}.partial')   # same name inside, so the .mcap is named right
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        write_sim_bag(staging / final.name, rec.bag_samples, cfg.bag)
        shutil.rmtree(final, ignore_errors=True)
        (staging / final.name).rename(final)
        staging.rmdir()
        rec.episode.info['bag'] = str(final.resolve())
    return rec.episode


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def generate(cfg: SimConfig, out: str | Path, bag_dir: str | Path | None = None, progress: bool = True
             ) -> dict[str, Any]:
    """Record every episode of `cfg` not yet in the store at `out`; returns a summary."""
    from .scene import _import

    _import()   # fail early and clearly when the [sim] extra is missing
    if bag_dir is not None:
        Path(bag_dir).mkdir(parents=True, exist_ok=True)
    store = ClipStore.open_or_create(out, resolution=(cfg.resolution, cfg.resolution), rate_hz=cfg.rate_hz,
                                     action_names=ACTION_NAMES, action_definition=ACTION_DEFINITION,
                                     chunk_frames=cfg.chunk_frames, attrs={'converter': 'rodyn sim'})
    have = {e.get('uid') for e in store.episodes}

    def done(s: EpisodeSpec) -> bool:   # in the store, and its bag written when bags are asked for
        bag_ok = bag_dir is None or (Path(bag_dir) / bag_name(s, cfg.seed)).is_dir()
        return f'metaworld:{s.task}:{s.seed(cfg.seed)}' in have and bag_ok

    todo = [s for s in episode_specs(cfg) if not done(s)]
    t0 = time.perf_counter()
    frames = 0
    bar = tqdm(total=len(todo), desc='episodes', unit='ep', disable=not progress)
    args = (todo, [cfg] * len(todo), [None if bag_dir is None else str(bag_dir)] * len(todo))
    workers = max(1, min(cfg.workers, len(todo)))
    pool = ProcessPoolExecutor(workers, mp_context=get_context('spawn'), initializer=_ignore_sigint) \
        if workers > 1 else None
    try:
        results = pool.map(_record, *args) if pool else map(_record, *args)
        for ep in results:
            if ep.info['uid'] not in have:
                store.append_episode(ep.arrays, ep.info)
            frames += len(ep.arrays['timestamp'])
            bar.set_postfix(frames=frames)
            bar.update(1)
    finally:
        bar.close()
        if pool:
            pool.shutdown(wait=True, cancel_futures=True)
    elapsed = time.perf_counter() - t0
    return summarize(ClipStore(out), frames, elapsed)


def summarize(store: ClipStore, new_frames: int, elapsed: float) -> dict[str, Any]:
    per: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for e in store.episodes:
        if e.get('source_kind') == 'sim':
            per[(e['task'], e['split'])].append(e)
    rows = {f'{t}/{s}': {'episodes': len(es), 'solved': sum(bool(e['solved']) for e in es),
                         'mean_frames': float(np.mean([e['n_frames'] for e in es]))}
            for (t, s), es in sorted(per.items())}
    return {'store': str(store.path), 'episodes': store.n_episodes, 'frames': store.n_frames,
            'new_frames': new_frames, 'seconds': elapsed, 'per_task': rows}


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn sim', description=__doc__.split('\n')[0])
    p.add_argument('--config', help='YAML config (default: the packaged config/sim.yaml)')
    p.add_argument('--tasks', help='comma-separated Meta-World tasks, e.g. push,pick-place,hammer,drawer-open')
    p.add_argument('--episodes', type=int, help='training episodes per task')
    p.add_argument('--val-episodes', type=int, help='validation episodes per task (seeds disjoint from training)')
    p.add_argument('--out', required=True, help='clip store (.zarr); created, or appended to')
    p.add_argument('--bag', help='also write each episode as a rosbag2 (mcap) into this folder')
    p.add_argument('--resolution', type=int, help='square frame size (64 default, 256 for GPUs)')
    p.add_argument('--rate', type=float, help='frame rate in Hz; must divide the 80 Hz control rate')
    p.add_argument('--workers', type=int, help='parallel processes')
    p.add_argument('--seed', type=int, help='base seed: same seed, bit-identical episodes')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    overrides: dict[str, Any] = {}
    for key, value in (('tasks', args.tasks.split(',') if args.tasks else None), ('episodes', args.episodes),
                       ('val_episodes', args.val_episodes), ('resolution', args.resolution), ('rate_hz', args.rate),
                       ('workers', args.workers), ('seed', args.seed)):
        if value is not None:
            overrides[key] = value
    cfg = load_config(SimConfig, args.config or config_path('sim.yaml'), overrides)
    from .scene import POLICIES, SimUnavailable

    unknown = [t for t in cfg.tasks if t not in POLICIES]
    if unknown:
        print(f'error: unknown task(s) {unknown}; tasks with a scripted policy: {", ".join(POLICIES)}',
              file=sys.stderr)
        return 2
    try:
        summary = generate(cfg, args.out, args.bag, progress=not args.no_progress)
    except SimUnavailable as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        n = ClipStore(args.out).n_episodes if Path(args.out).exists() else 0
        print(f'\ninterrupted: {args.out} holds {n} complete episode(s); run the same command again to resume.',
              file=sys.stderr)
        return 130
    rate = summary['new_frames'] / max(summary['seconds'], 1e-9)
    print(f'{summary["store"]}: {summary["episodes"]} episode(s), {summary["frames"]} frames '
          f'({summary["new_frames"]} new in {summary["seconds"]:.1f} s, {rate:.1f} frames/s)')
    for key, row in summary['per_task'].items():
        print(f'  {key:28s} {row["episodes"]:4d} episodes, solved {row["solved"]:4d}, '
              f'{row["mean_frames"]:.1f} frames on average')
    return 0
