"""rodyn synthesize: imagined episodes as long as their sources, provenance, the real / imagined filter,
resume after Ctrl-C, and the same frames from the same seed whatever the batch size.

A tiny world model (test/tiny_models.py: real modules, untrained weights) keeps most tests fast; one test
runs the bundled default checkpoint on one sample episode."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from child_process import restore_sigint
from numerics import FLOAT_ATOL, FLOAT_RTOL
from sample_paths import REPO, SAMPLE_DATASET
from tiny_models import write_tiny_checkpoints

from rodyn_ros.data.clip_dataset import ClipDataset, episode_splits
from rodyn_ros.data.clip_store import ClipStore
from rodyn_ros.model.checkpoint import read_meta
from rodyn_ros.synth.synthesize import SynthConfig, build_parser, parse_episodes, run, synthesize

T0 = 2   # the tiny and the default model's context frames


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
    wm, _ = write_tiny_checkpoints(tmp_path_factory.mktemp('tiny'))
    return wm


@pytest.fixture(scope='module')
def imagined(tiny, tmp_path_factory):
    """Source episodes 0 and 1 (27 and 28 frames), 2 samples each, 3 rows per batch (mixed lengths)."""
    out = tmp_path_factory.mktemp('synth') / 'imagined.zarr'
    summary = synthesize(SAMPLE_DATASET, tiny, out, SynthConfig(samples=2, batch=3, episodes=[0, 1]), progress=False)
    return out, summary


def assert_same_rows(a: dict, b: dict) -> None:
    """Two imagined episodes of one row (source, sample, seed): the same tokens, so images, masks and copied
    keys equal; depth and rewards are floats computed beside them, equal to numerics' tolerance (other batch
    sizes, another process, another thread count round them differently: test/numerics.py)."""
    assert set(a) == set(b)
    for k in a:
        if k in ('depth', 'reward'):
            np.testing.assert_allclose(a[k], b[k], rtol=FLOAT_RTOL, atol=FLOAT_ATOL, equal_nan=True, err_msg=k)
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_imagined_episodes_mirror_their_sources(tiny, imagined):
    out, summary = imagined
    src, im = ClipStore(SAMPLE_DATASET), ClipStore(out)
    assert im.n_episodes == 4 and summary['new_episodes'] == 4
    sha = read_meta(tiny, 'world_model')['sha256']
    seen = set()
    for i, info in enumerate(im.episodes):
        prov = info['provenance']
        s = prov['source_episode']
        seen.add((s, prov['sample_index']))
        assert info['imagined'] is True and info['source_kind'] == 'imagined'
        assert prov['checkpoint_sha256'] == sha and prov['seed'] == 0 and prov['real_context_frames'] == T0
        assert prov['source_uid'] == src.episodes[s]['uid']
        assert info['split'] == src.episodes[s]['split'] and info['task'] == src.episodes[s]['task']
        ep, real = im.episode(i), src.episode(s)
        assert len(ep['rgb']) == len(real['rgb'])                              # same length as the source
        for key in ('action', 'ee_pose', 'gripper', 'timestamp', 'intrinsics', 'camera_pose', 'mw_action'):
            np.testing.assert_array_equal(ep[key], real[key])
        np.testing.assert_array_equal(ep['source_reward'], real['reward'])
        np.testing.assert_array_equal(ep['rgb'][:T0], real['rgb'][:T0])      # the real context frames
        assert not np.array_equal(ep['rgb'][T0:], real['rgb'][T0:])
        np.testing.assert_array_equal(ep['imagined'], np.arange(len(ep['rgb'])) >= T0)
        assert ep['robot_mask_valid'].all() and not ep['object_mask_valid'][T0:].any()
        assert np.isfinite(ep['reward'][T0 - 1:]).all() and ep['reward'][-1] == 0   # the tiny model's reward head
    assert seen == {(0, 0), (0, 1), (1, 0), (1, 1)}
    a, b = im.episode(0), im.episode(1)                                        # two samples of one source
    assert not np.array_equal(a['rgb'][T0:], b['rgb'][T0:])


def test_real_imagined_filter_and_splits(imagined):
    out, _ = imagined
    both = [SAMPLE_DATASET, out]
    n = {o: len(ClipDataset(both, T0, 8, 'all', origin=o).episodes) for o in ('real', 'imagined', 'all')}
    assert n == {'real': 12, 'imagined': 4, 'all': 16}
    ds = ClipDataset(both, T0, 8, 'train', origin='imagined')
    assert all(ds.store.episodes[i]['imagined'] for i in ds.episodes)
    # an imagined episode without an explicit split follows its source's (split_key = the source uid)
    store = ds.store
    for i in range(12, 16):
        del store.episodes[i]['split']
    for s in range(12):
        del store.episodes[s]['split']
    splits = episode_splits(store, 0.3)
    side = {i: ('val' if i in splits['val'] else 'train') for i in range(16)}
    for i in range(12, 16):
        assert side[i] == side[store.episodes[i]['provenance']['source_episode']]
    with pytest.raises(ValueError, match='origin'):
        ClipDataset(both, T0, 8, 'all', origin='dreamed')


def test_same_seed_same_frames_whatever_the_batch(tiny, imagined, tmp_path):
    out, _ = imagined
    ref = ClipStore(out)
    alone = tmp_path / 'alone.zarr'
    synthesize(SAMPLE_DATASET, tiny, alone, SynthConfig(samples=2, batch=1, episodes=[1]), progress=False)
    one = ClipStore(alone)
    by_key = {e['uid']: i for i, e in enumerate(ref.episodes)}
    for i, info in enumerate(one.episodes):
        a, b = one.episode(i), ref.episode(by_key[info['uid']])
        assert_same_rows(a, b)                                   # batch 1 vs batch 3
    other = tmp_path / 'seed1.zarr'
    synthesize(SAMPLE_DATASET, tiny, other, SynthConfig(samples=1, batch=1, episodes=[1], seed=1), progress=False)
    s1 = ClipStore(other)
    assert s1.episodes[0]['provenance']['seed'] == 1
    assert not np.array_equal(s1.episode(0)['rgb'][T0:], one.episode(0)['rgb'][T0:])


def test_parallel_decoding_rows_are_batch_independent_and_recorded(tiny, tmp_path):
    """decode_passes on a parallel-decoding checkpoint: the same rows whatever the batch, the decoding in the
    uid and the provenance (a rerun token by token into the same store adds new episodes), and a checkpoint
    without the query stream is refused."""
    from rodyn_ros.config import ConfigError

    par, _ = write_tiny_checkpoints(tmp_path / 'par', parallel_decoding=True)
    cfg = dict(samples=2, episodes=[0, 1], decode_passes=1)
    synthesize(SAMPLE_DATASET, par, tmp_path / 'b3.zarr', SynthConfig(batch=3, **cfg), progress=False)
    synthesize(SAMPLE_DATASET, par, tmp_path / 'b1.zarr', SynthConfig(batch=1, **cfg), progress=False)
    b3, b1 = ClipStore(tmp_path / 'b3.zarr'), ClipStore(tmp_path / 'b1.zarr')
    by_key = {e['uid']: i for i, e in enumerate(b3.episodes)}
    assert len(by_key) == 4 and all(u.endswith(':passes1') for u in by_key)
    for i, info in enumerate(b1.episodes):
        assert info['provenance']['decode_passes'] == 1 and info['provenance']['slide'] == 'imagined'
        assert_same_rows(b1.episode(i), b3.episode(by_key[info['uid']]))
    summary = synthesize(SAMPLE_DATASET, par, tmp_path / 'b3.zarr', SynthConfig(samples=1, episodes=[0]),
                         progress=False)
    assert summary['new_episodes'] == 1 and ClipStore(tmp_path / 'b3.zarr').n_episodes == 5
    # an anchored slide is part of the uid too ('imagined' keeps the uids of the stores made before anchoring)
    summary = synthesize(SAMPLE_DATASET, par, tmp_path / 'b3.zarr', SynthConfig(**cfg, slide='anchored'),
                         progress=False)
    assert summary['new_episodes'] == 4
    assert sum(e['uid'].endswith(':passes1:anchored') for e in ClipStore(tmp_path / 'b3.zarr').episodes) == 4
    with pytest.raises(ConfigError, match='slide'):
        SynthConfig(slide='observed')
    with pytest.raises(ConfigError, match='parallel_decoding'):
        synthesize(SAMPLE_DATASET, tiny, tmp_path / 'no.zarr', SynthConfig(**cfg), progress=False)


def test_resume_after_ctrl_c_skips_finished_episodes(tiny, imagined, tmp_path):
    out = tmp_path / 'resumed.zarr'
    argv = ['--data', str(SAMPLE_DATASET), '--checkpoint', str(tiny), '--out', str(out), '--episodes', '0-3',
            '--batch', '1', '--no-progress', '--threads', '1']
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'PYTHONPATH': str(REPO)}
    code = 'import sys; from rodyn_ros.synth.synthesize import build_parser, run; ' \
           'sys.exit(run(build_parser().parse_args(sys.argv[1:])))'
    proc = subprocess.Popen([sys.executable, '-c', code, *argv], env=env, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=restore_sigint)
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and proc.poll() is None:   # Ctrl-C once one episode is committed
            if (out / '.zgroup').is_file() and ClipStore(out).n_episodes >= 1:
                proc.send_signal(signal.SIGINT)
                break
            time.sleep(0.05)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert 'run the same command again' in err
    done = ClipStore(out).n_episodes
    assert 1 <= done < 4
    first = [e['uid'] for e in ClipStore(out).episodes]
    assert run(build_parser().parse_args(argv)) == 0
    store = ClipStore(out)
    uids = [e['uid'] for e in store.episodes]
    assert len(uids) == 4 and len(set(uids)) == 4 and uids[:done] == first
    assert sorted(e['provenance']['source_episode'] for e in store.episodes) == [0, 1, 2, 3]
    ref = ClipStore(imagined[0])                       # resumed rows equal the uninterrupted batched run's
    by_key = {e['uid']: i for i, e in enumerate(ref.episodes)}
    shared = [i for i, u in enumerate(uids) if u in by_key]
    assert len(shared) == 2
    for i in shared:
        assert_same_rows(store.episode(i), ref.episode(by_key[uids[i]]))   # a child at 1 thread vs here
    again = synthesize(SAMPLE_DATASET, tiny, out, SynthConfig(episodes=[0, 1, 2, 3]), progress=False)
    assert again['new_episodes'] == 0 and again['skipped_rows'] == 4


def test_default_checkpoint_on_a_sample_episode(tmp_path):
    out = tmp_path / 'default.zarr'
    summary = synthesize(SAMPLE_DATASET, None, out, SynthConfig(samples=1, episodes=[4]), progress=False)
    assert summary['checkpoint_sha256'] == read_meta(REPO / 'models/default/world_model')['sha256']
    src, im = ClipStore(SAMPLE_DATASET), ClipStore(out)
    ep, real = im.episode(0), src.episode(4)
    assert len(ep['rgb']) == len(real['rgb']) and im.episodes[0]['task'] == 'hammer'
    assert 'models/default/world_model' in im.episodes[0]['provenance']['checkpoint']
    # the imagined frames are a scene, not noise: depth mostly valid and near the real one, mask arm-sized
    d, dr = ep['depth'][T0:], real['depth'][T0:]
    both = np.isfinite(d) & np.isfinite(dr)
    assert both.mean() > 0.8 and np.median(np.abs(d[both] - dr[both])) < 0.05
    assert 0.02 < ep['robot_mask'][T0:].mean() < 0.4
    assert np.isfinite(ep['reward'][T0 - 1:]).all()
    # reward alignment: reward[t] (t >= T0 - 1) is the head's reading of the step that imagines frame t + 1,
    # i.e. the transition t -> t+1 as in the source store. The same row stepped here (its recorded seed, the
    # same chunks) gives the same frames, and its step rewards land at reward[T0 - 1:] — not one frame early
    # or late. That a step's reward is the transition into its frame, against the store's real rewards, is
    # test_rewards.py's (an imagined episode this long drifts too far from the real one to score it there).
    import torch

    from rodyn_ros.model.checkpoint_kinds import load_world_model
    from rodyn_ros.model.rollout import CONTEXT_KEYS
    from rodyn_ros.synth.synthesize import RowSeededSession

    prov = im.episodes[0]['provenance']
    assert prov['context_masks'] == 'store'                       # the context as the store holds it
    wm = load_world_model(REPO / 'models/default/world_model')
    session = RowSeededSession(wm, {k: torch.from_numpy(np.asarray(real[k][:T0]))[None] for k in CONTEXT_KEYS},
                               [prov['row_seed']], prov['temperature'], prov['top_k'])
    n, chunk = len(real['rgb']), wm.transformer.cfg.max_future_frames
    acts = torch.from_numpy(real['action'][T0 - 1:n - 1][None])
    parts = [session.step(acts[:, k:k + chunk]) for k in range(0, n - T0, chunk)]
    rgb, rew = (torch.cat([getattr(p, f) for p in parts], 2)[0, 0].numpy() for f in ('rgb', 'reward'))
    np.testing.assert_array_equal(ep['rgb'][T0:], rgb)           # the same sample: the same tokens
    np.testing.assert_allclose(ep['reward'][T0 - 1:n - 1], rew, rtol=FLOAT_RTOL, atol=FLOAT_ATOL)
    for wrong in (ep['reward'][T0:n], ep['reward'][T0 - 2:n - 2]):   # one frame late, one early
        assert not np.allclose(wrong, rew, rtol=1e-3, atol=1e-3)


def test_bad_requests_say_what_is_wrong(tiny, tmp_path):
    from rodyn_ros.config import ConfigError
    from rodyn_ros.data.clip_store import ClipStoreError

    assert parse_episodes('0,3,5-7') == [0, 3, 5, 6, 7]
    with pytest.raises(ConfigError, match='--episodes'):
        parse_episodes('a-b')
    with pytest.raises(ClipStoreError, match='out of range'):
        synthesize(SAMPLE_DATASET, tiny, tmp_path / 'x.zarr', SynthConfig(episodes=[99]), progress=False)
    with pytest.raises(ClipStoreError, match='source store'):
        synthesize(SAMPLE_DATASET, tiny, SAMPLE_DATASET, SynthConfig(episodes=[0]), progress=False)
    with pytest.raises(ConfigError, match='samples'):
        SynthConfig(samples=0)
    assert not Path(tmp_path / 'x.zarr').exists() or ClipStore(tmp_path / 'x.zarr').n_episodes == 0


def test_recorded_future_masks_guide_the_imagination_and_are_recorded(tiny, tmp_path):
    """future_masks 'recorded': the rows equal a session stepped with the source's masks as known future masks,
    differ from the predicted-mask rows, and say so in their uid and provenance; a source frame without a mask
    is refused by name."""
    import torch

    from rodyn_ros.config import ConfigError
    from rodyn_ros.model.checkpoint_kinds import load_world_model
    from rodyn_ros.model.rollout import CONTEXT_KEYS
    from rodyn_ros.synth.synthesize import Job, RowSeededSession, _recorded_masks

    out = tmp_path / 'rec.zarr'
    synthesize(SAMPLE_DATASET, tiny, out, SynthConfig(episodes=[0], future_masks='recorded'), progress=False)
    synthesize(SAMPLE_DATASET, tiny, out, SynthConfig(episodes=[0]), progress=False)
    im = ClipStore(out)
    assert im.n_episodes == 2
    rec = next(i for i, e in enumerate(im.episodes) if e['uid'].endswith(':recorded-masks'))
    prov = im.episodes[rec]['provenance']
    assert prov['future_masks'] == 'recorded' and im.episodes[1 - rec]['provenance']['future_masks'] == 'predicted'
    real, ep = ClipStore(SAMPLE_DATASET).episode(0), im.episode(rec)
    wm = load_world_model(tiny)
    session = RowSeededSession(wm, {k: torch.from_numpy(np.asarray(real[k][:T0]))[None] for k in CONTEXT_KEYS},
                               [prov['row_seed']], prov['temperature'], prov['top_k'])
    n, chunk = len(real['rgb']), wm.transformer.cfg.max_future_frames
    acts = torch.from_numpy(real['action'][T0 - 1:n - 1][None])
    masks = torch.from_numpy((real['robot_mask'][T0:n] > 0).astype(np.float32))[None]
    parts = [session.step(acts[:, k:k + chunk], masks[:, k:k + chunk]) for k in range(0, n - T0, chunk)]
    np.testing.assert_array_equal(ep['rgb'][T0:], torch.cat([p.rgb for p in parts], 2)[0, 0].numpy())
    assert not np.array_equal(ep['rgb'][T0:], im.episode(1 - rec)['rgb'][T0:])
    hole = {k: np.asarray(v) for k, v in real.items()}
    hole['robot_mask_valid'] = hole['robot_mask_valid'].copy()
    hole['robot_mask_valid'][T0 + 3] = False
    with pytest.raises(ConfigError, match=rf'episode 0 has no robot mask in frame\(s\) \[{T0 + 3}\]'):
        _recorded_masks({0: hole}, [Job(0, 0, 'u', n)], T0, n - T0)
    with pytest.raises(ConfigError, match='future_masks'):
        SynthConfig(future_masks='rendered')
