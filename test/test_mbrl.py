"""rodyn mbrl: the real/imagined batch mix, the replay's n-step targets and windows, and one short MBPO run
end to end (real env, imagined rollouts through a tiny real world model, a fine-tune step, eval CSV, PNG)."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from tiny_models import write_tiny_checkpoints

from rodyn_ros.config import load_config
from rodyn_ros.paths import config_path
from rodyn_ros.rl.drqv2 import DrQConfig, DrQV2Agent, RandomShiftsAug
from rodyn_ros.rl.replay import EpisodeReplay, mixed_batch, pixel_channels


def fake_obs(value: float, res: int = 8) -> dict[str, np.ndarray]:
    """A synthetic observation whose every pixel and state entry encodes `value` (to track frames)."""
    return {'rgb': np.full((res, res, 3), int(value) % 256, np.uint8), 'depth': np.full((res, res), 0.5, np.float32),
            'robot_mask': np.zeros((res, res), np.float32), 'ee_state': np.full(8, value, np.float32)}


def filled_replay(episodes: int = 2, steps: int = 6, nstep: int = 3, gamma: float = 0.9, offset: int = 0):
    rb = EpisodeReplay(1000, frame_stack=2, nstep=nstep, gamma=gamma)
    for e in range(episodes):
        base = offset + 100 * e
        rb.start_episode(fake_obs(base))
        for t in range(steps):
            rb.add(np.full(4, t / 10, np.float32), float(t + 1), fake_obs(base + t + 1))
    return rb


def test_nstep_targets_and_frame_stacks():
    rb = filled_replay(episodes=1, steps=6, nstep=3, gamma=0.9)
    assert len(rb) == 6 and rb.frames == 7
    b = rb.sample(256, np.random.default_rng(0))
    t = b['state'][:, 0].astype(int)                       # state encodes the frame index
    m = np.minimum(3, 6 - t)
    want = np.array([sum(0.9 ** i * (tt + 1 + i) for i in range(mm)) for tt, mm in zip(t, m)])
    np.testing.assert_allclose(b['reward'], want, rtol=1e-5)
    np.testing.assert_allclose(b['discount'], 0.9 ** m, rtol=1e-6)
    np.testing.assert_array_equal(b['next_state'][:, 0], t + m)
    assert b['pixels'].shape == (256, pixel_channels(2, True), 8, 8)
    np.testing.assert_array_equal(b['pixels'][:, 0, 0, 0], np.maximum(t - 1, 0))   # older frame, clamped at 0
    np.testing.assert_array_equal(b['pixels'][:, 4, 0, 0], t)                      # newest frame's red
    assert (b['pixels'][:, 3] == 50).all()                                          # depth 0.5 m in cm


def test_mixed_batch_honours_the_ratio():
    real, imagined = filled_replay(), filled_replay(offset=1000)
    rng = np.random.default_rng(0)
    for ratio, want in ((0.0, 0), (0.25, 8), (0.5, 16), (1.0, 32)):
        b = mixed_batch(real, imagined, 32, ratio, rng)
        assert b['imagined'].sum() == want and len(b['reward']) == 32
        from_imagined = b['state'][:, 0] >= 1000
        np.testing.assert_array_equal(from_imagined, b['imagined'])
    empty = EpisodeReplay(10, 2, 3)
    assert mixed_batch(real, empty, 32, 0.5, rng)['imagined'].sum() == 0          # nothing imagined yet
    with pytest.raises(ValueError, match='ratio'):
        mixed_batch(real, imagined, 32, 1.5, rng)


def test_agent_update_moves_the_critic():
    cfg = DrQConfig(channels=8, strides=[2, 2], feature_dim=16, hidden_dim=32, lr=1e-3)
    agent = DrQV2Agent(pixel_channels(2, True), 8, 8, 4, cfg, seed=0)
    rb = filled_replay()
    x = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).view(2, 3, 8, 8)
    assert RandomShiftsAug(0)(x) is x
    a = agent.act(rb.sample(4, np.random.default_rng(1))['pixels'], np.zeros((4, 8)), 0, eval_mode=False)
    assert a.shape == (4, 4) and np.abs(a).max() <= 1.0
    losses = [agent.update(rb.sample(16, np.random.default_rng(i)), 0)['critic_loss'] for i in range(30)]
    assert np.mean(losses[-5:]) < np.mean(losses[:5])


def test_one_mbpo_run_end_to_end(sim, tmp_path):
    from rodyn_ros.model.checkpoint_kinds import load_world_model
    from rodyn_ros.rl.mbrl import MBRLConfig, run_mbrl

    wm, _ = write_tiny_checkpoints(tmp_path / 'ckpt', resolution=32)
    over = {'checkpoint': str(wm), 'out': str(tmp_path / 'out'), 'total_frames': 16, 'episode_horizon': 6,
            'seed_frames': 4, 'batch_size': 8, 'update_every': 4, 'frame_stack': 2,
            'agent': {'channels': 8, 'strides': [2, 2], 'feature_dim': 16, 'hidden_dim': 32},
            'imagination': {'start_frames': 8, 'every': 8, 'rollouts': 2, 'horizon': 3, 'ratio': 0.5},
            'finetune': {'enabled': True, 'start_frames': 8, 'every': 8, 'batch': 2, 'future_frames': 2},
            'eval': {'every': 8, 'episodes': 1}}
    cfg = load_config(MBRLConfig, config_path('mbrl_cpu.yaml'), over)
    before = {k: v.clone() for k, v in load_world_model(wm).transformer.state_dict().items()}
    summary = run_mbrl(cfg, progress=False)
    with open(tmp_path / 'out' / 'curves.csv') as f:
        rows = list(csv.DictReader(f))
    assert [(r['run'], int(r['frames'])) for r in rows] == [('mbrl', 0), ('mbrl', 8), ('mbrl', 16),
                                                             ('real_only', 0), ('real_only', 8), ('real_only', 16)]
    mb, base = summary['runs']['mbrl'], summary['runs']['real_only']
    assert mb['imagined_transitions'] == 2 * 2 * 3             # rounds at frames 8 and 16
    assert base['imagined_transitions'] == 0 and mb['finetune_steps'] == 2
    assert mb['updates'] == base['updates'] == 3               # frames 8, 12, 16
    assert all(0.0 <= float(r['success_rate']) <= 1.0 for r in rows)
    png = (tmp_path / 'out' / 'learning_curve.png').read_bytes()
    assert png[:8] == b'\x89PNG\r\n\x1a\n'
    assert json.loads((tmp_path / 'out' / 'summary.json').read_text())['eval_layout_seeds'] == [2600001]
    assert mb['resolution'] == base['resolution'] == 32 and np.isfinite(mb['last_finetune_loss'])
    after = load_world_model(wm).transformer.state_dict()   # on disk untouched: the run tunes its loaded copy
    assert all(torch.equal(before[k], after[k]) for k in before)
