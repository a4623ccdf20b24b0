"""rodyn sim: geometry of the rendered 2.5D frames, masks, orientation, reproducibility, bag round trip.

Rendering tests need metaworld/mujoco (the [sim] extra) and an offscreen GL backend; they skip with the
reason where those are missing (and fail instead under CI=true). The shipped-sample tests need neither.
"""
from __future__ import annotations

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


def test_action_noise_is_reproducible_and_its_own_episode(sim):
    """action_noise: the same seed gives the same noisy episode on the demo's layout; the executed actions
    leave the demo's and stay in [-1, 1]; the episode's uid names the noise, so a store can hold a layout's demo
    and its noisy episodes apart."""
    from rodyn_ros.sim.record import record_episode

    spec = EpisodeSpec('push', 3, 'train')
    demo = record_episode(spec, small_cfg(max_steps=16, tail_steps=0)).episode
    cfg = small_cfg(max_steps=16, tail_steps=0, action_noise=0.5)
    a, b = record_episode(spec, cfg).episode, record_episode(spec, cfg).episode
    for k in a.arrays:
        np.testing.assert_array_equal(a.arrays[k], b.arrays[k], err_msg=k)
    np.testing.assert_array_equal(a.arrays['rgb'][0], demo.arrays['rgb'][0])       # the same layout
    gap = np.abs(a.arrays['mw_action'][:-1] - demo.arrays['mw_action'][:-1]).mean()
    assert gap > 0.1 and not np.array_equal(a.arrays['ee_pose'][1:], demo.arrays['ee_pose'][1:])
    assert np.abs(a.arrays['mw_action']).max() <= 1.0
    assert a.info['uid'] == demo.info['uid'] + ':noise0.5' and a.info['action_noise'] == 0.5
    assert 'action noise std 0.5' in a.info['source']


def test_branch_clips_share_their_context_and_differ_in_their_candidate(sim, tmp_path):
    """branch: a clip is the demo's frames up to the branch point (bit for bit the demo's, the same for every
    candidate of the point), then its random candidate's frames; rewards and actions follow the candidate. The
    CLI writes points x K clips per layout under their own uids, resumes, and refuses bags."""
    from rodyn_ros.cli import main
    from rodyn_ros.sim.record import record_episode

    base = {'max_steps': 64, 'tail_steps': 0, 'branch.points': 2, 'branch.every': 3, 'branch.frames': 4}
    demo = record_episode(EpisodeSpec('push', 3, 'train'), small_cfg(**base)).episode.arrays
    cfg = small_cfg(**base, **{'branch.candidates': 2})
    clips = {(p, c): record_episode(EpisodeSpec('push', 3, 'train', (p, c)), cfg).episode
             for p in range(2) for c in range(2)}
    for (p, c), ep in clips.items():
        at = 1 + 3 * p                                          # context 2: frames at - 1 and at, then 4 frames
        assert len(ep.arrays['rgb']) == 6 and ep.info['branch']['frame'] == at
        for k in ('rgb', 'depth', 'ee_pose', 'timestamp'):
            np.testing.assert_array_equal(ep.arrays[k][:2], demo[k][at - 1:at + 1], err_msg=k)
        np.testing.assert_array_equal(ep.arrays['mw_action'][0], demo['mw_action'][at - 1])
        assert not np.allclose(ep.arrays['mw_action'][1:5], demo['mw_action'][at:at + 4])
        assert ep.info['uid'] == f'metaworld:push:{EpisodeSpec("push", 3, "train").seed(0)}:branch{p}.{c}s0.6'
        assert np.abs(ep.arrays['mw_action']).max() <= 1.0 and ep.arrays['reward'][-1] == 0.0
    a, b = clips[(1, 0)], clips[(1, 1)]
    assert not np.array_equal(a.arrays['rgb'][-1], b.arrays['rgb'][-1])
    assert not np.array_equal(a.arrays['reward'][1:-1], b.arrays['reward'][1:-1])
    again = record_episode(EpisodeSpec('push', 3, 'train', (1, 0)), cfg).episode.arrays
    for k in again:
        np.testing.assert_array_equal(again[k], a.arrays[k], err_msg=k)

    out = tmp_path / 'branches.zarr'
    (tmp_path / 'sim.yaml').write_text('max_steps: 64\ntail_steps: 0\nbranch: {points: 2, every: 3, frames: 4}\n')
    args = ['sim', '--tasks', 'push', '--episodes', '1', '--val-episodes', '0', '--branches', '2', '--out', str(out),
            '--workers', '1', '--no-progress', '--config', str(tmp_path / 'sim.yaml')]
    assert main(args) == 0 and main(args) == 0
    store = ClipStore(out)
    assert store.n_episodes == 4 and store.n_frames == 24
    assert sorted(e['uid'].split(':')[-1] for e in store.episodes) == [
        'branch0.0s0.6', 'branch0.1s0.6', 'branch1.0s0.6', 'branch1.1s0.6']
    assert main([*args, '--bag', str(tmp_path / 'bags')]) == 2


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
    assert main(['sim', '--tasks', 'push', '--action-noise', '-1', '--out', str(out)]) == 2
    assert 'action_noise must be in [0, 2]' in capsys.readouterr().err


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


# -- every Meta-World task -------------------------------------------------------------------------------------

# The nine tasks of the hand-written table this list replaced, with the policy classes it named.
OLD_TABLE = {'push': 'SawyerPushV3Policy', 'pick-place': 'SawyerPickPlaceV3Policy', 'hammer': 'SawyerHammerV3Policy',
             'drawer-open': 'SawyerDrawerOpenV3Policy', 'push-wall': 'SawyerPushWallV3Policy',
             'push-back': 'SawyerPushBackV3Policy', 'pick-place-wall': 'SawyerPickPlaceWallV3Policy',
             'coffee-push': 'SawyerCoffeePushV3Policy', 'stick-push': 'SawyerStickPushV3Policy'}


def test_task_list_comes_from_metaworld(sim):
    import metaworld
    import metaworld.policies

    tasks = sim.scripted_tasks()
    envs = {n.removesuffix('-v3-goal-observable') for n in metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE}
    assert set(tasks) == envs and len(tasks) == 50          # all of MT50 has a scripted policy
    assert {t: tasks[t] for t in OLD_TABLE} == OLD_TABLE
    assert tasks['peg-insert-side'] == 'SawyerPegInsertionSideV3Policy'   # not the naming convention
    assert all(isinstance(getattr(metaworld.policies, cls), type) for cls in tasks.values())
    assert sim.canonical_task('push-v3') == 'push' and sim.POLICIES == tasks


def test_every_task_constructs_and_its_policy_runs(sim):
    """All 50 tasks: env, reset, three scripted steps (no rendering); every object position the task reports
    (`_get_pos_objects`) lies on a body of the movable-object mask, and the robot is not part of it."""
    for task in sim.scripted_tasks():
        env = sim.make_env(task, 0)
        obs, _ = env.reset()
        policy = sim.make_policy(task)
        for _ in range(3):
            obs, reward, *_ = env.step(np.clip(policy.get_action(obs), -1, 1).astype(np.float32))
            assert np.all(np.isfinite(obs)) and np.isfinite(reward), task
        is_robot, is_object = sim._body_sets(env.model)
        assert is_robot.any() and is_object.any() and not (is_robot & is_object).any(), task
        assert np.all(sim.object_point_gaps(env) == 0.0), (task, sim.object_point_gaps(env))
        assert 'tablelink' not in sim.object_bodies(env.model), task
        env.close()


MASK_SAMPLE = ('door-open', 'drawer-close', 'peg-insert-side', 'soccer', 'stick-push', 'door-lock')


def test_object_mask_covers_the_objects_on_the_first_frame(sim):
    """A sample of object kinds (door, drawer, peg, ball, thermos+stick, the 5-pixel door lock): the first 64x64
    frame's object mask is non-empty, apart from the robot's, and inside the depth-valid region. (All 50 were
    checked by eye on a contact sheet, docs/sim_tasks.md; a render costs ~1 s here, so a sample.)"""
    for task in MASK_SAMPLE:
        env = sim.make_env(task, 0)
        env.reset()
        r = sim.SceneRenderer(env, 64, 64, SimConfig().camera)
        f = r.render()
        r.close()
        env.close()
        obj = f.object_mask > 0
        assert obj.sum() >= 4, (task, int(obj.sum()))
        assert not (obj & (f.robot_mask > 0)).any() and np.isfinite(f.depth[obj]).all(), task


def test_task_selectors_and_families(sim):
    available = list(sim.scripted_tasks())
    fams = SimConfig().families
    assert fams == load_config(SimConfig, config_path('sim.yaml')).families == sim.TASK_FAMILIES
    resolve = sim.resolve_tasks
    assert resolve(['push-v3', 'hammer', 'push'], available, fams) == ['push', 'hammer']
    train, held = resolve(['family:train'], available, fams), resolve(['family:heldout'], available, fams)
    assert len(train) == 46 and len(held) == 4 and not set(train) & set(held)
    assert set(resolve(['family:default'], available, fams)) <= set(train)
    assert resolve(['all'], available, fams) == sorted(available)
    assert resolve(['family:heldout', '-push-back'], available, fams) == ['push-wall', 'pick-place-wall', 'coffee-push']
    assert len(resolve(['family:ml45-test'], available, fams)) == 5
    for bad, msg in ((['juggle'], 'unknown task'), (['family:nope'], 'unknown task family'),
                     (['push', '-push'], 'selects no task')):
        with pytest.raises(ValueError, match=msg):
            resolve(bad, available, fams)
    with pytest.raises(ValueError, match='includes itself'):
        resolve(['family:a'], available, {'a': ['push', 'family:b'], 'b': ['family:a']})


# Frame 0 of push / drawer-open, train episode 0, base seed 0, as the code before the 50-task change recorded it
# (then every array of those episodes, full length, was checked bit-identical): masks' pixel counts, RGB mean,
# EE pose and an 8x8 grid of grey-level block means.
FIRST_FRAME = {   # task: (object px, robot px, RGB mean, EE pose, grey 8x8)
    'push': (10, 439, 105.70467122395833,
        [0.004584200214594603, 0.6013880968093872, 0.195143461227417, -0.019472435116767883,
         0.7090218663215637, 0.020123841241002083, 0.7046303153038025],
        [[114.9, 78.5, 88.9, 89.7, 127.8, 142.7, 126.0, 125.0],
         [168.0, 158.8, 89.9, 58.6, 134.6, 191.5, 185.2, 162.6],
         [94.5, 96.5, 95.8, 62.9, 80.9, 135.7, 179.9, 191.1],
         [94.2, 93.9, 90.4, 113.5, 99.9, 90.4, 106.4, 149.3],
         [90.8, 95.8, 95.0, 91.2, 81.3, 90.7, 91.5, 99.6],
         [102.1, 89.1, 96.7, 96.1, 91.5, 89.8, 89.4, 90.8],
         [90.4, 95.7, 92.2, 95.2, 97.5, 91.8, 90.9, 87.3],
         [58.2, 109.7, 87.8, 96.0, 94.1, 96.7, 90.4, 92.2]]),
    'drawer-open': (76, 438, 107.187255859375,
        [0.004562983755022287, 0.6014653444290161, 0.19518841803073883, -0.021475307643413544,
         0.7089412212371826, 0.02197752706706524, 0.7045978903770447],
        [[114.9, 78.4, 89.2, 89.8, 127.8, 142.7, 126.0, 125.0],
         [168.0, 158.8, 89.3, 59.2, 134.6, 191.5, 185.2, 162.6],
         [94.5, 96.5, 95.8, 62.9, 83.4, 152.4, 169.9, 188.2],
         [94.2, 93.9, 90.4, 114.0, 112.7, 133.2, 122.8, 137.7],
         [90.8, 95.8, 95.0, 89.2, 89.9, 103.4, 99.3, 99.8],
         [102.1, 89.1, 96.7, 96.1, 91.5, 89.8, 89.4, 90.8],
         [90.4, 95.7, 92.2, 95.2, 97.5, 91.8, 90.9, 87.3],
         [58.2, 109.7, 87.8, 96.0, 94.1, 96.7, 90.4, 92.2]]),
}


def test_default_tasks_first_frame_is_unchanged(sim):
    """The default recipe's data must not move: same (task, seed) -> the same first frame as before; and
    sync_reset_kinematics (off by default) changes frame 0 of drawer-open only, not the episode after it."""
    from rodyn_ros.sim.record import record_episode

    cfg = small_cfg(max_steps=8, tail_steps=0)
    assert cfg.tasks == ['push', 'pick-place', 'hammer', 'drawer-open'] and not cfg.sync_reset_kinematics
    for task, (obj_px, robot_px, rgb_mean, ee, grid) in FIRST_FRAME.items():
        a = record_episode(EpisodeSpec(task, 0, 'train'), cfg).episode.arrays
        assert abs(int(a['object_mask'][0].sum()) - obj_px) <= 1 and abs(int(a['robot_mask'][0].sum()) - robot_px) <= 2
        assert abs(float(a['rgb'][0].mean()) - rgb_mean) < 0.5, task
        np.testing.assert_allclose(a['ee_pose'][0], ee, atol=1e-6, err_msg=task)
        grey = a['rgb'][0].astype(np.float64).mean(-1).reshape(8, 8, 8, 8).mean((1, 3))
        np.testing.assert_allclose(grey, grid, atol=2.0, err_msg=task)
    b = record_episode(EpisodeSpec('drawer-open', 0, 'train'), small_cfg(max_steps=8, tail_steps=0,
                                                                           sync_reset_kinematics=True)).episode.arrays
    for k in ('rgb', 'depth', 'object_mask', 'ee_pose', 'mw_action'):
        np.testing.assert_array_equal(a[k][1:], b[k][1:], err_msg=k)

    def iou01(x):   # object-mask IoU of frames 0 and 1 (the drawer barely moves in between)
        m0, m1 = x['object_mask'][0] > 0, x['object_mask'][1] > 0
        return (m0 & m1).sum() / (m0 | m1).sum()

    assert iou01(a) < 0.5 < 0.9 < iou01(b)    # default: the drawer jumps after frame 0 (0.23 vs 0.96 measured)


def test_summary_reports_unsolved_episodes_kept_or_dropped(sim, tmp_path, capsys):
    """16 control steps never solve push: the summary names the episode; --drop-unsolved leaves it out (and a
    rerun does not record it again); --keep-unsolved later records it."""
    from rodyn_ros.sim.cli import build_parser, read_dropped, run

    (tmp_path / 'sim.yaml').write_text('max_steps: 16\ntail_steps: 0\n')
    base = ['--tasks', 'push', '--episodes', '1', '--val-episodes', '0', '--workers', '1', '--no-progress',
            '--config', str(tmp_path / 'sim.yaml')]
    kept, dropped = tmp_path / 'kept.zarr', tmp_path / 'dropped.zarr'
    assert run(build_parser().parse_args([*base, '--out', str(kept)])) == 0
    out = capsys.readouterr().out
    assert 'solved    0 (  0%)' in out and 'metaworld:push:0' in out
    assert 'not solved by the scripted policy, kept' in out
    assert ClipStore(kept).n_episodes == 1

    assert run(build_parser().parse_args([*base, '--out', str(dropped), '--drop-unsolved'])) == 0
    assert '1 dropped' in capsys.readouterr().out
    assert ClipStore(dropped).n_episodes == 0 and [d['uid'] for d in read_dropped(dropped)] == ['metaworld:push:0']
    assert run(build_parser().parse_args([*base, '--out', str(dropped), '--drop-unsolved'])) == 0
    assert '(0 new' in capsys.readouterr().out                  # not recorded again
    assert run(build_parser().parse_args([*base, '--out', str(dropped), '--keep-unsolved'])) == 0
    assert ClipStore(dropped).n_episodes == 1 and read_dropped(dropped) == []


def test_list_tasks(sim, capsys):
    from rodyn_ros.sim.cli import build_parser, run

    assert run(build_parser().parse_args(['--list-tasks'])) == 0
    out = capsys.readouterr().out
    assert out.startswith('50 Meta-World tasks') and 'SawyerPegInsertionSideV3Policy' in out
    assert all(f'  {t} ' in out for t in ('push', 'door-lock', 'stick-pull'))
    assert 'heldout' in out and 'train' in out
    assert run(build_parser().parse_args(['--tasks', 'push'])) == 2    # --out is needed to record


@pytest.mark.parametrize('override, match', [
    ({'rate_hz': 0.0}, 'must divide'), ({'rate_hz': float('nan')}, 'must divide'), ({'seed': -1}, 'seed must be'),
    ({'resolution': 100000}, '8..2048'), ({'val_episodes': -1}, 'must be >= 0'),
    ({'action_noise': -0.1}, 'action_noise'), ({'action_noise': float('nan')}, 'action_noise'),
    ({'branch.candidates': 2, 'branch.std': 0.0}, 'branch.std'), ({'branch.candidates': -1}, 'branch needs'),
    ({'branch.candidates': 2, 'branch.points': 40, 'max_steps': 200}, 'past max_steps')])
def test_impossible_sim_settings_are_refused_up_front(override, match):
    """rate 0 divided by zero, seed -1 and a 100000 px frame failed only after the store was created."""
    from rodyn_ros.sim.record import SimConfig

    with pytest.raises(ValueError, match=match):
        load_config(SimConfig, config_path('sim.yaml'), override)
