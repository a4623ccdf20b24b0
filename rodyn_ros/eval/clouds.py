"""`rodyn eval-clouds`: does an imagined episode keep the objects where a point-cloud policy looks?

A policy trained on imagined demos (3D Diffusion Policy, `rodyn imitation`) sees back-projected depth, so the
figure that predicts its success is not an image PSNR but whether the imagined *cloud* still holds the objects.
For every episode of a split: the world model imagines the whole episode from its first T0 frames and its
recorded actions (`rodyn synthesize`: the sliding context, 60-90 frames for a Meta-World demo), both the real
and the imagined episode go through the DP3 export (workspace crop, farthest-point sampling), and each frame
is scored: the share of the real object points (the store's object mask, back-projected and cropped like the
export) and of the real robot points with an imagined cloud point within `near_m` (2 cm), per task. The real
(sampled) cloud's own coverage of those points is reported beside it: the ceiling a perfect model reaches
after the export's sampling. Everything lives under --out and a rerun with the same settings resumes (synthesize
and the exports skip what is there; `settings.json` records them, and a rerun with others is refused).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from ..cli_types import positive_int
from ..config import ConfigError
from ..model.rollout import SLIDES

NEAR_M = 0.02


def cloud_fidelity(real_dp3: str | Path, imagined_dp3: str | Path, real_store: str | Path, max_frames: int = 200,
                   near_m: float = NEAR_M, seed: int = 0) -> dict[str, Any]:
    """Imagined vs real point clouds of the same (demo, frame) pairs, imagined frames only: mean
    nearest-neighbour distance each way (m), and the share of the real *object* points (the clip store's
    object mask, back-projected and cropped as the export does) and robot points with an imagined point
    within `near_m`: the objects an imagined cloud keeps or loses. Overall and per task ('tasks')."""
    from scipy.spatial import cKDTree

    from ..data.clip_store import ClipStore
    from ..data.point_cloud import backproject_cloud, camera_pose_from_row, crop_workspace

    real = zarr.open_group(str(real_dp3), mode='r')
    imag = zarr.open_group(str(imagined_dp3), mode='r')
    store = ClipStore(real_store)
    r_eps, i_eps = real.attrs['episodes'], imag.attrs['episodes']
    r_ends, i_ends = np.asarray(real['meta/episode_ends'][:]), np.asarray(imag['meta/episode_ends'][:])
    ws = real.attrs['workspace']
    by_uid = {e['uid']: k for k, e in enumerate(r_eps)}
    store_by_uid = {e.get('uid'): k for k, e in enumerate(store.episodes)}
    pairs = []
    for k, e in enumerate(i_eps):
        src = re.sub(r'^imagined:', '', str(e.get('uid', ''))).split(':seed')[0]
        if src not in by_uid or src not in store_by_uid:
            continue
        r0 = int(r_ends[by_uid[src] - 1]) if by_uid[src] else 0
        i0 = int(i_ends[k - 1]) if k else 0
        flags = np.asarray(imag['data/imagined'][i0:int(i_ends[k])])
        pairs += [(src, t, r0 + t, i0 + t) for t in np.nonzero(flags)[0]]
    if not pairs:
        return {'frames': 0}
    rng = np.random.default_rng(seed)
    pairs = [pairs[j] for j in sorted(rng.permutation(len(pairs))[:max_frames])]
    scores: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))   # task -> figure -> values
    episodes: dict[str, dict[str, np.ndarray]] = {}
    for src, t, ri, ii in pairs:
        task = str(store.episodes[store_by_uid[src]].get('task', 'all'))
        rc, ic = real['data/point_cloud'][ri][:, :3], imag['data/point_cloud'][ii][:, :3]
        ti, tr = cKDTree(ic), cKDTree(rc)
        for key in ('all', task):
            scores[key]['real_to_imagined_m'].append(float(ti.query(rc)[0].mean()))
            scores[key]['imagined_to_real_m'].append(float(tr.query(ic)[0].mean()))
            scores[key]['frames'].append(1.0)
        if src not in episodes:
            episodes[src] = store.episode(store_by_uid[src], ['rgb', 'depth', 'intrinsics', 'camera_pose',
                                                              'object_mask', 'robot_mask'])
        ep = episodes[src]
        pos, rot = camera_pose_from_row(ep['camera_pose'][t])
        for part in ('object', 'robot'):
            depth = np.where(ep[f'{part}_mask'][t] > 0, ep['depth'][t], np.nan)
            pts = crop_workspace(backproject_cloud(depth, ep['rgb'][t], ep['intrinsics'][t], pos, rot),
                                 ws['box_min'], ws['box_max'])[:, :3]
            if len(pts):   # the imagined cloud's coverage, and the real (sampled) cloud's as the ceiling
                for key in ('all', task):
                    scores[key][f'{part}_points_kept'].append(float((ti.query(pts)[0] < near_m).mean()))
                    scores[key][f'{part}_points_kept_by_real_cloud'].append(float((tr.query(pts)[0] < near_m).mean()))

    def summary(v: dict[str, list[float]]) -> dict[str, Any]:
        out: dict[str, Any] = {k: (float(np.mean(x)) if x else None) for k, x in v.items() if k != 'frames'}
        for k in ('object_points_kept', 'robot_points_kept', 'object_points_kept_by_real_cloud',
                  'robot_points_kept_by_real_cloud'):
            out.setdefault(k, None)
        return {'frames': len(v['frames']), **out, 'near_m': near_m}

    return {**summary(scores['all']), 'tasks': {k: summary(v) for k, v in sorted(scores.items()) if k != 'all'}}


def evaluate_clouds(checkpoint: str | Path | None, data: str | Path, out: str | Path, split: str = 'val',
                    samples: int = 1, max_frames: int = 400, points: int = 512, seed: int = 0,
                    decode_passes: int | None = None, progress: bool = True, slide: str = 'imagined'
                    ) -> dict[str, Any]:
    """Synthesize the split's episodes whole, export both to DP3 clouds, score them (module docstring).
    slide: what the synthesis re-encodes at a slide (SynthConfig.slide)."""
    from ..data.point_cloud import Workspace
    from ..synth.dp3_export import export_dp3
    from ..synth.synthesize import SynthConfig, synthesize

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # A rerun resumes what is under --out, so it must be the same run: another setting would add its episodes to
    # the imagined store while the exports made before are kept.
    settings = {'checkpoint': str(checkpoint) if checkpoint else None, 'data': str(data), 'split': split,
                'samples': samples, 'points': points, 'seed': seed, 'decode_passes': decode_passes, 'slide': slide}
    recorded = out / 'settings.json'
    if recorded.is_file():
        before = json.loads(recorded.read_text())
        differ = sorted(k for k in settings if before.get(k) != settings[k])
        if differ:
            raise ValueError(f'{out} holds an eval-clouds run with other settings ({", ".join(differ)}): '
                             'choose another --out, or remove it')
    elif (out / 'imagined.zarr').exists():
        raise ValueError(f'{out} holds an imagined store of an unknown run: choose another --out, or remove it')
    else:
        recorded.write_text(json.dumps(settings, indent=2))
    imagined = out / 'imagined.zarr'
    synth = synthesize(data, checkpoint, imagined, SynthConfig(samples=samples, seed=seed, split=split,
                                                              decode_passes=decode_passes, slide=slide),
                       progress=progress)
    dp3 = {'real': out / 'dp3_real.zarr', 'imagined': out / 'dp3_imagined.zarr'}
    for key, src, origin, sp in (('real', data, 'real', split), ('imagined', imagined, 'imagined', 'all')):
        if not dp3[key].exists():
            export_dp3(src, dp3[key], points, Workspace(), origin=origin, split=sp, seed=seed, progress=progress)
    report = cloud_fidelity(dp3['real'], dp3['imagined'], data, max_frames, seed=seed)
    report.update({'checkpoint': str(checkpoint) if checkpoint else 'models/default/world_model (bundled)',
                   'checkpoint_sha256': synth['checkpoint_sha256'], 'data': str(data), 'split': split,
                   'samples': samples, 'episodes': synth['episodes'], 'slide': slide})
    (out / 'results.json').write_text(json.dumps(report, indent=2))
    (out / 'table.md').write_text(markdown(report) + '\n')
    return report


def markdown(report: dict[str, Any]) -> str:
    cm = f'{report.get("near_m", NEAR_M) * 100:.0f} cm'
    lines = [f'Imagined clouds of whole episodes ({report.get("episodes", "?")} imagined, {report["frames"]} '
             f'frames scored): share of the real points with an imagined point within {cm}; the real cloud\'s '
             'own share (after the export\'s sampling) is the ceiling.', '',
             '| task | frames | object kept | (real cloud) | robot kept | (real cloud) | real -> imagined (m) |',
             '| --- | --- | --- | --- | --- | --- | --- |']

    def f(x) -> str:
        return '-' if x is None else f'{x:.3f}'

    for name, r in [*report.get('tasks', {}).items(), ('all', report)]:
        lines.append(f'| {name} | {r["frames"]} | {f(r["object_points_kept"])} | '
                     f'{f(r["object_points_kept_by_real_cloud"])} | {f(r["robot_points_kept"])} | '
                     f'{f(r["robot_points_kept_by_real_cloud"])} | {f(r.get("real_to_imagined_m"))} |')
    return '\n'.join(lines)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn eval-clouds', description=__doc__.split('\n')[0])
    p.add_argument('--checkpoint', help='world-model checkpoint prefix (default: the bundled default)')
    p.add_argument('--data', required=True, help='clip store with camera poses and object masks (rodyn sim)')
    p.add_argument('--split', default='val', choices=['train', 'val', 'all'])
    p.add_argument('--samples', type=positive_int, default=1, help='imagined episodes per source episode')
    p.add_argument('--max-frames', type=positive_int, default=400, help='frames scored at most (evenly drawn)')
    p.add_argument('--points', type=positive_int, default=512, help='points per cloud (the DP3 export)')
    p.add_argument('--passes', type=positive_int, help='decode each frame in P parallel passes')
    p.add_argument('--slide', choices=list(SLIDES), default='imagined',
                   help='what the synthesis re-encodes at a slide (rodyn synthesize --slide; default as it: imagined)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--out', required=True, help='folder: imagined store, DP3 exports, results.json, table.md')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    try:
        report = evaluate_clouds(args.checkpoint, args.data, args.out, args.split, args.samples, args.max_frames,
                                 args.points, args.seed, args.passes, progress=not args.no_progress,
                                 slide=args.slide)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    if not report['frames']:
        print('error: no imagined frame to score (no episode of the split matched its export)', file=sys.stderr)
        return 2
    print(markdown(report))
    return 0
