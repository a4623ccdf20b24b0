"""The reward head, measured: predicted vs real step reward on held-out windows (`rodyn eval-rewards`, and the
reward section of `rodyn evaluate`), on a tiny world model trained for a few steps on the sample store."""
from __future__ import annotations

import json

import numpy as np
import pytest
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
