"""`rodyn export-dp3`: any clip store (real, imagined, or both) into 3D Diffusion Policy's zarr layout.

    data/img          uint8   (T, H, W, 3)  colour
    data/depth        float32 (T, H, W)     metres; 0 = invalid (DP3 / RealSense convention; the store's NaN)
    data/point_cloud  float32 (T, N, 6)     xyz (world / robot-base frame, metres) + rgb in [0, 1]
    data/state        float32 (T, 8)        ee_pose x, y, z, qx, qy, qz, qw + gripper (the store's)
    data/action       float32 (T, A)        mw_action (4) when the store has it, else action (8); see attrs
    data/imagined     bool    (T,)          the frame was imagined by the world model (extra; DP3 ignores it)
    meta/episode_ends int64   (E,)          exclusive end row of each episode

zarr v2, Blosc zstd level 3 with byte shuffle in chunks of 100 frames (what DP3's Meta-World generator
writes); meta holds arrays only (DP3's ReplayBuffer loads every array in meta); the root attrs say what was
exported from where. Point clouds: valid depth back-projected with the stored intrinsics and camera pose
(`camera_pose` key, or `--camera-pose` for stores without one, e.g. bag2dataset's), cropped to the workspace
box, farthest-point sampled to N (rodyn_ros.data.point_cloud); frame t of episode e uses the seed
(seed, e, t), so an export is reproducible. The output is built beside its final place and renamed.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

from ..config import ConfigError
from ..data.clip_dataset import ORIGINS, episode_origin, episode_splits, open_stores
from ..data.clip_store import ClipStoreError
from ..data.point_cloud import (
    Workspace,
    backproject_cloud,
    camera_pose_from_row,
    crop_workspace,
    farthest_point_sample,
)

log = logging.getLogger(__name__)

FORMAT = 'rodyn_dp3_export'
CHUNK_FRAMES = 100
COMPRESSOR = numcodecs.Blosc(cname='zstd', clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)
STATE_NAMES = ['x', 'y', 'z', 'qx', 'qy', 'qz', 'qw', 'gripper']
ACTION_KEYS = ('auto', 'mw_action', 'action')


def resolve_action_key(keys: list[str], action_key: str) -> str:
    if action_key not in ACTION_KEYS:
        raise ConfigError(f'action key must be one of {ACTION_KEYS}, got {action_key!r}')
    if action_key == 'auto':
        return 'mw_action' if 'mw_action' in keys else 'action'
    if action_key not in keys:
        raise ClipStoreError(f'the store has no {action_key!r} key (it has {keys})')
    return action_key


def frame_clouds(rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, camera_pose: np.ndarray,
                 workspace: Workspace, n_points: int, seed: int, episode: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, N, 6) clouds of one episode and (T,) counts of points inside the workspace before sampling."""
    out = np.empty((len(rgb), n_points, 6), np.float32)
    counts = np.empty(len(rgb), np.int64)
    for t in range(len(rgb)):
        pos, rot = camera_pose_from_row(camera_pose[t])
        cloud = crop_workspace(backproject_cloud(depth[t], rgb[t], intrinsics[t], pos, rot),
                               workspace.box_min, workspace.box_max)
        counts[t] = len(cloud)
        out[t] = farthest_point_sample(cloud, n_points, np.random.default_rng([seed, episode, t]))
    return out, counts


def imagined_flags(info: dict[str, Any], n: int) -> np.ndarray:
    """Per-frame imagined flags from an episode's info (when the per-frame key is not readable, e.g. a real
    and an imagined store read together): an imagined episode's frames after its real context frames."""
    flags = np.zeros(n, bool)
    if episode_origin(info) == 'imagined':
        flags[int(info.get('provenance', {}).get('real_context_frames', 0)):] = True
    return flags


def _new_array(group: zarr.Group, name: str, frame_shape: tuple, dtype: str) -> zarr.Array:
    return group.zeros(name, shape=(0, *frame_shape), chunks=(CHUNK_FRAMES, *frame_shape), dtype=dtype,
                       compressor=COMPRESSOR)


def is_dp3_export(path: Path) -> bool:
    """True for a folder `export_dp3` wrote (a zarr group whose attributes carry its format tag)."""
    attrs = path / '.zattrs'
    if not (path.is_dir() and (path / '.zgroup').is_file() and attrs.is_file()):
        return False
    try:
        return json.loads(attrs.read_text()).get('format') == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def export_dp3(data: str | Path, out: str | Path, n_points: int = 512, workspace: Workspace | None = None,
               origin: str = 'all', split: str = 'all', val_fraction: float = 0.1, action_key: str = 'auto',
               camera_pose: np.ndarray | None = None, seed: int = 0, overwrite: bool = False,
               progress: bool = True) -> dict[str, Any]:
    """Write the DP3 zarr of the chosen episodes (module docstring); returns a summary."""
    from tqdm import tqdm

    ws = workspace or Workspace()
    if n_points < 1:
        raise ConfigError(f'points must be >= 1, got {n_points}')
    if origin not in ORIGINS:
        raise ConfigError(f'imagined must be one of {ORIGINS}, got {origin!r}')
    store = open_stores(data)
    keys = list(store.keys)
    act_key = resolve_action_key(keys, action_key)
    fixed_pose = None
    if camera_pose is not None:
        fixed_pose = np.asarray(camera_pose, np.float64).ravel()
        camera_pose_from_row(fixed_pose)   # validates
        if 'camera_pose' in keys:
            log.warning('--camera-pose given: it replaces the store\'s per-frame camera_pose')
    elif 'camera_pose' not in keys:
        raise ClipStoreError(f'{data} has no camera_pose (bag2dataset stores have none): pass --camera-pose '
                             'X Y Z QX QY QZ QW, the camera-to-base transform of the colour optical frame '
                             '(your hand-eye calibration)')
    chosen = [i for i in episode_splits(store, val_fraction)[split]
              if origin == 'all' or episode_origin(store.episodes[i]) == origin]
    if not chosen:
        raise ClipStoreError(f'{data}: no {origin} episode in split {split!r} to export')
    out = Path(out)
    sources = [Path(p).resolve() for p in getattr(store, 'paths', [store.path])]
    if out.resolve() in sources:
        raise ClipStoreError(f'{out} is the source store: the export would replace its own input')
    if out.exists() and not overwrite:
        raise ClipStoreError(f'{out} already exists (pass --overwrite to replace it)')
    if out.exists() and not is_dp3_export(out):   # --overwrite replaces an earlier export, nothing else
        raise ClipStoreError(f'{out} exists and is not a DP3 store this command wrote: not replaced, even with '
                             '--overwrite (remove it yourself or choose another --out)')
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f'.{out.name}.exporting-{os.getpid()}-{uuid.uuid4().hex[:8]}'
    w, h = store.resolution
    act_dim = int(store.data[act_key].shape[1])
    read = ['rgb', 'depth', 'intrinsics', 'ee_pose', 'gripper', act_key]
    read += ['camera_pose'] if fixed_pose is None else []
    read += ['imagined'] if 'imagined' in keys else []
    total = sum(store.episode_slice(i).stop - store.episode_slice(i).start for i in chosen)
    bar = tqdm(total=total, desc='frames', unit='frame', disable=not progress)
    t_start = time.perf_counter()
    counts_all, episodes_info = [], []
    try:
        root = zarr.open_group(str(tmp), mode='w')
        dgrp, mgrp = root.create_group('data'), root.create_group('meta')
        arrs = {'img': _new_array(dgrp, 'img', (h, w, 3), 'uint8'),
                'depth': _new_array(dgrp, 'depth', (h, w), 'float32'),
                'point_cloud': _new_array(dgrp, 'point_cloud', (n_points, 6), 'float32'),
                'state': _new_array(dgrp, 'state', (len(STATE_NAMES),), 'float32'),
                'action': _new_array(dgrp, 'action', (act_dim,), 'float32'),
                'imagined': _new_array(dgrp, 'imagined', (), 'bool')}
        ends = []
        for i in chosen:
            ep = store.episode(i, read)
            n = len(ep['rgb'])
            pose = ep['camera_pose'] if fixed_pose is None else np.tile(fixed_pose, (n, 1))
            clouds, counts = frame_clouds(ep['rgb'], ep['depth'], ep['intrinsics'], pose, ws, n_points, seed, i)
            depth = np.nan_to_num(ep['depth'].astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
            depth[depth < 0] = 0.0
            arrs['img'].append(ep['rgb'].astype(np.uint8))
            arrs['depth'].append(depth)
            arrs['point_cloud'].append(clouds)
            arrs['state'].append(np.concatenate([ep['ee_pose'], ep['gripper'][:, None]], axis=1).astype(np.float32))
            arrs['action'].append(ep[act_key].astype(np.float32))
            arrs['imagined'].append(ep['imagined'].astype(bool) if 'imagined' in ep
                                    else imagined_flags(store.episodes[i], n))
            ends.append((ends[-1] if ends else 0) + n)
            counts_all.append(counts)
            info = store.episodes[i]
            episodes_info.append({'source_episode': i, 'uid': info.get('uid'), 'task': info.get('task'),
                                  'split': info.get('split'), 'imagined': episode_origin(info) == 'imagined',
                                  'n_frames': n, 'points_in_workspace_min': int(counts.min())})
            bar.update(n)
        mgrp.array('episode_ends', np.asarray(ends, np.int64), chunks=(max(1, len(ends)),), dtype='int64',
                   compressor=None)
        counts_cat = np.concatenate(counts_all)
        root.attrs.put({
            'format': FORMAT, 'source': [str(p) for p in getattr(store, 'paths', [store.path])],
            'imagined': origin, 'split': split, 'points': n_points,
            'workspace': {'box_min': ws.box_min, 'box_max': ws.box_max},
            'camera_pose': 'store camera_pose' if fixed_pose is None else fixed_pose.tolist(),
            'state_names': STATE_NAMES, 'action_key': act_key,
            'action_names': (['dx', 'dy', 'dz', 'grip'] if act_key == 'mw_action'
                             else list(store.attrs.get('action_names', []))),
            'action_definition': ('mean Meta-World action applied between frame t and t+1 (zero on the last frame)'
                                  if act_key == 'mw_action' else store.attrs.get('action_definition')),
            'rate_hz': store.attrs.get('rate_hz'), 'resolution': [w, h], 'seed': seed,
            'depth': 'float32 metres, 0 = invalid',
            'point_cloud': 'float32 (T, N, 6): x, y, z (m, world / robot-base frame), r, g, b in [0, 1]; '
                           'farthest-point sampled after the workspace crop, padded by repeating points when '
                           'fewer lie inside',
            'points_in_workspace': {'min': int(counts_cat.min()), 'median': float(np.median(counts_cat)),
                                    'max': int(counts_cat.max()),
                                    'frames_padded': int(np.sum(counts_cat < n_points))},
            'episodes': episodes_info,
        })
        if out.exists():
            shutil.rmtree(out)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        bar.close()
    return {'out': str(out), 'episodes': len(chosen), 'frames': int(ends[-1]), 'action_key': act_key,
            'points_in_workspace_median': float(np.median(counts_cat)),
            'frames_padded': int(np.sum(counts_cat < n_points)), 'seconds': time.perf_counter() - t_start}


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn export-dp3', description=__doc__.split('\n')[0])
    p.add_argument('--data', required=True, help='clip store(s): a path, a,b or a glob (real and/or imagined)')
    p.add_argument('--out', required=True, help='DP3 zarr to write (e.g. dp3.zarr)')
    p.add_argument('--points', type=int, default=512, help='points per cloud after farthest-point sampling')
    p.add_argument('--workspace', type=float, nargs='+', metavar='V',
                   help='crop box X_MIN Y_MIN Z_MIN X_MAX Y_MAX Z_MAX (metres, world / base frame; default: the '
                        'Meta-World table, rodyn_ros.data.point_cloud.Workspace)')
    p.add_argument('--imagined', default='all', choices=list(ORIGINS),
                   help='which episodes: real, imagined (rodyn synthesize) or all')
    p.add_argument('--split', default='all', choices=['train', 'val', 'all'])
    p.add_argument('--action-key', default='auto', choices=list(ACTION_KEYS),
                   help='auto: mw_action (Meta-World 4-D) when the store has it, else action (EE pose + gripper)')
    p.add_argument('--camera-pose', type=float, nargs='+', metavar='V',
                   help='X Y Z QX QY QZ QW: camera-to-base pose of the colour optical frame (x right, y down, '
                        'z forward), for stores without camera_pose (bag2dataset); overrides the store\'s')
    p.add_argument('--seed', type=int, default=0, help='farthest-point sampling seed')
    p.add_argument('--overwrite', action='store_true', help='replace --out if it exists')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    try:
        ws = Workspace.parse(args.workspace) if args.workspace else Workspace()
        pose = None
        if args.camera_pose:
            pose = np.array(args.camera_pose, np.float64)
            if pose.shape != (7,):
                raise ValueError(f'--camera-pose takes 7 numbers X Y Z QX QY QZ QW, got {args.camera_pose}')
            camera_pose_from_row(pose)
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    summary = export_dp3(args.data, args.out, args.points, ws, args.imagined, args.split,
                         action_key=args.action_key, camera_pose=pose, seed=args.seed, overwrite=args.overwrite,
                         progress=not args.no_progress)
    print(f'{summary["out"]}: {summary["episodes"]} episode(s), {summary["frames"]} frames, action = '
          f'{summary["action_key"]}; points in the workspace per frame (median) '
          f'{summary["points_in_workspace_median"]:.0f}, {summary["frames_padded"]} frame(s) padded to '
          f'{args.points} ({summary["seconds"]:.1f} s)')
    return 0
