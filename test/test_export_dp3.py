"""rodyn export-dp3 and rodyn_ros.data.point_cloud: the zarr layout 3D Diffusion Policy's loader reads (keys,
dtypes, shapes, chunks), clouds from ground-truth sim depth on MuJoCo's surfaces, the workspace crop,
farthest-point sampling (determinism, coverage, padding, speed), and the bag path with --camera-pose.

The simulator tests skip (with the reason) only when metaworld / mujoco or an offscreen GL context are
missing; under CI=true they fail instead."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest
import zarr
from sample_paths import SAMPLE_BAG, SAMPLE_DATASET

from rodyn_ros.data.clip_store import ClipStore, ClipStoreError
from rodyn_ros.data.point_cloud import (
    Workspace,
    backproject_cloud,
    camera_pose_from_row,
    crop_workspace,
    farthest_point_sample,
    observation_cloud,
)
from rodyn_ros.synth.dp3_export import build_parser, export_dp3, run

DP3_KEYS = ['state', 'action', 'point_cloud']   # what DP3's MetaworldDataset asks its ReplayBuffer for


def dp3_load(path, keys=DP3_KEYS) -> dict:
    """The reading steps of DP3's `ReplayBuffer.copy_from_path(path, keys=...)` (numpy backend) and its
    constructor's checks (3D-Diffusion-Policy diffusion_policy_3d/common/replay_buffer.py)."""
    src_root = zarr.group(zarr.open(os.path.expanduser(str(path)), 'r').store)
    meta = {key: (np.array(value) if len(value.shape) == 0 else value[:]) for key, value in src_root['meta'].items()}
    data = {key: src_root['data'][key][:] for key in keys}
    root = {'meta': meta, 'data': data}
    assert 'data' in root and 'meta' in root and 'episode_ends' in root['meta']
    for value in root['data'].values():
        assert value.shape[0] == root['meta']['episode_ends'][-1]
    return root


@pytest.fixture(scope='module')
def export(tmp_path_factory):
    out = tmp_path_factory.mktemp('dp3') / 'dp3.zarr'
    summary = export_dp3(SAMPLE_DATASET, out, split='val', progress=False)
    return out, summary


def test_layout_is_what_dp3_reads(export):
    out, summary = export
    src = ClipStore(SAMPLE_DATASET)
    val = [i for i, e in enumerate(src.episodes) if e['split'] == 'val']
    t = sum(src.episodes[i]['n_frames'] for i in val)
    buf = dp3_load(out)
    np.testing.assert_array_equal(buf['meta']['episode_ends'], np.cumsum([src.episodes[i]['n_frames'] for i in val]))
    assert buf['meta']['episode_ends'].dtype == np.int64
    assert buf['data']['point_cloud'].shape == (t, 512, 6) and buf['data']['point_cloud'].dtype == np.float32
    assert buf['data']['state'].shape == (t, 8) and buf['data']['state'].dtype == np.float32
    assert buf['data']['action'].shape == (t, 4) and buf['data']['action'].dtype == np.float32
    root = zarr.open(str(out), 'r')
    assert root['data/img'].shape == (t, 64, 64, 3) and root['data/img'].dtype == np.uint8
    assert root['data/depth'].shape == (t, 64, 64) and root['data/depth'].dtype == np.float32
    assert all(root['data'][k].shape[0] == t for k in root['data'])     # DP3 checks every data key
    assert root['data/point_cloud'].chunks[0] == 100 and root['data/point_cloud'].compressor.cname == 'zstd'
    assert list(root['meta'].group_keys()) == []                        # meta: arrays only
    # contents: the store's frames, EE state, Meta-World actions; depth 0 where the store has NaN
    ep = src.episode(val[0])
    n = len(ep['rgb'])
    np.testing.assert_array_equal(root['data/img'][:n], ep['rgb'])
    np.testing.assert_array_equal(root['data/depth'][:n], np.nan_to_num(ep['depth'], nan=0.0))
    np.testing.assert_array_equal(buf['data']['state'][:n, :7], ep['ee_pose'])
    np.testing.assert_array_equal(buf['data']['state'][:n, 7], ep['gripper'])
    np.testing.assert_array_equal(buf['data']['action'][:n], ep['mw_action'])
    assert not root['data/imagined'][:].any()
    attrs = dict(root.attrs)
    assert attrs['action_key'] == 'mw_action' and attrs['points'] == 512 and len(attrs['episodes']) == len(val)
    assert summary['frames'] == t


def test_clouds_are_cropped_samples_of_the_frame(export):
    out, _ = export
    src = ClipStore(SAMPLE_DATASET)
    i = [k for k, e in enumerate(src.episodes) if e['split'] == 'val'][0]
    ep = src.episode(i)
    pc = zarr.open(str(out), 'r')['data/point_cloud']
    ws = Workspace()
    for t in (0, len(ep['rgb']) - 1):
        pos, rot = camera_pose_from_row(ep['camera_pose'][t])
        full = crop_workspace(backproject_cloud(ep['depth'][t], ep['rgb'][t], ep['intrinsics'][t], pos, rot),
                              ws.box_min, ws.box_max)
        got = pc[t]
        assert np.all(got[:, :3] >= np.float32(ws.box_min)) and np.all(got[:, :3] <= np.float32(ws.box_max))
        assert got[:, 3:].min() >= 0 and got[:, 3:].max() <= 1
        rows = {r.tobytes() for r in full}
        assert all(r.tobytes() in rows for r in got)                        # every point is a real pixel's
        assert len({r.tobytes() for r in got}) == min(512, len(full))       # all of them when fewer than 512


def test_export_is_deterministic_and_the_crop_configurable(export, tmp_path):
    out, _ = export
    again = tmp_path / 'again.zarr'
    export_dp3(SAMPLE_DATASET, again, split='val', progress=False)
    a, b = zarr.open(str(out), 'r'), zarr.open(str(again), 'r')
    np.testing.assert_array_equal(a['data/point_cloud'][:], b['data/point_cloud'][:])
    small = tmp_path / 'small.zarr'
    box = ['-0.2', '0.5', '0.0', '0.2', '0.8', '0.3']
    assert run(build_parser().parse_args(['--data', str(SAMPLE_DATASET), '--out', str(small), '--split', 'val',
                                          '--points', '64', '--workspace', *box, '--seed', '3',
                                          '--no-progress'])) == 0
    pc = zarr.open(str(small), 'r')['data/point_cloud'][:]
    assert pc.shape[1:] == (64, 6)
    assert np.all(pc[..., :3] >= np.float32([-0.2, 0.5, 0.0])) and np.all(pc[..., :3] <= np.float32([0.2, 0.8, 0.3]))
    with pytest.raises(ClipStoreError, match='already exists'):
        export_dp3(SAMPLE_DATASET, small, progress=False)
    export_dp3(SAMPLE_DATASET, small, split='val', n_points=32, overwrite=True, progress=False)   # replaces it
    assert zarr.open(str(small), 'r')['data/point_cloud'].shape[1:] == (32, 6)
    assert run(build_parser().parse_args(['--data', str(SAMPLE_DATASET), '--out', str(small),
                                          '--workspace', '1', '2', '3'])) == 2


def test_overwrite_replaces_only_an_earlier_export(tmp_path):
    """--overwrite never deletes a folder that is not an export (a user's files, a clip store), nor the input."""
    import shutil

    victim = tmp_path / 'victim'
    victim.mkdir()
    (victim / 'notes.txt').write_text('precious\n')
    with pytest.raises(ClipStoreError, match='not a DP3 store'):
        export_dp3(SAMPLE_DATASET, victim, split='val', overwrite=True, progress=False)
    assert (victim / 'notes.txt').read_text() == 'precious\n'
    store = tmp_path / 'copy.zarr'
    shutil.copytree(SAMPLE_DATASET, store)
    with pytest.raises(ClipStoreError, match='source store'):
        export_dp3(store, store, split='val', overwrite=True, progress=False)
    other = tmp_path / 'other.zarr'
    shutil.copytree(SAMPLE_DATASET, other)
    with pytest.raises(ClipStoreError, match='not a DP3 store'):    # another clip store is not an export either
        export_dp3(store, other, split='val', overwrite=True, progress=False)
    assert sorted(p.name for p in other.iterdir()) == sorted(p.name for p in SAMPLE_DATASET.iterdir())


def test_farthest_point_sampling():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.random((4000, 3)), rng.random((4000, 3))].astype(np.float32)
    a, b = farthest_point_sample(pts, 512, 7), farthest_point_sample(pts, 512, 7)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (512, 6) and len({r.tobytes() for r in a}) == 512
    assert not np.array_equal(a, farthest_point_sample(pts, 512, 8))

    def min_gap(x):   # the smallest distance between two chosen points: FPS spreads them out
        d = np.linalg.norm(x[:, None, :3] - x[None, :, :3], axis=-1)
        return d[np.triu_indices(len(x), 1)].min()

    assert min_gap(a) > 3 * min_gap(pts[rng.choice(4000, 512, replace=False)])
    few = farthest_point_sample(pts[:100], 512, 0)                         # padded by repetition
    assert few.shape == (512, 6) and {r.tobytes() for r in few} == {r.tobytes() for r in pts[:100]}
    assert np.array_equal(farthest_point_sample(np.zeros((0, 6), np.float32), 4, 0), np.zeros((4, 6), np.float32))
    t = time.process_time()                         # CPU time: a loaded machine stretches wall time, not this
    for _ in range(5):
        farthest_point_sample(pts, 512, 0)
    assert (time.process_time() - t) / 5 < 0.5      # ~5 ms here: only catches a per-point Python loop


def test_store_without_camera_pose_needs_one(tmp_path):
    """The bag path: bag2dataset stores have no camera_pose; --camera-pose (the hand-eye calibration; for
    the sample bag, the sim camera's) gives the same clouds as the sim store's own poses."""
    from rodyn_ros.config import load_config
    from rodyn_ros.data.bag2dataset import Bag2DatasetConfig, convert

    store = tmp_path / 'bag.zarr'
    convert([SAMPLE_BAG], store, load_config(Bag2DatasetConfig, overrides={'rate_hz': 20.0, 'workers': 1}),
            progress=False)
    with pytest.raises(ClipStoreError, match='--camera-pose'):
        export_dp3(store, tmp_path / 'nopose.zarr', progress=False)
    pose = ClipStore(SAMPLE_DATASET).episode(0)['camera_pose'][0]
    out = tmp_path / 'bag_dp3.zarr'
    assert run(build_parser().parse_args(['--data', str(store), '--out', str(out), '--no-progress',
                                          '--camera-pose', *(f'{v:.9g}' for v in pose)])) == 0
    got = zarr.open(str(out), 'r')
    assert got.attrs['action_key'] == 'action' and got['data/action'].shape[1] == 8
    ref = ClipStore(SAMPLE_DATASET).episode(0)       # the same push episode, from the sim directly
    n = min(len(ref['rgb']), got['data/point_cloud'].shape[0])
    ws = Workspace()
    for t in (0, n // 2, n - 1):
        pos, rot = camera_pose_from_row(ref['camera_pose'][t])
        full = crop_workspace(backproject_cloud(ref['depth'][t], ref['rgb'][t], ref['intrinsics'][t], pos, rot),
                              ws.box_min, ws.box_max)[:, :3]
        pts = got['data/point_cloud'][t][:, :3]
        nearest = np.sqrt(((pts[:, None] - full[None]) ** 2).sum(-1)).min(1)
        assert np.median(nearest) < 0.01, (t, np.median(nearest))   # resize tolerance of the 320x240 bag



@pytest.mark.parametrize('task', ['push', 'drawer-open'])
def test_exported_points_lie_on_mujoco_surfaces(sim, task, tmp_path):
    """A recorded sim episode (ground-truth depth) through the store and the export: every point of the
    first frame's cloud lies on the surface MuJoCo's ray caster hits along the camera ray through it."""
    import mujoco

    from rodyn_ros.config import load_config
    from rodyn_ros.paths import config_path
    from rodyn_ros.sim.record import EpisodeSpec, SimConfig, record_episode

    cfg = load_config(SimConfig, config_path('sim.yaml'), {'max_steps': 8, 'tail_steps': 4, 'workers': 1,
                                                           'resolution': 64})
    spec = EpisodeSpec(task, 0, 'train')
    ep = record_episode(spec, cfg).episode
    store = ClipStore.create(tmp_path / 'sim.zarr', (64, 64), cfg.rate_hz, ('x', 'y', 'z', 'qx', 'qy', 'qz', 'qw',
                                                                             'gripper'), 'test')
    store.append_episode(ep.arrays, ep.info)
    out = tmp_path / 'dp3.zarr'
    export_dp3(tmp_path / 'sim.zarr', out, progress=False)
    cloud = zarr.open(str(out), 'r')['data/point_cloud'][0]
    env = sim.make_env(task, spec.seed(cfg.seed))       # frame 0 is the state right after reset
    env.reset()
    pos, _ = camera_pose_from_row(ep.arrays['camera_pose'][0])
    errors = []
    for p in np.unique(cloud, axis=0)[:, :3].astype(np.float64):
        ray = (p - pos) / np.linalg.norm(p - pos)
        gid = np.zeros(1, np.int32)
        dist = mujoco.mj_ray(env.model, env.data, pos, ray, None, 1, -1, gid)
        assert dist > 0
        errors.append(abs(dist - np.linalg.norm(p - pos)))
    env.close()
    assert len(errors) > 100
    assert np.median(errors) < 0.003 and np.percentile(errors, 90) < 0.01, np.percentile(errors, [50, 90])
    # the same frame through the one-call API gives the same cloud
    _, rot = camera_pose_from_row(ep.arrays['camera_pose'][0])
    one = observation_cloud(ep.arrays['rgb'][0], ep.arrays['depth'][0], ep.arrays['intrinsics'][0], pos, rot,
                            Workspace(), 512, np.random.default_rng([0, 0, 0]))
    np.testing.assert_array_equal(one, cloud)
