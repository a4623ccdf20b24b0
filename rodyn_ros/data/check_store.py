"""`rodyn check-store PATH`: a clip store's health (metadata, every committed chunk), without changing it."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from .clip_store import ClipStore, ClipStoreError, DamagedStoreError


def check_store(path: str | Path) -> dict[str, Any]:
    """Open `path` read-only through the validating reader and decode every committed chunk of every array.

    Returns {'store', 'ok', 'error' (metadata refused, or None), 'episodes', 'frames', 'keys',
    'damaged': [messages], 'uncommitted_rows': {key: rows past the last committed episode}}."""
    path = Path(path)
    report: dict[str, Any] = {'store': str(path), 'ok': False, 'error': None, 'episodes': 0, 'frames': 0,
                              'keys': [], 'damaged': [], 'uncommitted_rows': {}}
    try:
        store = ClipStore(path, mode='r')
    except ClipStoreError as exc:
        report['error'] = str(exc)
        return report
    report.update(episodes=store.n_episodes, frames=store.n_frames, keys=store.keys)
    ends = store.episode_ends
    for key in store.keys:
        arr = store.data[key]
        extra = arr.zarr.shape[0] - store.n_frames
        if extra:
            report['uncommitted_rows'][key] = int(extra)
        step = int(arr.chunks[0])
        for start in range(0, store.n_frames, step):
            stop = min(store.n_frames, start + step)
            try:
                arr[start:stop]
            except DamagedStoreError as exc:
                first = int(np.searchsorted(ends, start, side='right'))
                last = int(np.searchsorted(ends, stop - 1, side='right'))
                eps = f'episode {first}' if first == last else f'episodes {first}..{last}'
                report['damaged'].append(f'{key}: frames {exc.start}..{exc.stop - 1} ({eps}): {exc.why}')
    report['ok'] = not report['damaged']
    return report


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn check-store', description=__doc__.split('\n')[0])
    p.add_argument('path', help='clip store to check (nothing is written)')
    return p


def run(args: argparse.Namespace) -> int:
    """Exit 0: healthy; 1: damaged (each problem listed); 2: not a clip store at all."""
    path = Path(args.path)
    if not (path / '.zgroup').is_file():
        print(f'error: {path} is not a clip store (no zarr group there)', file=sys.stderr)
        return 2
    r = check_store(path)
    if r['error']:
        print(f'DAMAGED: {r["error"]}')
        return 1
    print(f'{path}: {r["episodes"]} episode(s), {r["frames"]} frame(s), {len(r["keys"])} array(s)')
    for key, rows in sorted(r['uncommitted_rows'].items()):
        print(f'  note: data/{key} has {rows} row(s) past the last committed episode (an interrupted or running '
              'append; readers ignore them, the next writer drops them)')
    for line in r['damaged']:
        print(f'  DAMAGED: {line}')
    print(f'{path}: ' + ('OK' if r['ok'] else f'DAMAGED ({len(r["damaged"])} unreadable chunk(s))'))
    return 0 if r['ok'] else 1
