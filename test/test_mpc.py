"""rodyn mpc: the CEM planner finds what its score rewards, the 4-D -> 8-D plan conversion, the oracle's
physics snapshot restores the real episode exactly, and a tiny experiment writes its CSV / table / plot,
resumes, and refuses a folder made with other settings."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from rodyn_ros.config import ConfigError
from rodyn_ros.control.cem import CEM, CEMConfig
from rodyn_ros.control.mpc import MPCRunConfig, SimulatorModel, deltas_to_targets, layout_seed, run_experiment

os.environ.setdefault('MUJOCO_GL', 'egl')


def test_cem_climbs_its_score():
    target = np.linspace(-0.5, 0.5, 8 * 4).reshape(8, 4)
    score = lambda c: -((c - target) ** 2).sum((1, 2))  # noqa: E731
    cem = CEM(CEMConfig(population=64, elites=8, iterations=6), np.random.default_rng(0))
    start = float(score(np.zeros((1, 8, 4)))[0])          # the fresh Gaussian's mean
    best, ret = cem.plan(score)
    assert ret > 0.3 * start and np.abs(best - target).mean() < np.abs(target).mean() / 2
    first = cem.mean.copy()
    cem.shift(2)                                   # warm start: the rest of the plan, zeros appended
    np.testing.assert_array_equal(cem.mean[:6], first[2:])
    assert not cem.mean[6:].any()
    with pytest.raises(ValueError, match='finite returns'):
        cem.plan(lambda c: np.full(len(c), np.nan))
    with pytest.raises(ValueError, match='elites'):
        CEMConfig(population=4, elites=5)


def test_deltas_become_absolute_targets():
    state = np.array([0.1, 0.6, 0.2, 0, 0, 0, 1, 0.9], np.float32)
    plans = np.zeros((2, 3, 4), np.float32)
    plans[0, :, 0] = 1.0                           # full speed +x: 0.04 m per frame
    plans[1, :, 3] = [-1, 0, 2]                    # the gripper: open, half, closed (2 is clipped to 1)
    out = deltas_to_targets(state, plans)
    np.testing.assert_allclose(out[0, :, 0], [0.14, 0.18, 0.22], atol=1e-6)
    np.testing.assert_allclose(out[:, :, 3:7], np.broadcast_to(state[3:7], (2, 3, 4)))
    np.testing.assert_allclose(out[1, :, 7], [1.0, 0.7, 0.4], atol=1e-6)


def test_the_oracle_restores_the_real_episode(sim):
    from rodyn_ros.sim.gym_env import MetaWorldPixelEnv

    seed = layout_seed(2000, 0)
    a, b = MetaWorldPixelEnv('push', horizon=10), MetaWorldPixelEnv('push', horizon=10)
    try:
        a.reset(seed=seed)
        b.reset(seed=seed)
        act = np.array([0.3, -0.2, 0.1, 0.5], np.float32)
        a.step(act)
        b.step(act)
        returns = SimulatorModel(a)(np.random.default_rng(0).uniform(-1, 1, (3, 4, 4)).astype(np.float32))
        assert returns.shape == (3,) and len(set(returns.round(6))) == 3     # the candidates differ
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
        assert ra == rb and np.array_equal(oa['rgb'], ob['rgb']) and np.array_equal(a.ee_state, b.ee_state)
    finally:
        a.close()
        b.close()


def test_tiny_experiment_writes_resumes_and_refuses_other_settings(sim, tmp_path):
    from tiny_models import write_tiny_checkpoints

    from rodyn_ros.model.checkpoint_kinds import load_world_model

    model = load_world_model(str(write_tiny_checkpoints(tmp_path / 'models')[0]), 'cpu')
    cfg = MPCRunConfig(tasks=['push'], layouts=2, max_frames=4, agreement_layouts=1,
                       planner=CEMConfig(population=3, elites=1, iterations=1))
    out = tmp_path / 'mpc'
    summary = run_experiment(cfg, out, progress=False, model=model)
    lines = (out / 'episodes.csv').read_text().splitlines()
    assert len(lines) == 1 + 2 * 3 and lines[0].startswith('variant,task,layout_seed,success')
    assert set(summary['push']) == {'oracle', 'world_model', 'random'}
    assert all(r['episodes'] == 2 and 0 <= r['wilson95'][0] <= r['wilson95'][1] <= 1 for r in summary['push'].values())
    assert (out / 'success.png').stat().st_size > 0 and '| push |' in (out / 'table.md').read_text()
    agree = json.loads((out / 'agreement.json').read_text())['push, actions x0.3']
    assert agree['states'] == 4 and agree['action_scale'] == 0.3 and len(agree['spearman_per_state']) == 4
    assert 'Spearman rho' in (out / 'table.md').read_text()
    run_experiment(cfg, out, progress=False, model=model)            # nothing left: no new rows
    assert len((out / 'episodes.csv').read_text().splitlines()) == 7
    with pytest.raises(ConfigError, match=r'holds an MPC run with other settings \(layouts, max_frames, planner;'):
        run_experiment(MPCRunConfig(tasks=['push'], layouts=3), out, progress=False, model=model)
    with pytest.raises(ValueError, match='seed_base 1'):
        MPCRunConfig(seed_base=1)


def test_agreement_only_scores_candidates_without_episodes(sim, tmp_path, capsys):
    """rodyn mpc --agreement-only: the diagnostic of the configured world model alone (no episodes.csv), its
    table written, reused on a rerun, and another config in the same folder refused."""
    from tiny_models import write_tiny_checkpoints

    from rodyn_ros.control.mpc import main

    wm = str(write_tiny_checkpoints(tmp_path / 'models')[0])
    out = tmp_path / 'agree'
    args = ['--out', str(out), '--agreement-only', '--set', 'tasks=[push]', '--set', 'agreement_layouts=1',
            '--set', 'planner.population=3', '--set', 'planner.elites=1', '--set', f'world_model={wm}']
    assert main(args) == 0
    agree = json.loads((out / 'agreement.json').read_text())
    assert set(agree) == {'push, actions x1', 'push, actions x0.3'} and agree['push, actions x1']['states'] == 4
    assert not (out / 'episodes.csv').exists() and '| push, actions x1 | 4 |' in (out / 'agreement.md').read_text()
    stamp = (out / 'agreement.json').stat().st_mtime_ns
    assert main(args) == 0 and (out / 'agreement.json').stat().st_mtime_ns == stamp   # reused, not recomputed
    capsys.readouterr()
    with pytest.raises(ConfigError, match='other settings'):
        main(args[:-2] + ['--set', 'planner.population=4'])
