"""The reward head, measured: predicted vs real step reward on held-out windows (`rodyn eval-rewards`, and the
reward section of `rodyn evaluate`), on a tiny world model trained for a few steps on the sample store."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from sample_paths import SAMPLE_DATASET
from test_world_model import TINY_TOK, tiny_world_model

from rodyn_ros.config import load_config, to_dict
from rodyn_ros.data.clip_dataset import ClipDataset
from rodyn_ros.eval.rewards import evaluate_rewards, markdown, scores
from rodyn_ros.model import checkpoint as ckpt
from rodyn_ros.model.checkpoint_kinds import load_world_model
from rodyn_ros.model.tokenizer import Tokenizer, TokenizerConfig
from rodyn_ros.train.ar import ARRunConfig, train
from rodyn_ros.train.reconstruction import TokenizerRunConfig


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
    """A random tiny tokenizer and a tiny world model (with its reward head) trained 20 steps on its tokens."""
    root = tmp_path_factory.mktemp('rewards')
    tcfg = TokenizerRunConfig(model=TokenizerConfig(**TINY_TOK))
    tcfg.model.depth_mean, tcfg.model.depth_std = 1.2, 0.3
    tok = Tokenizer(tcfg.model)
    ckpt.save(root / 'tok' / 'tokenizer', 'tokenizer', to_dict(tcfg),
              {f'model.{k}': v for k, v in tok.state_dict().items()})
    cfg = load_config(ARRunConfig, overrides={
        'model.width': 32, 'model.depth': 2, 'model.heads': 2, 'model.max_future_frames': 4,
        'train.tokenizer': str(root / 'tok' / 'tokenizer'), 'train.future_frames': 4, 'train.steps': 20,
        'train.batch_size': 8, 'train.lr': 3e-3, 'train.warmup_steps': 5, 'train.val_every': 20,
        'train.ckpt_every': 20, 'train.device': 'cpu', 'train.val_batches': 1})
    train(cfg, SAMPLE_DATASET, root / 'ar', progress=False)
    return root / 'ar' / 'world_model'


def test_scores_match_numpy():
    rng = np.random.default_rng(0)
    real = rng.normal(size=50)
    pred = real * 0.5 + rng.normal(size=50) * 0.3
    s = scores(pred, real)
    assert s['pearson_r'] == pytest.approx(np.corrcoef(pred, real)[0, 1])
    assert s['mae'] == pytest.approx(np.abs(pred - real).mean()) and s['n'] == 50
    assert s['mae_mean_baseline'] == pytest.approx(np.abs(real - real.mean()).mean())
    assert np.isnan(scores(np.ones(5), real[:5])['pearson_r'])          # a constant prediction has no r


def test_reward_report_per_task_on_held_out_windows(trained):
    wm = load_world_model(trained)
    rep = evaluate_rewards(wm, SAMPLE_DATASET, 'val', horizon=4, max_windows=6, samples=1)
    assert rep['available'] and rep['windows'] == 6 and rep['horizon'] == 4
    ds = ClipDataset(SAMPLE_DATASET, 2, 4, 'val', stride=6, keys=['reward'])
    idx = [round(i * (len(ds) - 1) / 5) for i in range(6)]
    real = {}
    for i in idx:                                  # the real rewards, read independently from the store
        task = ds.store.episodes[int(ds[i]['episode'])]['task']
        real.setdefault(task, []).extend(ds[i]['reward'][1:5].tolist())
    for reading in ('teacher_forced', 'imagined'):
        r = rep[reading]
        assert set(r['tasks']) == set(real) and r['all']['n'] == 24
        for task, vals in real.items():
            assert r['tasks'][task]['real_mean'] == pytest.approx(np.mean(vals), rel=1e-5)
        assert np.isfinite(r['all']['mae']) and -1 <= r['all']['pearson_r'] <= 1
    table = markdown(rep)
    assert 'Pearson r' in table and '| imagined | all |' in table


def test_not_available_without_a_reward_head():
    rep = evaluate_rewards(tiny_world_model(reward_head=False), SAMPLE_DATASET)
    assert not rep['available'] and 'no reward head' in rep['reason']
    assert markdown(rep).startswith('Reward head: not available')


def test_cli_eval_rewards_and_evaluate_report_rewards(trained, tmp_path):
    from rodyn_ros.cli import main

    assert main(['eval-rewards', '--checkpoint', str(trained), '--data', str(SAMPLE_DATASET), '--horizon', '4',
                 '--max-windows', '2', '--no-imagined', '--out', str(tmp_path / 'r')]) == 0
    rep = json.loads((tmp_path / 'r' / 'rewards.json').read_text())
    assert rep['available'] and 'imagined' not in rep and rep['teacher_forced']['all']['n'] == 8
    assert (tmp_path / 'r' / 'rewards.md').read_text().startswith('Reward head:')
    assert main(['evaluate', '--checkpoint', str(trained), '--data', str(SAMPLE_DATASET), '--horizon', '2',
                 '--samples', '1', '--max-windows', '2', '--no-action-following', '--out', str(tmp_path / 'e'),
                 '--no-progress']) == 0
    res = json.loads((tmp_path / 'e' / 'results.json').read_text())
    assert res['reward']['available'] and res['reward']['imagined']['all']['n'] == 4
    assert 'Reward head: predicted vs real' in (tmp_path / 'e' / 'table.md').read_text()


# -- alignment on the bundled default checkpoint ----------------------------------------------------------
# The store's reward[t] is the reward of the transition from frame t to frame t+1 (eval.rewards), so the
# reward a path returns for the step that imagines frame t must match the store's reward[t - 1]. The head is
# a trained regressor, not exact, and Meta-World's shaped rewards are smooth (lag-1 autocorrelation ~0.87):
# over all windows its MAE against the aligned real rewards is only ~0.91x the MAE against them shifted by
# one transition. Where the real reward changes (the windows picked below) a shift costs much more: measured
# ~0.53-0.55 (rollout over three seeds, the env's own seed); a path that takes the reward of the previous or
# the next transition reads ~1.8x. ALIGNED_RATIO leaves room for sampling noise between the two.
ALIGNED_RATIO = 0.8
T0, H, WINDOWS = 2, 2, 24        # the default model's context frames; steps per window; windows


def alignment_errors(pred: np.ndarray, real: list[np.ndarray], first: np.ndarray) -> dict[int, float]:
    """MAE of predicted rewards (W, K) against the real ones of windows whose first predicted transition is
    real[w][first[w]], read as they are (0) and shifted by one transition (-1: the previous, +1: the next)."""
    out = {}
    for shift in (-1, 0, 1):
        q = np.stack([real[w][f + shift:f + shift + pred.shape[1]] for w, f in enumerate(first)])
        out[shift] = float(np.abs(pred - q).mean())
    return out


def assert_aligned(pred: np.ndarray, real: list[np.ndarray], first: np.ndarray, what: str) -> None:
    e = alignment_errors(pred, real, first)
    assert e[0] <= ALIGNED_RATIO * min(e[-1], e[1]), f'{what}: reward MAE aligned {e[0]:.3f}, shifted {e}'


def informative_windows(rewards: list[np.ndarray], n: int, horizon: int) -> list[tuple[int, int]]:
    """(episode, s) of the n windows (T0 context frames from row s, then `horizon` transitions) where the real
    reward changes most around the predicted transitions (symmetric in the two shift directions). s >= 1 and
    one row to spare at the end, so a shifted reading stays inside the episode."""
    def change(r, f):
        return abs(r[f + 1] - r[f]) + abs(r[f] - r[f - 1])
    cands = [(sum(change(r, s + T0 - 1 + k) for k in range(horizon)), e, s)
             for e, r in enumerate(rewards) for s in range(1, len(r) - T0 - horizon)]
    return [(e, s) for _, e, s in sorted(cands, reverse=True)[:n]]


@pytest.fixture(scope='module')
def default_windows():
    """The bundled world model and the informative real windows of the sample store: T0 context frames, the
    recorded actions of the next H transitions, the episodes' real rewards, the first predicted transition."""
    from rodyn_ros.data.clip_store import ClipStore
    from rodyn_ros.paths import model_path

    wm = load_world_model(model_path('default/world_model'))
    assert wm.context_frames == T0 and wm.transformer.reward is not None
    store = ClipStore(SAMPLE_DATASET)
    eps = [store.episode(i) for i in range(store.n_episodes)]
    wins = informative_windows([ep['reward'] for ep in eps], WINDOWS, H)
    ctx = {k: torch.from_numpy(np.stack([np.asarray(eps[i][k][s:s + T0]) for i, s in wins]))
           for k in ('rgb', 'depth', 'robot_mask', 'robot_mask_valid', 'ee_pose', 'gripper')}
    plan = torch.from_numpy(np.stack([eps[i]['action'][s + T0 - 1:s + T0 - 1 + H] for i, s in wins]))
    real = [eps[i]['reward'] for i, _ in wins]
    first = np.array([s + T0 - 1 for _, s in wins])     # the transition out of the newest context frame
    return wm, ctx, plan, real, first


@pytest.fixture(scope='module')
def default_rollout(default_windows):
    wm, ctx, plan, *_ = default_windows
    return wm.rollout(ctx, plan, top_k=100, seed=0).reward[:, 0].numpy()


def test_rollout_rewards_are_aligned_with_the_stores_transitions(default_windows, default_rollout):
    _, _, _, real, first = default_windows
    assert_aligned(default_rollout, real, first, 'rollout()')
    # the check has teeth: the same predictions taken for one transition earlier or later fail it
    for wrong in (first - 1, first + 1):
        with pytest.raises(AssertionError, match='reward MAE'):
            assert_aligned(default_rollout, real, wrong, 'shifted')


def test_stepwise_rewards_are_the_rollouts_and_aligned(default_windows, default_rollout):
    """RolloutSession.step, one action at a time: step k's reward is the transition into its frame, the same
    as rollout()'s (the same seed: the same tokens, the same head inputs)."""
    from numerics import FLOAT_ATOL, FLOAT_RTOL

    wm, ctx, plan, real, first = default_windows
    session = wm.start(ctx, top_k=100, seed=0)
    steps = np.concatenate([session.step(plan[:, k:k + 1]).reward[:, 0].numpy() for k in range(H)], 1)
    np.testing.assert_allclose(steps, default_rollout, rtol=FLOAT_RTOL, atol=FLOAT_ATOL)
    assert_aligned(steps, real, first, 'RolloutSession.step')


def test_gym_env_rewards_are_aligned(default_windows):
    """WorldModelVectorEnv from the real contexts, stepped with the recorded actions: the reward step() returns
    is the transition into the observation it returns (its own seed: an independent sample)."""
    from rodyn_ros.envs.world_model_env import WorldModelVectorEnv

    wm, ctx, plan, real, first = default_windows
    env = WorldModelVectorEnv(wm, num_envs=len(first), horizon=H + 1, top_k=100)
    env.reset(seed=0, options={'context': {k: v.numpy() for k, v in ctx.items()}})
    got = np.stack([env.step(plan[:, k].numpy())[1] for k in range(H)], 1)
    env.close()
    assert_aligned(got, real, first, 'WorldModelVectorEnv.step')
