"""The clip store: layout, crash-safe appends, statistics, window reader and episode split."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from child_process import restore_sigint
from sample_paths import SAMPLE_DATASET

from rodyn_ros.data.actions import ACTION_DEFINITION, ACTION_NAMES
from rodyn_ros.data.clip_dataset import ClipDataset, episode_splits
from rodyn_ros.data.clip_store import ClipStore, ClipStoreError

REPO = Path(__file__).resolve().parents[1]


def episode(n, seed=0, size=16):
    rng = np.random.default_rng(seed)
    pose = np.zeros((n, 7), np.float32)
    pose[:, :3] = rng.normal(size=(n, 3))
    pose[:, 6] = 1
    return {
        'rgb': rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8),
        'depth': rng.uniform(0.3, 2.0, (n, size, size)).astype(np.float32),
        'robot_mask': np.zeros((n, size, size), np.uint8), 'robot_mask_valid': np.zeros(n, bool),
        'object_mask': np.zeros((n, size, size), np.uint8), 'object_mask_valid': np.zeros(n, bool),
        'ee_pose': pose, 'gripper': rng.uniform(size=n).astype(np.float32),
        'action': np.concatenate([pose, np.ones((n, 1), np.float32)], 1),
        'timestamp': np.arange(n, dtype=np.int64) * 100_000_000 + seed * 10**12,
        'intrinsics': np.tile(np.float32([20, 20, 8, 8]), (n, 1)),
    }


def new_store(path, size=16):
    return ClipStore.create(path, resolution=(size, size), rate_hz=10.0, action_names=ACTION_NAMES,
                            action_definition=ACTION_DEFINITION, chunk_frames=4)


def test_layout_is_diffusion_policy_replay_buffer_compatible(tmp_path):
    store = new_store(tmp_path / 's.zarr')
    store.append_episode(episode(12, 0), {'uid': 'a'})
    store.append_episode(episode(7, 1), {'uid': 'b'})
    root = zarr.open(str(tmp_path / 's.zarr'), mode='r')       # what ReplayBuffer.create_from_path does
    assert root['meta/episode_ends'][:].tolist() == [12, 19]
    assert root['data/rgb'].shape == (19, 16, 16, 3) and root['data/rgb'].chunks == (4, 16, 16, 3)
    np.testing.assert_array_equal(root['data/ee_pose'][12:], episode(7, 1)['ee_pose'])
    assert root.attrs['action_definition'] == ACTION_DEFINITION


def test_stats_aggregate_over_episodes(tmp_path):
    store = new_store(tmp_path / 's.zarr')
    a, b = episode(12, 0), episode(7, 1)
    store.append_episode(a, {})
    store.append_episode(b, {})
    both = np.concatenate([a['ee_pose'], b['ee_pose']])
    st = ClipStore(tmp_path / 's.zarr').stats
    np.testing.assert_allclose(st['ee_pose']['mean'], both.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st['ee_pose']['std'], both.std(0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(st['action']['max'], np.concatenate([a['action'], b['action']]).max(0))
    d = np.concatenate([a['depth'], b['depth']])
    assert st['depth']['mean'][0] == pytest.approx(d.mean(), rel=1e-5) and st['depth']['valid_fraction'] == 1.0


def test_interrupted_append_leaves_no_half_episode(tmp_path, monkeypatch):
    path = tmp_path / 's.zarr'
    store = new_store(path)
    store.append_episode(episode(12, 0), {'uid': 'a'})
    real_put = store.meta.attrs.put

    def die(_):
        raise KeyboardInterrupt   # the process dies after writing rows, before the commit

    monkeypatch.setattr(store.meta.attrs, 'put', die)
    with pytest.raises(KeyboardInterrupt):
        store.append_episode(episode(9, 1), {'uid': 'b'})
    monkeypatch.setattr(store.meta.attrs, 'put', real_put)
    assert zarr.open(str(path))['data/rgb'].shape[0] == 21          # the rows did land ...
    reader = ClipStore(path)                                         # ... but readers ignore them
    assert reader.n_episodes == 1 and reader.n_frames == 12
    assert len(ClipDataset(path, 2, 2, split='all')) == 12 - 4 + 1
    writer = ClipStore(path, mode='a')                               # and the next writer truncates them
    assert zarr.open(str(path))['data/rgb'].shape[0] == 12
    writer.append_episode(episode(5, 2), {'uid': 'c'})
    np.testing.assert_array_equal(ClipStore(path).episode(1)['rgb'], episode(5, 2)['rgb'])


def test_incompatible_or_corrupt_stores_are_refused(tmp_path):
    store = new_store(tmp_path / 's.zarr')
    store.append_episode(episode(4), {})
    with pytest.raises(ClipStoreError, match='per-frame shape'):
        store.append_episode(episode(4, size=8), {})
    bad = episode(4)
    del bad['gripper']
    with pytest.raises(ClipStoreError, match=r"lacks required key\(s\) \['gripper'\]"):
        store.append_episode(bad, {})
    with pytest.raises(ClipStoreError, match='resolution'):
        store.check_compatible((32, 32), 10.0, ACTION_NAMES)
    with pytest.raises(ClipStoreError, match='not a clip store'):
        ClipStore(tmp_path)
    with pytest.raises(ClipStoreError, match='read-only'):
        ClipStore(tmp_path / 's.zarr').append_episode(episode(4), {})
    attrs = tmp_path / 's.zarr' / '.zattrs'
    meta = json.loads(attrs.read_text())
    meta['format_version'] = 99
    attrs.write_text(json.dumps(meta))
    with pytest.raises(ClipStoreError, match='format_version 99'):
        ClipStore(tmp_path / 's.zarr')


def test_windows_and_stable_split(tmp_path):
    path = tmp_path / 's.zarr'
    store = new_store(path)
    for i in range(10):
        store.append_episode(episode(6 + i, i), {'uid': f'bag{i}'})
    ds = ClipDataset(path, context_frames=2, future_frames=3, split='all')
    assert len(ds) == sum(6 + i - 5 + 1 for i in range(10))
    item = ds[len(ds) - 1]
    assert item['rgb'].shape == (5, 16, 16, 3) and int(item['episode']) == 9
    np.testing.assert_array_equal(item['rgb'], episode(15, 9)['rgb'][-5:])
    with pytest.raises(IndexError):
        ds[len(ds)]
    before = episode_splits(ClipStore(path), 0.3)
    assert before['val'] and set(before['val']).isdisjoint(before['train'])
    store.append_episode(episode(6, 99), {'uid': 'late'})
    after = episode_splits(ClipStore(path), 0.3)
    assert set(before['val']) <= set(after['val']) and set(before['train']) <= set(after['train'])
    store.append_episode(episode(6, 100), {'uid': 'pinned', 'split': 'val'})
    assert 11 in episode_splits(ClipStore(path), 0.3)['val']
    with pytest.raises(KeyError, match='unknown key'):
        ClipDataset(path, keys=['rgb', 'nope'])


def test_ctrl_c_during_conversion_then_rerun_completes(bag_factory, tmp_path):
    bags = [str(bag_factory(duration_s=6.0, seed=s)) for s in range(5)]
    out = tmp_path / 'int.zarr'
    cmd = [sys.executable, '-m', 'rodyn_ros.data.bag2dataset', *bags, '-o', str(out), '--workers', '1',
           '--no-progress']
    env = {**os.environ, 'PYTHONPATH': str(REPO)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=restore_sigint)
    meta = out / 'meta' / '.zattrs'
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if meta.is_file() and json.loads(meta.read_text()).get('episodes'):
            break
        time.sleep(0.01)
    assert proc.poll() is None, 'conversion finished before it could be interrupted'
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert 'interrupted' in err and 'no partial episode' in err
    partial = ClipStore(out)
    assert 1 <= partial.n_episodes < 5
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    final = ClipStore(out)
    assert final.n_episodes == 5 and final.n_frames == 5 * 60
    assert sorted(e['source'] for e in final.episodes) == sorted(str(Path(b).resolve()) for b in bags)
    assert done.stdout.count('already in the store') == partial.n_episodes


def test_a_damaged_store_is_a_clip_store_error_naming_it(tmp_path):
    """Garbage in every rgb chunk, or no meta/episode_ends: ClipStoreError naming the store (and the frames),
    which `rodyn` prints as one line, instead of blosc's RuntimeError or a KeyError."""
    import shutil

    bad = tmp_path / 'bad_chunks.zarr'
    shutil.copytree(SAMPLE_DATASET, bad)
    for chunk in (bad / 'data' / 'rgb').iterdir():
        if not chunk.name.startswith('.'):
            chunk.write_bytes(b'\x00garbage' * 8)
    ds = ClipDataset(bad, 2, 2, split='all', keys=['rgb'])
    with pytest.raises(ClipStoreError, match=r'bad_chunks.zarr: frames 0\.\.3 of data/rgb cannot be read .* damaged'):
        ds[0]
    no_ends = tmp_path / 'no_ends.zarr'
    shutil.copytree(SAMPLE_DATASET, no_ends)
    shutil.rmtree(no_ends / 'meta' / 'episode_ends')
    with pytest.raises(ClipStoreError, match='episode_ends is missing'):
        ClipStore(no_ends, mode='r')
