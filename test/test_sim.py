"""rodyn sim: geometry of the rendered 2.5D frames, masks, orientation, reproducibility, bag round trip.

Rendering tests need metaworld/mujoco (the [sim] extra) and an offscreen GL backend; they skip with the
reason where those are missing (and fail instead under CI=true). The shipped-sample tests need neither.
"""
from __future__ import annotations

import os

import numpy as np
import pytest
from sample_paths import SAMPLE_BAG, SAMPLE_DATASET
from scipy import ndimage

from rodyn_ros.config import load_config
from rodyn_ros.data.bag2dataset import Bag2DatasetConfig, convert_bag
from rodyn_ros.data.clip_dataset import episode_splits
from rodyn_ros.data.clip_store import ClipStore
from rodyn_ros.paths import config_path
from rodyn_ros.sim.camera import backproject, quat_xyzw_to_rotation
from rodyn_ros.sim.record import EpisodeSpec, SimConfig


def in_ci() -> bool:
    return os.environ.get('CI', '').strip().lower() in ('true', '1', 'yes')


@pytest.fixture(scope='module')
def sim():
    """Skip (with the reason) only when the simulator cannot start here: metaworld/mujoco missing or no
    offscreen GL context (scene.SimUnavailable). Any other exception is a bug and fails the tests; under
    CI=true a simulator that cannot start fails them too."""
    from rodyn_ros.sim import scene
    try:
        env = scene.make_env('push', 0)
        r = scene.SceneRenderer(env, 16, 16, SimConfig().camera)
    except scene.SimUnavailable as exc:
        if in_ci():
            pytest.fail(f'CI=true but the simulator cannot start: {exc}')
        pytest.skip(f'simulator cannot start here: {exc}')
    r.render()
    r.close()
    env.close()
    return scene


def small_cfg(**kw) -> SimConfig:
    return load_config(SimConfig, config_path('sim.yaml'), {'max_steps': 80, 'tail_steps': 8, 'workers': 1, **kw})


def test_backprojected_pixels_land_on_the_geometry(sim):
    """Each object / robot pixel, lifted to 3-D with the stored intrinsics, extrinsics and depth, lies on the
    surface that MuJoCo's ray caster hits through that pixel (a few mm), and that surface belongs to the
    object the mask says."""
    import mujoco

    for task in ('push', 'hammer'):
        env = sim.make_env(task, 4)
        env.reset()
        r = sim.SceneRenderer(env, 128, 128, SimConfig().camera)
        frame = r.render()
        pos, rot = r.camera_pose()
        pts = backproject(frame.depth, r.intrinsics, pos, rot)
        for mask, is_part in ((frame.object_mask, r.is_object), (frame.robot_mask, r.is_robot)):
            inner = ndimage.binary_erosion(mask > 0, iterations=1)
            vs, us = np.nonzero(inner)
            assert us.size > 5, task
            pick = np.random.default_rng(0).choice(us.size, size=min(60, us.size), replace=False)
            errors, hits = [], []
            for v, u in zip(vs[pick], us[pick]):
                k = r.intrinsics
                ray = rot @ np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])
                ray /= np.linalg.norm(ray)
                gid = np.zeros(1, np.int32)
                dist = mujoco.mj_ray(env.model, env.data, pos, ray, None, 1, -1, gid)
                assert dist > 0
                errors.append(np.linalg.norm(pos + dist * ray - pts[v, u]))
                hits.append(bool(is_part[gid[0]]))
            assert np.median(errors) < 0.003 and np.percentile(errors, 90) < 0.01, (task, np.percentile(errors, 90))
            assert np.mean(hits) > 0.95, task
        r.close()
        env.close()


def test_episode_masks_cover_the_arm_and_images_are_upright(sim):
    from rodyn_ros.sim.record import record_episode

    cfg = small_cfg(resolution=64)
    ep = record_episode(EpisodeSpec('pick-place', 0, 'train'), cfg).episode.arrays
    fx, fy, cx, cy = ep['intrinsics'][0]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    cam_pos, cam_rot = ep['camera_pose'][0, :3].astype(np.float64), quat_xyzw_to_rotation(ep['camera_pose'][0, 3:])
    hits = []
    for t in range(len(ep['rgb'])):
        p = cam_rot.T @ (ep['ee_pose'][t, :3] - cam_pos)      # the hand, in the camera frame
        u, v = (K @ (p / p[2]))[:2]
        ui, vi = int(round(u)), int(round(v))
        assert 0 <= ui < 64 and 0 <= vi < 64
        # the hand's origin sits between the fingers (~4 px apart at 64x64): look at a 7x7 window
        win = np.s_[t, max(0, vi - 3):vi + 4, max(0, ui - 3):ui + 4]
        hits.append(ep['robot_mask'][win].any())
        assert np.nanmin(ep['depth'][win]) < p[2] + 0.03   # a finger surface at about the hand's depth
    assert np.mean(hits) > 0.9        # an upside-down or mirrored image would put the hand elsewhere
    assert ep['robot_mask'].reshape(len(ep['rgb']), -1).mean(1).min() > 0.03
    # world up is image up: with the hand found where the camera model puts it, the image is upright
    low, high = (cam_rot.T @ (np.array([0.0, 0.6, z]) - cam_pos) for z in (0.0, 0.3))
    assert (K @ (high / high[2]))[1] < (K @ (low / low[2]))[1] - 5
    assert ep['object_mask'].any() and ep['success'].dtype == bool and ep['mw_action'].shape[1] == 4


def test_same_seed_is_bit_identical_and_layouts_are_randomized(sim):
    from rodyn_ros.sim.record import record_episode

    cfg = small_cfg(max_steps=16, tail_steps=0)
    a = record_episode(EpisodeSpec('push', 3, 'train'), cfg).episode.arrays
    b = record_episode(EpisodeSpec('push', 3, 'train'), cfg).episode.arrays
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    c = record_episode(EpisodeSpec('push', 4, 'train'), cfg).episode.arrays
    v = record_episode(EpisodeSpec('push', 3, 'val'), cfg).episode.arrays
    assert not np.array_equal(a['object_mask'][0], c['object_mask'][0])
    assert not np.array_equal(a['object_mask'][0], v['object_mask'][0])


def test_train_and_val_seeds_are_disjoint():
    train = {EpisodeSpec('push', i, 'train').seed(s) for s in range(3) for i in range(500)}
    val = {EpisodeSpec('push', i, 'val').seed(s) for s in range(3) for i in range(500)}
    assert not train & val


def test_cli_writes_store_and_bags_and_resumes(sim, tmp_path, capsys):
    from rodyn_ros.cli import main

    out, bags = tmp_path / 'sim.zarr', tmp_path / 'bags'
    args = ['sim', '--tasks', 'push', '--episodes', '1', '--val-episodes', '1', '--out', str(out), '--bag', str(bags),
            '--workers', '1', '--no-progress', '--config', str(tmp_path / 'sim.yaml')]
    (tmp_path / 'sim.yaml').write_text('max_steps: 48\ntail_steps: 8\nbag: {width: 160, height: 120}\n')
    assert main(args) == 0
    store = ClipStore(out)
    assert store.n_episodes == 2 and {'reward', 'success', 'mw_action', 'camera_pose'} <= set(store.keys)
    assert episode_splits(store, 0.0)['val'] == [1]     # the explicit split wins
    assert sorted(p.name for p in bags.iterdir()) == ['push_train_00000_seed0', 'push_val_00000_seed1']
    assert main(args) == 0                                # nothing left to do
    assert ClipStore(out).n_episodes == 2 and '0 new' in capsys.readouterr().out
    assert main(['sim', '--tasks', 'juggle', '--out', str(out)]) == 2


def test_shipped_sample_bag_converts_back_to_the_sample_dataset():
    """The sample bag is push/train/0 of the sample dataset, recorded at 320x240 @ 40 Hz: bag2dataset must
    give the dataset episode back within resize (RGB, depth edges) and millimetre (depth) tolerance."""
    store = ClipStore(SAMPLE_DATASET)
    i = next(k for k, e in enumerate(store.episodes) if e['uid'] == 'metaworld:push:0')
    ref = store.episode(i)
    cfg = load_config(Bag2DatasetConfig, overrides={'rate_hz': store.attrs['rate_hz'], 'workers': 1})
    got = convert_bag(SAMPLE_BAG, cfg).episodes[0].arrays
    np.testing.assert_array_equal(got['timestamp'], ref['timestamp'])
    np.testing.assert_allclose(got['ee_pose'], ref['ee_pose'], atol=1e-6)
    np.testing.assert_allclose(got['gripper'], ref['gripper'], atol=1e-6)
    np.testing.assert_allclose(got['intrinsics'], ref['intrinsics'], rtol=1e-6)
    assert np.abs(got['rgb'].astype(int) - ref['rgb']).mean() < 5
    both = np.isfinite(got['depth']) & np.isfinite(ref['depth'])
    assert (np.isfinite(got['depth']) == np.isfinite(ref['depth'])).mean() > 0.99
    assert np.median(np.abs(got['depth'][both] - ref['depth'][both])) < 0.001


def test_shipped_sample_dataset_is_well_formed():
    store = ClipStore(SAMPLE_DATASET)
    assert store.resolution == (64, 64) and store.n_episodes >= 4
    tasks = {e['task'] for e in store.episodes}
    assert {'push', 'pick-place', 'hammer', 'drawer-open'} <= tasks
    splits = episode_splits(store, 0.1)
    assert splits['val'] and splits['train']
    assert all(e['split'] == 'val' for i, e in enumerate(store.episodes) if i in splits['val'])
