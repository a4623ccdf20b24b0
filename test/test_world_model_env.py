"""The Gymnasium environments over the world model: spaces, seeding, autoreset, truncation, the sliding context
window, the checker, and the Meta-World delta-action adapter (tiny untrained models on the sample store)."""
from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip('gymnasium')

from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402
from sample_paths import SAMPLE_DATASET  # noqa: E402
from test_world_model import tiny_world_model  # noqa: E402

from rodyn_ros.data.clip_dataset import ClipDataset  # noqa: E402
from rodyn_ros.envs import (  # noqa: E402
    DEPTH_INVALID,
    MetaWorldDeltaAction,
    MetaWorldDeltaVectorAction,
    WorldModelEnv,
    WorldModelVectorEnv,
    delta_to_absolute,
)
from rodyn_ros.envs.world_model_env import frame_stride  # noqa: E402
from rodyn_ros.model.rollout import CONTEXT_KEYS  # noqa: E402

pytestmark = pytest.mark.filterwarnings('ignore::UserWarning:gymnasium.*')


@pytest.fixture(scope='module')
def wm():
    return tiny_world_model(reward_head=True)       # max_future_frames = 4, T0 = 2


def run(env, seed, steps):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        o, r, term, trunc, info = env.step(env.action_space.sample())
        out.append((o, r, term, trunc))
    return out


def test_spaces_shapes_dtypes_and_reset_info(wm):
    env = WorldModelVectorEnv(wm, SAMPLE_DATASET, num_envs=2, horizon=4)
    assert env.metadata['autoreset_mode'] == AutoresetMode.SAME_STEP and env.reward_available
    s = env.single_observation_space
    assert s['rgb'].shape == (64, 64, 3) and s['rgb'].dtype == np.uint8
    assert s['depth'].dtype == np.float32 and s['robot_mask'].shape == (64, 64) and s['ee_state'].shape == (8,)
    assert env.single_action_space.shape == (8,) and env.action_space.shape == (2, 8)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs) and obs['rgb'].shape == (2, 64, 64, 3)
    assert set(info) >= {'episode', 'start', 'task', 'window'} and info['_window'].all()
    # the reset observation is the newest real context frame of the window
    ds = ClipDataset(SAMPLE_DATASET, 2, 0, 'val', keys=list(CONTEXT_KEYS))
    item = ds[int(info['window'][0])]
    assert np.array_equal(obs['rgb'][0], item['rgb'][-1])
    assert np.allclose(obs['ee_state'][0], np.r_[item['ee_pose'][-1], item['gripper'][-1]])
    assert np.array_equal(obs['depth'][0], np.nan_to_num(item['depth'][-1], nan=DEPTH_INVALID))
    o, r, term, trunc, _ = env.step(env.action_space.sample())
    assert env.observation_space.contains(o) and np.isfinite(o['depth']).all()
    assert r.shape == (2,) and r.dtype == np.float32 and not term.any() and not trunc.any()


def test_seeded_runs_are_reproducible(wm):
    a = run(WorldModelVectorEnv(wm, SAMPLE_DATASET, num_envs=2, horizon=8), 3, 2)
    b = run(WorldModelVectorEnv(wm, SAMPLE_DATASET, num_envs=2, horizon=8), 3, 2)
    c = run(WorldModelVectorEnv(wm, SAMPLE_DATASET, num_envs=2, horizon=8), 4, 2)
    for x, y in zip(a[1:], b[1:]):   # exact: one process, one thread count, one batch, the same path twice
        assert all(np.array_equal(x[0][k], y[0][k]) for k in x[0]) and np.array_equal(x[1], y[1])
    assert not np.array_equal(a[-1][0]['rgb'], c[-1][0]['rgb'])


def test_same_step_autoreset_truncation_and_partial_reset(wm):
    env = WorldModelVectorEnv(wm, SAMPLE_DATASET, num_envs=2, horizon=2)
    env.reset(seed=0)
    act = env.action_space.sample()
    o1, *_ , trunc, info = env.step(act)
    assert not trunc.any() and 'final_obs' not in info
    o2, r, term, trunc, info = env.step(act)
    assert trunc.all() and not term.any()
    assert info['_final_obs'].all() and np.array_equal(info['final_obs'][0]['ee_state'], np.clip(
        act[0], env.single_action_space.low, env.single_action_space.high))        # imagined state = the action
    ds = ClipDataset(SAMPLE_DATASET, 2, 0, 'val', keys=list(CONTEXT_KEYS))
    item = ds[int(info['window'][1])]                          # the new episode's context, same step
    assert np.array_equal(o2['rgb'][1], item['rgb'][-1])
    # a reset of env 0 alone: env 1 keeps its episode and truncates on its own schedule
    env.step(act)
    env.reset(options={'reset_mask': np.array([True, False])})
    _, _, _, trunc, _ = env.step(act)
    assert list(trunc) == [False, True]
    _, _, _, trunc, _ = env.step(act)
    assert list(trunc) == [True, False]


def test_next_step_autoreset_ignores_the_action_after_the_end(wm):
    env = WorldModelVectorEnv(wm, SAMPLE_DATASET, num_envs=2, horizon=1, autoreset_mode='NextStep')
    assert env.metadata['autoreset_mode'] == AutoresetMode.NEXT_STEP
    env.reset(seed=0)
    act = env.action_space.sample()
    _, _, _, trunc, info = env.step(act)
    assert trunc.all() and 'final_obs' not in info
    obs, r, term, trunc, info = env.step(act)
    assert not trunc.any() and not term.any() and (r == 0).all() and info['_window'].all()
    ds = ClipDataset(SAMPLE_DATASET, 2, 0, 'val', keys=list(CONTEXT_KEYS))
    assert np.array_equal(obs['rgb'][0], ds[int(info['window'][0])]['rgb'][-1])


def test_stepping_past_max_future_frames_slides_and_explicit_contexts(wm):
    ds = ClipDataset(SAMPLE_DATASET, 2, 0, 'val', keys=list(CONTEXT_KEYS))
    ctx = {k: np.stack([ds[0][k], ds[5][k]]) for k in CONTEXT_KEYS}
    env = WorldModelVectorEnv(wm, None, num_envs=2, horizon=6)        # no store: contexts are given
    with pytest.raises(ValueError, match='no clip store'):
        env.reset(seed=0)
    obs, _ = env.reset(seed=0, options={'context': ctx})
    assert np.array_equal(obs['rgb'][1], ds[5]['rgb'][-1])
    session = env._cohorts[0].session
    for k in range(6):
        obs, r, _, trunc, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and np.isfinite(r).all()
        assert trunc.all() == (k == 5)
    assert session.slides == 1 and session.frames_done == 6            # 6 frames > max_future_frames = 4
    assert np.array_equal(obs['rgb'][1], ds[5]['rgb'][-1])             # autoreset: the given context again
    assert env._cohorts[0].session is not session


def test_single_env_passes_the_gymnasium_checker(wm):
    env = WorldModelEnv(wm, SAMPLE_DATASET, horizon=3)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    ends = [env.step(env.action_space.sample())[3] for _ in range(3)]
    assert ends == [False, False, True]


def test_no_reward_head_gives_zero_rewards_and_says_so():
    env = WorldModelEnv(tiny_world_model(reward_head=False), SAMPLE_DATASET, horizon=2)
    assert not env.reward_available
    env.reset(seed=0)
    assert env.step(env.action_space.sample())[1] == 0.0


def test_metaworld_delta_adapter(wm):
    state = np.array([[0.1, 0.6, 0.2, 0.0, 0.7071, 0.0, 0.7071, 1.0]], np.float32)
    out = delta_to_absolute(np.array([[1.0, -0.5, 2.0, 1.0]]), state, stride=4)
    np.testing.assert_allclose(out[0, :3], [0.1 + 0.04, 0.6 - 0.02, 0.2 + 0.04], atol=1e-6)   # clipped to 1
    np.testing.assert_allclose(out[0, 3:7], state[0, 3:7])                                    # held
    np.testing.assert_allclose(out[0, 7], 1.0 + 0.1 * (0.4 - 1.0), atol=1e-6)                # toward closed
    assert delta_to_absolute(np.array([[0, 0, 0, -1.0]]), state, 4)[0, 7] == pytest.approx(1.0)
    assert frame_stride(20.0) == 4 and frame_stride(80.0) == 1
    with pytest.raises(ValueError, match='no rate_hz'):
        MetaWorldDeltaAction(WorldModelEnv(wm, SAMPLE_DATASET, horizon=2))      # the tiny model has no data info
    env = MetaWorldDeltaAction(WorldModelEnv(wm, SAMPLE_DATASET, horizon=2), stride=4)
    assert env.action_space == gym.spaces.Box(-1, 1, (4,), np.float32)
    obs, _ = env.reset(seed=0)
    o, *_ = env.step(np.array([0, 1, 0, 0], np.float32))
    np.testing.assert_allclose(o['ee_state'][:3] - obs['ee_state'][:3], [0, 0.04, 0], atol=1e-6)
    vec = MetaWorldDeltaVectorAction(WorldModelVectorEnv(wm, SAMPLE_DATASET, num_envs=2, horizon=2), stride=4)
    obs, _ = vec.reset(seed=0)
    o, *_ = vec.step(np.array([[1, 0, 0, 0], [0, 0, -1, 0]], np.float32))
    np.testing.assert_allclose(o['ee_state'][:, :3] - obs['ee_state'][:, :3], [[0.04, 0, 0], [0, 0, -0.04]],
                               atol=1e-6)


def test_parallel_decoding_env_steps_and_rejects_models_without_it(wm):
    from dataclasses import replace

    from rodyn_ros.model.transformer import WorldTransformer
    from rodyn_ros.model.world_model import WorldModel

    with pytest.raises(ValueError, match='parallel_decoding'):
        WorldModelVectorEnv(wm, SAMPLE_DATASET, num_envs=1, horizon=2, decode_passes=1)
    par = WorldModel(wm.tokenizer, WorldTransformer(replace(wm.transformer.cfg, parallel_decoding=True))).eval()
    runs = [run(WorldModelVectorEnv(par, SAMPLE_DATASET, num_envs=2, horizon=6, decode_passes=p), 3, 5)
            for p in (1, 1, 2)]
    assert all(np.array_equal(a[0]['rgb'], b[0]['rgb']) and np.array_equal(a[1], b[1])   # seeded: reproducible
               for a, b in zip(runs[0][1:], runs[1][1:]))
    assert not all(np.array_equal(a[0]['rgb'], b[0]['rgb']) for a, b in zip(runs[0][1:], runs[2][1:]))
