"""The point-cloud policy: sampler windows and edge padding, normalizers, a tiny policy that overfits,
checkpoint round trips, the Wilson interval, the action executor on recorded demos, and a short closed loop
in Meta-World (the sim fixture skips where the simulator cannot start; under CI=true it fails instead)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from sample_paths import SAMPLE_DATASET

from rodyn_ros.model.checkpoint import CheckpointError
from rodyn_ros.policy import train as train_policy
from rodyn_ros.policy.checkpoint import load_policy, save_policy
from rodyn_ros.policy.data import WindowSampler, load_demos, read_store, split_episodes, window_indices
from rodyn_ros.policy.evaluate import Executor, demo_layout_seeds, layout_seeds, wilson_interval
from rodyn_ros.policy.model import Normalizer, PointCloudPolicy, PolicyConfig

TINY = dict(encoder_channels=[16, 32], encoder_out=16, state_hidden=16, head_width=64, head_blocks=2)


def write_dp3(path: Path, lengths: list[int], n_points: int = 32, action_dim: int = 4, seed: int = 0,
              attrs: dict | None = None) -> Path:
    """A DP3-layout store whose actions depend on the cloud: each episode's points are a blob around its own
    centre c; action[t] = c (first 3 dims) + a ramp in t; state[t] = the ramp."""
    rng = np.random.default_rng(seed)
    pcs, states, actions = [], [], []
    for length in lengths:
        c = rng.uniform(-0.3, 0.3, 3)
        ramp = np.linspace(0, 1, length)[:, None]
        pts = c + 0.05 * rng.standard_normal((length, n_points, 3))
        pcs.append(np.concatenate([pts, rng.uniform(0, 1, (length, n_points, 3))], axis=2))
        states.append(np.concatenate([np.repeat(ramp, 3, axis=1), np.full((length, 5), 0.5)], axis=1))
        act = np.zeros((length, action_dim))
        act[:, :3] = c + 0.1 * ramp
        actions.append(act)
    root = zarr.open_group(str(path), mode='w')
    root.create_dataset('data/point_cloud', data=np.concatenate(pcs).astype(np.float32))
    root.create_dataset('data/state', data=np.concatenate(states).astype(np.float32))
    root.create_dataset('data/action', data=np.concatenate(actions).astype(np.float32))
    root.create_dataset('meta/episode_ends', data=np.cumsum(lengths).astype(np.int64))
    root.attrs.put(attrs or {})
    return path


# -- sampler ------------------------------------------------------------------------------------------------
def test_windows_pad_at_episode_edges_like_diffusion_policy():
    # episodes of 3 and 4 frames, windows of 4, pad 1 before and 2 after: starts -1..L-4+2 in each episode,
    # indices outside the episode repeat its first / last frame
    w = window_indices(np.array([3, 7]), 4, pad_before=1, pad_after=2)
    assert w.tolist() == [[0, 0, 1, 2], [0, 1, 2, 2], [1, 2, 2, 2],
                          [3, 3, 4, 5], [3, 4, 5, 6], [4, 5, 6, 6], [5, 6, 6, 6]]
    # no padding: an episode shorter than the window gives none
    assert window_indices(np.array([2, 6]), 3).tolist() == [[2, 3, 4], [3, 4, 5]]
    assert window_indices(np.array([3, 7]), 4, 1, 2, episodes=[1]).tolist() == [[3, 3, 4, 5], [3, 4, 5, 6],
                                                                                 [4, 5, 6, 6], [5, 6, 6, 6]]
    with pytest.raises(ValueError, match='shorter than the window'):
        window_indices(np.array([5]), 2, pad_before=2)


def test_sampler_batches_take_obs_from_the_window_start(tmp_path):
    demos = load_demos(write_dp3(tmp_path / 'd.zarr', [3, 4], n_points=8))
    demos.state[:, 0] = np.arange(7)          # frame index, to read the windows back
    demos.action[:, 0] = np.arange(7) * 10
    s = WindowSampler(demos, horizon=4, n_obs_steps=2, n_action_steps=3)   # pads 1 before, 2 after
    b = s.batch(np.array([0, 3, 6]))
    assert b['state'][:, :, 0].tolist() == [[0, 0], [3, 3], [5, 6]]
    assert b['action'][:, :, 0].tolist() == [[0, 0, 10, 20], [30, 30, 40, 50], [50, 60, 60, 60]]
    assert b['point_cloud'].shape == (3, 2, 8, 6)
    np.testing.assert_array_equal(b['point_cloud'][2, 1], demos.point_cloud[6])
    # batches are a function of (seed, step): a resumed run draws the same ones
    np.testing.assert_array_equal(s.draw(5, 4, 0)['state'], s.draw(5, 4, 0)['state'])
    assert not np.array_equal(s.draw(5, 4, 0)['state'], s.draw(6, 4, 0)['state'])


def test_stores_pool_and_bad_stores_are_named(tmp_path):
    a = write_dp3(tmp_path / 'a.zarr', [3, 4])
    b = write_dp3(tmp_path / 'b.zarr', [5], seed=1)
    demos = load_demos(f'{a},{b}')
    assert demos.episode_ends.tolist() == [3, 7, 12] and demos.point_cloud.shape == (12, 32, 6)
    assert split_episodes(3, 1, 0)[1] != [] and len(split_episodes(3, 1, 0)[0]) == 2
    root = zarr.open_group(str(a), mode='a')
    del root['data/action']
    with pytest.raises(ValueError, match=r"missing \['data/action'\]"):
        read_store(a)
    c = write_dp3(tmp_path / 'c.zarr', [3, 4])
    zarr.open_group(str(c), mode='a')['meta/episode_ends'][:] = [3, 9]
    with pytest.raises(ValueError, match='episode_ends'):
        read_store(c)
    d = write_dp3(tmp_path / 'd.zarr', [3], n_points=16)
    with pytest.raises(ValueError, match='per-frame shape'):
        load_demos([b, d])


# -- normalizer ---------------------------------------------------------------------------------------------
def test_normalizer_maps_the_data_range_to_unit_and_back():
    rng = np.random.default_rng(0)
    x = np.stack([rng.uniform(-3, 5, 500), rng.uniform(10, 11, 500), np.full(500, 2.5)], axis=1)
    n = Normalizer({'state': 3}).fit({'state': x})
    y = n.normalize('state', torch.from_numpy(x).float())
    assert torch.allclose(y[:, :2].min(0).values, torch.tensor([-1.0, -1.0]), atol=1e-5)
    assert torch.allclose(y[:, :2].max(0).values, torch.tensor([1.0, 1.0]), atol=1e-5)
    assert torch.allclose(y[:, 2], torch.zeros(500))          # a constant channel is only centred
    back = n.unnormalize('state', y)
    np.testing.assert_allclose(back.numpy(), x, atol=1e-5)


# -- training -----------------------------------------------------------------------------------------------
def test_tiny_policy_overfits_a_few_windows(tmp_path):
    torch.manual_seed(0)
    demos = load_demos(write_dp3(tmp_path / 'd.zarr', [6, 6, 6]))
    cfg = PolicyConfig(**TINY, horizon=4, n_obs_steps=2, n_action_steps=2, n_points=32, state_dim=8, action_dim=4)
    s = WindowSampler(demos, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps)
    policy = PointCloudPolicy(cfg)
    policy.fit_normalizer(demos.point_cloud, demos.state, demos.action)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    batch = {k: torch.from_numpy(v) for k, v in s.batch(np.arange(len(s))).items()}
    losses = []
    for _ in range(300):
        loss = policy.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-10:]) < np.mean(losses[:10]) / 20, (losses[:3], losses[-3:])
    # and it reads the cloud: the episode's centre is only there
    pred = policy.act(batch['state'], batch['point_cloud'])
    err = (pred - batch['action'][:, 1:3]).abs().max()
    assert err < 0.05, err


def test_train_command_resumes_and_checkpoints_round_trip(tmp_path):
    data = write_dp3(tmp_path / 'd.zarr', [6, 7, 8], attrs={'workspace': {'box_min': [-1, -1, -1],
                                                                            'box_max': [1, 1, 1]}})
    out = tmp_path / 'run' / 'pol'
    args = ['--data', str(data), '--out', str(out), '--steps', '20', '--no-progress',
            '--set', 'model.encoder_channels=[16,32]', '--set', 'model.head_width=32', '--set', 'train.log_every=5',
            '--set', 'train.batch_size=8', '--set', 'train.warmup_steps=2', '--set', 'train.val_episodes=1']
    assert train_policy.run(train_policy.build_parser().parse_args(args)) == 0
    log = [json.loads(line) for line in (tmp_path / 'run' / 'pol_log.jsonl').read_text().splitlines()]
    assert log[0]['event'] == 'start' and log[0]['train_episodes'] == 2
    assert train_policy.run(train_policy.build_parser().parse_args(args[:5] + ['30'] + args[6:])) == 0
    steps = [r['step'] for r in (json.loads(line) for line in (tmp_path / 'run' / 'pol_log.jsonl').read_text()
                                 .splitlines()) if r['event'] == 'train']
    assert steps == [5, 10, 15, 20, 25, 30]                    # resumed at 20, did not start over
    policy, meta = load_policy(out)
    assert meta['extra']['steps'] == 30 and 'val_action_mae' in meta['extra']
    assert meta['config']['observation']['data_attrs']['workspace']['box_min'] == [-1, -1, -1]
    # a different model on the same --out is refused
    assert train_policy.run(train_policy.build_parser().parse_args(args + ['--set', 'model.head_width=48'])) == 2


@pytest.mark.parametrize('head', ['regression', 'diffusion'])
def test_checkpoint_round_trip_gives_identical_actions(tmp_path, head):
    torch.manual_seed(1)
    demos = load_demos(write_dp3(tmp_path / 'd.zarr', [5, 6]))
    cfg = PolicyConfig(**TINY, head=head, n_points=32, state_dim=8, action_dim=4, diffusion_inference_steps=4)
    policy = PointCloudPolicy(cfg)
    policy.fit_normalizer(demos.point_cloud, demos.state, demos.action)
    save_policy(tmp_path / 'p', policy, {}, {'sources': ['x']})
    loaded, meta = load_policy(tmp_path / 'p')
    s = WindowSampler(demos, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps)
    b = {k: torch.from_numpy(v) for k, v in s.batch(np.arange(4)).items()}
    policy.eval()
    a1 = policy.act(b['state'], b['point_cloud'], generator=torch.Generator().manual_seed(3))
    a2 = loaded.act(b['state'], b['point_cloud'], generator=torch.Generator().manual_seed(3))
    assert a1.shape == (4, cfg.n_action_steps, 4)
    assert torch.equal(a1, a2)
    # a sidecar that lies about the model is refused before anything is built
    side = tmp_path / 'p.json'
    m = json.loads(side.read_text())
    m['config']['model']['head_width'] = 4096
    side.write_text(json.dumps(m))
    # (a model far larger than the file: refused by the element budget, before its tensors are allocated)
    with pytest.raises(CheckpointError, match='implies more than .* the file holds'):
        load_policy(tmp_path / 'p')


def test_state_only_policy_ignores_clouds(tmp_path):
    demos = load_demos(write_dp3(tmp_path / 'd.zarr', [5, 6]), with_points=False)
    assert demos.point_cloud is None
    cfg = PolicyConfig(**TINY, use_point_cloud=False, state_dim=8, action_dim=4)
    policy = PointCloudPolicy(cfg)
    policy.fit_normalizer(None, demos.state, demos.action)
    assert policy.point_encoder is None and 'normalizer.point_cloud_scale' not in policy.state_dict()
    s = WindowSampler(demos, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps, with_points=False)
    b = {k: torch.from_numpy(v) for k, v in s.batch(np.arange(3)).items()}
    assert 'point_cloud' not in b and policy.loss(b).isfinite()


# -- evaluation helpers -------------------------------------------------------------------------------------
def test_wilson_interval_matches_published_values():
    # Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score, no continuity correction)
    for (k, n), (lo, hi) in {(81, 263): (0.2553, 0.3662), (15, 148): (0.0624, 0.1605),
                             (0, 20): (0.0, 0.1611), (1, 29): (0.0061, 0.1718)}.items():
        got = wilson_interval(k, n)
        assert got == pytest.approx((lo, hi), abs=6e-5), (k, n, got)
    assert wilson_interval(50, 50)[1] == 1.0 and wilson_interval(50, 50)[0] == pytest.approx(0.9287, abs=1e-4)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_eval_layouts_are_disjoint_from_the_demos():
    seeds = layout_seeds(1000, 50)
    assert seeds[:2] == [200_000_001, 200_000_003] and len(set(seeds)) == 50
    # rodyn sim --seed 1 training (even) and validation (odd) layout seeds of 20 demos per task
    demo = {2 * (100_000 + i) + v for i in range(20) for v in (0, 1)}
    assert not set(seeds) & demo
    obs = {'data_attrs': {'episodes': [{'uid': 'metaworld:push:200000'},
                                       {'uid': 'imagined:metaworld:push:200002:seed0:sample1:abcd'}]}}
    assert demo_layout_seeds(obs) == {200000, 200002}



def test_executor_replays_recorded_demos_to_success(sim):
    """Both action spaces, open loop from the demo's own layout: the 4-D mean Meta-World actions retrace the
    recorded hand path to ~1 mm; the 8-D absolute targets, tracked by the executor, still solve the task."""
    from rodyn_ros.data.clip_store import ClipStore
    from rodyn_ros.sim.gym_env import MetaWorldPixelEnv

    store = ClipStore(SAMPLE_DATASET)
    i = next(j for j, e in enumerate(store.episodes) if e['task'] == 'push')
    info = store.episodes[i]
    ep = store.episode(i, ['action', 'mw_action', 'ee_pose'])
    env = MetaWorldPixelEnv('push', horizon=60)
    try:
        for dim, key in ((4, 'mw_action'), (8, 'action')):
            ex = Executor(dim)
            obs, _ = env.reset(seed=info['seed'])
            solved, err = False, []
            n = len(ep[key])
            for t in range(n + 20):   # after the demo: 4-D rests (zero action), 8-D holds its last target
                a = ep[key][min(t, n - 1)] if dim == 8 or t < n - 1 else np.zeros(4, np.float32)
                obs, _, _, _, step = env.step(ex(a, obs['ee_state']))
                solved |= step['success']
                if t + 1 < len(ep['ee_pose']):
                    err.append(np.abs(obs['ee_state'][:3] - ep['ee_pose'][t + 1, :3]).max())
            assert solved, key
            if dim == 4:
                assert np.mean(err) < 2e-3, np.mean(err)
    finally:
        env.close()


def test_closed_loop_eval_writes_results(sim, tmp_path):
    """Two short episodes of a tiny trained policy in real Meta-World: the loop looks every n_action_steps
    frames, builds its clouds from the live depth with the training data's recipe, and reports a Wilson
    interval in results.json."""
    from rodyn_ros.data.point_cloud import Workspace, camera_pose_from_row, observation_cloud
    from rodyn_ros.policy.evaluate import Observer, evaluate
    from rodyn_ros.sim.gym_env import MetaWorldPixelEnv

    ws = {'box_min': [-0.5, 0.3, 0.0], 'box_max': [0.5, 0.9, 0.5]}
    data = write_dp3(tmp_path / 'd.zarr', [6, 7], attrs={'workspace': ws, 'rate_hz': 20.0, 'resolution': [32, 32],
                                                        'episodes': [{'uid': 'metaworld:push:200001',
                                                                      'task': 'push'}]})
    out = tmp_path / 'pol'
    args = ['--data', str(data), '--out', str(out), '--steps', '5', '--no-progress',
            '--set', 'model.encoder_channels=[16]', '--set', 'model.head_width=32', '--set', 'train.batch_size=4']
    assert train_policy.run(train_policy.build_parser().parse_args(args)) == 0
    res = evaluate(out, 'push', episodes=2, seed_base=3, max_frames=6, out=tmp_path / 'eval', progress=False)
    saved = json.loads((tmp_path / 'eval' / 'results.json').read_text())
    assert saved['episodes'] == 2 and saved['layout_seeds'] == layout_seeds(3, 2)
    assert saved['wilson95'] == pytest.approx(list(wilson_interval(saved['successes'], 2)))
    for row in res['per_episode']:
        if not row['success']:
            assert row['frames'] == 6 and row['inferences'] == 2      # 6 frames, 4 executed per look
    with pytest.raises(ValueError, match='demo layouts'):   # layout 200001 is a demo of this policy
        evaluate(out, 'push', episodes=1, seed_base=1, progress=False)
    policy, meta = load_policy(out)
    observer = Observer(policy, meta['config']['observation'])
    env = MetaWorldPixelEnv('push', resolution=32)
    try:
        obs, info = env.reset(seed=7)
        observer.add(obs, info, (7, 0))
        state, cloud = observer.inputs('cpu')
        pos, rot = camera_pose_from_row(info['camera_pose'])
        want = observation_cloud(obs['rgb'], obs['depth'], info['intrinsics'], pos, rot,
                                 Workspace(ws['box_min'], ws['box_max']), 32, np.random.default_rng([7, 0]))
        assert state.shape == (1, 2, 8) and cloud.shape == (1, 2, 32, 6)
        np.testing.assert_array_equal(cloud[0, 0].numpy(), want)       # padded with the first frame
        np.testing.assert_array_equal(cloud[0, 1].numpy(), want)
        xyz = want[:, :3]
        assert (xyz >= np.array(ws['box_min']) - 1e-6).all() and (xyz <= np.array(ws['box_max']) + 1e-6).all()
    finally:
        env.close()


def test_derived_stores_for_the_one_sample_and_null_variants(tmp_path):
    from rodyn_ros.policy.experiment import derive_dp3, first_samples

    uids = [f'imagined:metaworld:push:{s}:seed0:sample{j}:abc' for s in (200000, 200002) for j in (0, 1)]
    src = write_dp3(tmp_path / 's.zarr', [3, 4, 5, 6], attrs={'episodes': [{'uid': u} for u in uids]})
    assert first_samples(src) == [0, 2]
    sub = read_store(derive_dp3(src, tmp_path / 'one.zarr', [0, 2]))
    full = read_store(src)
    assert sub.episode_ends.tolist() == [3, 8]
    np.testing.assert_array_equal(sub.point_cloud, np.concatenate([full.point_cloud[0:3], full.point_cloud[7:12]]))
    assert [e['uid'] for e in zarr.open_group(str(tmp_path / 'one.zarr'), mode='r').attrs['episodes']] == \
        [uids[0], uids[2]]
    null = read_store(derive_dp3(src, tmp_path / 'null.zarr', [0, 1, 2, 3], first_frame_only=True))
    np.testing.assert_array_equal(null.point_cloud[3:7], np.repeat(full.point_cloud[3:4], 4, axis=0))
    np.testing.assert_array_equal(null.state, full.state)           # the actions and states stay the demo's
    np.testing.assert_array_equal(null.action, full.action)


def test_an_experiment_folder_resumes_only_the_same_experiment(tmp_path):
    from rodyn_ros.config import ConfigError, to_dict
    from rodyn_ros.policy.experiment import EvalSettings, ImitationConfig, check_same_experiment

    path = tmp_path / 'config.json'
    path.write_text(json.dumps(to_dict(ImitationConfig(demos=2))))
    check_same_experiment(path, ImitationConfig(demos=2, variants=['real']))    # other variants: fine
    with pytest.raises(ConfigError, match='demos'):
        check_same_experiment(path, ImitationConfig(demos=15))
    with pytest.raises(ConfigError, match='seed_base'):
        ImitationConfig(demo_seed=3, eval=EvalSettings(seed_base=3))
    # a folder made before a setting existed was made with its default: it resumes with the default only
    old = to_dict(ImitationConfig(demos=2))
    del old['synth_future_masks']
    path.write_text(json.dumps(old))
    check_same_experiment(path, ImitationConfig(demos=2))
    with pytest.raises(ConfigError, match='synth_future_masks'):
        check_same_experiment(path, ImitationConfig(demos=2, synth_future_masks='recorded'))
    with pytest.raises(ConfigError, match='synth_future_masks'):
        ImitationConfig(synth_future_masks='rendered')
