"""`rodyn sim`: scripted Meta-World demonstrations into a clip store (and optionally one rosbag2 per episode).

Episodes run in parallel processes; the parent alone writes the store, one committed episode at a time, and
skips episodes already in it, so an interrupted run resumes where it stopped. The summary reports each task's
success rate and names every episode its scripted policy did not solve; those are kept (`keep_unsolved`, the
default) or left out (`--drop-unsolved`, listed in `<store>/sim_unsolved.json` so a resumed run skips them).
"""
from __future__ import annotations

import argparse
import json
import os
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
from .record import EpisodeSpec, SimConfig, bag_name, record_episode, spec_uid

DROPPED_FILE = 'sim_unsolved.json'   # in the store folder: episodes left out by --drop-unsolved


def episode_specs(cfg: SimConfig) -> list[EpisodeSpec]:
    """Every episode of `cfg`: a demo per (task, split, index); with branch.candidates K, instead K clips per
    branch point of each such layout."""
    layouts = [(t, i, 'train') for t in cfg.tasks for i in range(cfg.episodes)]
    layouts += [(t, i, 'val') for t in cfg.tasks for i in range(cfg.val_episodes)]
    if not cfg.branch.candidates:
        return [EpisodeSpec(*x) for x in layouts]
    return [EpisodeSpec(*x, branch=(p, c)) for x in layouts for p in range(cfg.branch.points)
            for c in range(cfg.branch.candidates)]


def _record(spec: EpisodeSpec, cfg: SimConfig, bag_dir: str | None) -> EpisodeData:
    """Worker: record one episode; write its bag atomically (a temporary folder renamed when complete),
    unless the episode is unsolved and unsolved episodes are dropped."""
    final = Path(bag_dir) / bag_name(spec, cfg.seed) if bag_dir is not None else None
    staging = final.with_name(f'.{final.name}.partial') if final is not None else None  # same name inside
    if staging is not None:
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
    # the arm's description package travels inside the bag folder (bag2dataset looks there for package://)
    rec = record_episode(spec, cfg, with_bag=bag_dir is not None,
                         description_dir=staging / 'description' if staging is not None else None)
    if staging is not None and not (cfg.keep_unsolved or rec.episode.info['solved']):
        shutil.rmtree(staging, ignore_errors=True)
    elif staging is not None:
        from .sim_bag import write_sim_bag

        write_sim_bag(staging / final.name, rec.bag_samples, cfg.bag)
        (staging / 'description').rename(staging / final.name / 'description')
        shutil.rmtree(final, ignore_errors=True)
        (staging / final.name).rename(final)
        staging.rmdir()
        rec.episode.info['bag'] = str(final.resolve())
    return rec.episode


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def read_dropped(store_path: str | Path) -> list[dict[str, Any]]:
    """Infos (uid, task, split, seed, n_frames) of the episodes `--drop-unsolved` left out of a store."""
    path = Path(store_path) / DROPPED_FILE
    if not path.is_file():
        return []
    return list(json.loads(path.read_text()).get('dropped', []))


def _write_dropped(store: ClipStore, dropped: list[dict[str, Any]]) -> None:
    """Replace the store's dropped-episode list atomically, under the store's write lock."""
    with store.writing():
        path = Path(store.path) / DROPPED_FILE
        tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
        tmp.write_text(json.dumps({'what': 'episodes rodyn sim recorded but left out of this store because the '
                                           'scripted policy did not solve them (--drop-unsolved)',
                                   'dropped': dropped}, indent=1))
        os.replace(tmp, path)


def resolve_config_tasks(cfg: SimConfig) -> SimConfig:
    """`cfg` with its task selectors (`all`, `family:NAME`, `-task`) resolved to task names."""
    from dataclasses import replace

    from .scene import resolve_tasks, scripted_tasks

    return replace(cfg, tasks=resolve_tasks(cfg.tasks, scripted_tasks(), cfg.families))


def generate(cfg: SimConfig, out: str | Path, bag_dir: str | Path | None = None, progress: bool = True
             ) -> dict[str, Any]:
    """Record every episode of `cfg` not yet in the store at `out`; returns a summary (see `summarize`)."""
    from .scene import _import

    _import()   # fail early and clearly when the [sim] extra is missing
    cfg = resolve_config_tasks(cfg)
    if bag_dir is not None and cfg.branch.candidates:
        raise ValueError('--bag records demonstrations; branch clips (branch.candidates > 0) are not written as bags')
    if bag_dir is not None:
        Path(bag_dir).mkdir(parents=True, exist_ok=True)
    store = ClipStore.open_or_create(out, resolution=(cfg.resolution, cfg.resolution), rate_hz=cfg.rate_hz,
                                     action_names=ACTION_NAMES, action_definition=ACTION_DEFINITION,
                                     chunk_frames=cfg.chunk_frames, attrs={'converter': 'rodyn sim'})
    have = {e.get('uid') for e in store.episodes}
    dropped = read_dropped(out)
    dropped_uids = {d['uid'] for d in dropped} if not cfg.keep_unsolved else set()

    def done(s: EpisodeSpec) -> bool:   # in the store (or dropped), and its bag written when bags are asked for
        uid = spec_uid(s, cfg)
        if uid in dropped_uids:
            return True
        bag_ok = bag_dir is None or (Path(bag_dir) / bag_name(s, cfg.seed)).is_dir()
        return uid in have and bag_ok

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
            info = ep.info
            if not info['solved'] and not cfg.keep_unsolved:
                if info['uid'] not in dropped_uids:
                    dropped = [d for d in dropped if d['uid'] != info['uid']]
                    dropped.append({'uid': info['uid'], 'task': info['task'], 'split': info['split'],
                                    'seed': info['seed'], 'n_frames': len(ep.arrays['timestamp'])})
                    dropped_uids.add(info['uid'])
                    _write_dropped(store, dropped)
            else:
                if info['uid'] not in have:
                    store.append_new_episode(ep.arrays, info)   # another run may have committed it meanwhile
                if any(d['uid'] == info['uid'] for d in dropped):   # dropped before, kept now
                    dropped = [d for d in dropped if d['uid'] != info['uid']]
                    _write_dropped(store, dropped)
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
    """Per (task, split) of the store: episodes recorded (kept, or dropped by --drop-unsolved), solved,
    success rate, the uids of the unsolved ones and how many of those were dropped; `unsolved` lists every
    unsolved uid."""
    per: dict[tuple[str, str], list[dict]] = defaultdict(list)
    kept = set()
    for e in store.episodes:
        if e.get('source_kind') == 'sim':
            per[(e['task'], e['split'])].append({**e, 'dropped': False})
            kept.add(e['uid'])
    for d in read_dropped(store.path):
        if d['uid'] not in kept:
            per[(d['task'], d['split'])].append({**d, 'solved': False, 'dropped': True})
    rows = {}
    for (t, s), es in sorted(per.items()):
        unsolved = [e['uid'] for e in es if not e['solved']]
        rows[f'{t}/{s}'] = {'episodes': len(es), 'solved': len(es) - len(unsolved),
                            'success_rate': (len(es) - len(unsolved)) / len(es),
                            'unsolved': unsolved, 'dropped': sum(e['dropped'] for e in es),
                            'mean_frames': float(np.mean([e['n_frames'] for e in es]))}
    return {'store': str(store.path), 'episodes': store.n_episodes, 'frames': store.n_frames,
            'new_frames': new_frames, 'seconds': elapsed, 'per_task': rows,
            'unsolved': [u for r in rows.values() for u in r['unsolved']]}


def list_tasks(families: dict[str, list[str]]) -> str:
    """The `--list-tasks` text: every task with its policy and families, then each family's tasks."""
    from .scene import resolve_tasks, scripted_tasks

    tasks = scripted_tasks()
    members = {name: resolve_tasks([f'family:{name}'], tasks, families) for name in families}
    lines = [f'{len(tasks)} Meta-World tasks with a scripted policy (metaworld.policies):']
    for t, policy in tasks.items():
        fams = ','.join(f for f, ts in members.items() if t in ts)
        lines.append(f'  {t:28s} {policy:36s} {fams}')
    lines.append('families (--tasks family:NAME; selectors: TASK, all, family:NAME, -SELECTOR removes):')
    for name, ts in members.items():
        lines.append(f'  {name:12s} {len(ts):2d} tasks = {" ".join(families[name])}')
    return '\n'.join(lines)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn sim', description=__doc__.split('\n')[0])
    p.add_argument('--config', help='YAML config (default: the packaged config/sim.yaml)')
    p.add_argument('--tasks', help='comma-separated tasks or selectors: push,pick-place | all | family:train | '
                                   'all,-family:heldout (see --list-tasks)')
    p.add_argument('--list-tasks', action='store_true', help='print the available tasks and families, and exit')
    p.add_argument('--episodes', type=int, help='training episodes per task')
    p.add_argument('--val-episodes', type=int, help='validation episodes per task (seeds disjoint from training)')
    p.add_argument('--out', help='clip store (.zarr); created, or appended to')
    p.add_argument('--bag', help='also write each episode as a rosbag2 (mcap) into this folder')
    p.add_argument('--resolution', type=int, help='square frame size (64 default, 256 for GPUs)')
    p.add_argument('--rate', type=float, help='frame rate in Hz; must divide the 80 Hz control rate')
    p.add_argument('--workers', type=int, help='parallel processes')
    p.add_argument('--seed', type=int, help='base seed: same seed, bit-identical episodes')
    p.add_argument('--action-noise', type=float, metavar='STD',
                   help='Gaussian noise std on the scripted 4-D action (off-demo actions; config action_noise)')
    p.add_argument('--branches', type=int, metavar='K',
                   help='instead of demos, K random candidate plans from each branch point of every layout, each a '
                        'short clip (same-state contrasts for a scorer; config branch.*)')
    unsolved = p.add_mutually_exclusive_group()
    unsolved.add_argument('--keep-unsolved', dest='keep_unsolved', action='store_true', default=None,
                          help='keep episodes the scripted policy did not solve (the default: keep_unsolved)')
    unsolved.add_argument('--drop-unsolved', dest='keep_unsolved', action='store_false',
                          help='leave unsolved episodes out of the store (e.g. demonstrations for imitation)')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    overrides: dict[str, Any] = {}
    for key, value in (('tasks', args.tasks.split(',') if args.tasks else None), ('episodes', args.episodes),
                       ('val_episodes', args.val_episodes), ('resolution', args.resolution), ('rate_hz', args.rate),
                       ('workers', args.workers), ('seed', args.seed), ('keep_unsolved', args.keep_unsolved),
                       ('action_noise', args.action_noise), ('branch.candidates', args.branches)):
        if value is not None:
            overrides[key] = value
    cfg = load_config(SimConfig, args.config or config_path('sim.yaml'), overrides)
    from .scene import SimUnavailable

    try:
        if args.list_tasks:
            print(list_tasks(cfg.families))
            return 0
        if not args.out:
            print('error: --out is required (the clip store to write), unless --list-tasks', file=sys.stderr)
            return 2
        cfg = resolve_config_tasks(cfg)
        summary = generate(cfg, args.out, args.bag, progress=not args.no_progress)
    except (SimUnavailable, ValueError) as exc:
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
        dropped = f', {row["dropped"]} dropped' if row['dropped'] else ''
        print(f'  {key:34s} {row["episodes"]:4d} episodes, solved {row["solved"]:4d} '
              f'({100 * row["success_rate"]:3.0f}%{dropped}), {row["mean_frames"]:.1f} frames on average')
    if cfg.branch.candidates:   # a candidate plan is not meant to solve the task: no list of unsolved clips
        print(f'branch clips: {cfg.branch.candidates} candidate(s) x {cfg.branch.points} point(s) per layout, '
              f'{cfg.branch.context} + {cfg.branch.frames} frames each')
    elif summary['unsolved']:
        what = 'kept in the store' if cfg.keep_unsolved else 'left out (--drop-unsolved)'
        print(f'{len(summary["unsolved"])} episode(s) not solved by the scripted policy, {what}: '
              + ', '.join(summary['unsolved']))
    else:
        print('every episode solved by its scripted policy')
    return 0
