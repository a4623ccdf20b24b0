"""MetaWorldPixelEnv: spaces and the env checker, reproducible layouts per seed (those of `rodyn sim`),
different layouts across seeds, the step conventions, and a scripted policy solving drawer-open."""
from __future__ import annotations

import numpy as np
import pytest


def make(task='push', **kw):
    from rodyn_ros.sim.gym_env import MetaWorldPixelEnv
    return MetaWorldPixelEnv(task, **kw)


def test_spaces_match_the_world_model_env_and_pass_the_checker(sim):
    from gymnasium.utils.env_checker import check_env

    from rodyn_ros.envs.world_model_env import observation_space
    env = make(horizon=6)
    try:
        assert env.observation_space == observation_space(64, 10.0)
        assert env.action_space.shape == (4,) and env.action_space.low.min() == -1.0
        check_env(env, skip_render_check=True)
        obs, info = env.reset(seed=3)
        assert env.observation_space.contains(obs)
        assert info['intrinsics'].shape == (4,) and info['camera_pose'].shape == (7,)
        assert info['state'].shape == (39,) and info['layout_seed'] == 3
        assert np.all(obs['depth'] >= 0) and obs['robot_mask'].max() == 1.0
    finally:
        env.close()


def test_step_conventions_and_truncation(sim):
    env = make(horizon=3, action_repeat=4)
    try:
        env.reset(seed=2)
        raw = sim.make_env('push', 2)
        raw.reset()
        a = np.array([0.5, -0.3, 0.2, 1.0], np.float32)
        for t in range(3):
            obs, reward, terminated, truncated, info = env.step(a)
            r = sum(float(raw.step(a)[1]) for _ in range(4))
            assert reward == pytest.approx(r, rel=1e-9)          # the frame's summed Meta-World reward
            np.testing.assert_array_equal(info['action_8d'], obs['ee_state'])
            np.testing.assert_allclose(obs['ee_state'][:3], raw.data.body('hand').xpos, atol=1e-6)
            assert not terminated and truncated == (t == 2)
        with pytest.raises(RuntimeError, match='horizon'):
            env.step(a)
        with pytest.raises(ValueError, match='horizon x action_repeat'):
            make(horizon=200, action_repeat=4)
    finally:
        env.close()


def test_a_seed_gives_one_layout_and_seeds_differ(sim):
    env = make()
    try:
        first, info = env.reset(seed=11)
        for _ in range(5):
            env.step(env.action_space.sample())
        env.reset(seed=12)
        again, info_again = env.reset(seed=11)
        for k in ('rgb', 'robot_mask', 'ee_state'):
            np.testing.assert_array_equal(first[k], again[k])
        np.testing.assert_allclose(first['depth'], again['depth'], atol=1e-4)   # GL depth readback: ~1e-5 m noise
        np.testing.assert_array_equal(info['state'], info_again['state'])
        raw = sim.make_env('push', 11)   # the layout `rodyn sim` records for layout seed 11
        np.testing.assert_array_equal(raw.reset()[0], info['state'])
        other, info_other = env.reset(seed=12)
        assert np.linalg.norm(info_other['state'][4:7] - info['state'][4:7]) > 1e-3   # the puck moved
        assert not np.array_equal(other['rgb'], first['rgb'])
        nxt, nxt_info = env.reset()                 # no seed: the next layout of seed 12's stream
        assert not np.array_equal(nxt_info['state'][36:], info_other['state'][36:])
    finally:
        env.close()


def test_scripted_policy_opens_the_drawer(sim):
    env = make('drawer-open', horizon=40)
    policy = sim.make_policy('drawer-open')
    try:
        obs, info = env.reset(seed=1)
        solved = False
        for _ in range(40):
            obs, reward, terminated, truncated, info = env.step(np.clip(policy.get_action(info['state']), -1, 1))
            solved |= info['success']
            if truncated:
                break
        assert solved
    finally:
        env.close()
