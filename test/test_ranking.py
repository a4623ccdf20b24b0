"""rodyn eval-ranking: Spearman's rho against scipy, held-out layout seeds, and one tiny end-to-end run (real
noisy scripted episodes, their actions replayed through a tiny real world model)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats
from tiny_models import write_tiny_checkpoints

from rodyn_ros.config import ConfigError
from rodyn_ros.eval.ranking import RankingConfig, average_ranks, held_out_seeds, spearman, training_layout_seeds


def test_spearman_matches_scipy_with_and_without_ties():
    rng = np.random.default_rng(0)
    cases = [([1, 2, 3, 4, 5], [5, 6, 7, 8, 7]),
             ([3, 1, 2], [1, 2, 3]),
             ([0, 0, 1, 1, 1, 0], [2.5, 1.0, 7.0, 3.0, 9.0, 0.5]),       # a binary side (success), ties
             (rng.normal(size=40), rng.normal(size=40)),
             (np.round(rng.normal(size=30), 1), np.round(rng.normal(size=30), 1))]
    for a, b in cases:
        assert spearman(a, b) == pytest.approx(stats.spearmanr(a, b).statistic, abs=1e-12)
    np.testing.assert_array_equal(average_ranks([10, 20, 20, 5]), [2, 3.5, 3.5, 1])
    assert spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert np.isnan(spearman([1, 1, 1], [1, 2, 3])) and np.isnan(spearman([1, 2], [2, 1]))
    with pytest.raises(ValueError, match='equal-length'):
        spearman([1, 2, 3], [1, 2])


def test_held_out_layouts_are_not_training_layouts():
    train = training_layout_seeds(1, 50, 5)      # the default checkpoint's rodyn sim --seed 1 store
    assert len(train) == 55 and 200000 in train and 200009 in train and 200098 in train
    seeds = held_out_seeds(RankingConfig())
    assert seeds == [1400001, 1400003] and not set(seeds) & train
    with pytest.raises(ConfigError, match='layouts of the training store'):
        held_out_seeds(RankingConfig(layout_base_seed=1))
    with pytest.raises(ConfigError, match='action_modes'):
        RankingConfig(action_modes=['teleport'])


def test_tiny_ranking_run_end_to_end(sim, tmp_path):
    from rodyn_ros.eval.ranking import build_parser, run
    wm, _ = write_tiny_checkpoints(tmp_path / 'ckpt', resolution=32)
    cfg = tmp_path / 'ranking.yaml'
    cfg.write_text('tasks: [drawer-open]\nsigmas: [0.0, 0.5, 1.0]\nlayouts: 1\nbatch: 2\n')
    out = tmp_path / 'out'
    assert run(build_parser().parse_args(['--config', str(cfg), '--checkpoint', str(wm), '--horizon', '5',
                                          '--out', str(out), '--no-progress'])) == 0
    rep = json.loads((out / 'results.json').read_text())
    eps = rep['episodes']
    assert [(e['task'], e['layout_seed'], e['sigma']) for e in eps] == [('drawer-open', 1400001, s)
                                                                        for s in (0.0, 0.5, 1.0)]
    assert rep['scored_transitions'] == 5 - (rep['context_frames'] - 1)
    real = [e['real_return'] for e in eps]
    assert real[0] > 0 and len(set(real)) == 3                     # the noise changed what happened
    for mode in ('absolute', 'delta'):
        row = next(r for r in rep['rows'] if r['task'] == 'drawer-open' and r['mode'] == mode)
        imag = [e[f'imagined_return_{mode}'] for e in eps]
        assert row['n'] == 3 and np.isfinite(imag).all()
        assert row['rho_return'] == pytest.approx(stats.spearmanr(imag, real).statistic, abs=1e-9)
    assert '| drawer-open | absolute | 3 |' in (out / 'ranking.md').read_text()
    bad = tmp_path / 'bad.yaml'
    bad.write_text('layout_base_seed: 1\n')
    assert run(build_parser().parse_args(['--config', str(bad), '--checkpoint', str(wm), '--no-progress'])) == 2
