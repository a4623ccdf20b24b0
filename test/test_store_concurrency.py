"""Several writers on one clip store (lock), several stores as one dataset (lock-free), hostile stores."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from test_clip_store import episode, new_store

from rodyn_ros.config import load_config
from rodyn_ros.data.bag2dataset import Bag2DatasetConfig, convert
from rodyn_ros.data.clip_dataset import ClipDataset, MultiClipStore, resolve_stores
from rodyn_ros.data.clip_store import ClipStore, ClipStoreError, StoreBusyError, StoreLock

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(width=160, height=120, duration_s=4.0)


def cfg(**kw) -> Bag2DatasetConfig:
    return load_config(Bag2DatasetConfig, overrides={'workers': 1, **kw})


def by_source(store: ClipStore) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for i, e in enumerate(store.episodes):
        assert e['uid'] not in out, f'episode {e["uid"]} stored twice'
        out[e['uid']] = store.episode(i)
    return out


def assert_consistent(store: ClipStore) -> None:
    """What a reader sees is whole: every listed episode's rows are its own (timestamps match its info)."""
    for i, e in enumerate(store.episodes):
        ts = store.data['timestamp'][store.episode_slice(i)]
        assert ts.size == e['n_frames'] and ts[0] == e['start_ns'] and ts[-1] == e['end_ns'], e['uid']


def test_two_processes_appending_to_one_store_equal_single_writer(bag_factory, tmp_path):
    bags = [str(bag_factory(**SMALL, seed=s)) for s in range(10, 15)]
    shared = tmp_path / 'shared.zarr'
    convert([bags[0]], shared, cfg(), progress=False)            # an existing store
    env = {**os.environ, 'PYTHONPATH': str(REPO)}
    base = [sys.executable, '-m', 'rodyn_ros.data.bag2dataset', '-o', str(shared), '--workers', '1', '--no-progress']
    # bags[3] is given to both: exactly one of them may commit it
    procs = [subprocess.Popen([*base, *b], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for b in ([bags[1], bags[2], bags[3]], [bags[4], bags[3]])]
    while any(p.poll() is None for p in procs):   # a reader meanwhile never sees a half-committed episode
        assert_consistent(ClipStore(shared))
        time.sleep(0.05)
    for p in procs:
        out, err = p.communicate()
        assert p.returncode == 0, err
    ref = tmp_path / 'ref.zarr'
    convert(bags, ref, cfg(), progress=False)                     # one writer, same bags
    got, want = by_source(ClipStore(shared)), by_source(ClipStore(ref))
    assert sorted(got) == sorted(want) and len(got) == 5
    for uid, arrays in want.items():
        for key, value in arrays.items():
            np.testing.assert_array_equal(got[uid][key], value, err_msg=f'{uid} {key}')
    store = ClipStore(shared)
    assert_consistent(store)
    assert store.n_frames == sum(a['timestamp'].size for a in want.values())
    assert store.stats['ee_pose']['count'] == store.n_frames
    assert not (shared / '.lock').read_text()                     # released, holder cleared


def test_lock_contention_names_the_holder(tmp_path):
    path = tmp_path / 's.zarr'
    new_store(path)
    holder = StoreLock(path)
    holder.acquire()
    try:
        with pytest.raises(StoreBusyError, match=rf'store {path} is in use by PID {os.getpid()} '):
            ClipStore(path, mode='a', lock_timeout_s=0.2)
        reader = ClipStore(path)                # readers take no lock
        assert reader.n_episodes == 0
    finally:
        holder.release()
    w = ClipStore(path, mode='a', lock_timeout_s=0.2)
    w.append_episode(episode(5), {'uid': 'a'})
    assert ClipStore(path).n_episodes == 1


def test_kill_during_first_write_does_not_block_reruns(bag_factory, tmp_path):
    """The layout a kill -9 during the first append left behind (a created store holding only some arrays,
    no committed episode) is repaired on open, and a half-built store never appears under the final name."""
    bag = str(bag_factory(**SMALL, seed=3))
    out = tmp_path / 'first.zarr'
    new_store(out, size=64)
    data = zarr.open_group(str(out / 'data'), mode='r+')
    for key, shape, dtype in (('rgb', (64, 64, 3), 'uint8'), ('depth', (64, 64), 'float32'),
                              ('ee_pose', (7,), 'float32')):
        data.zeros(key, shape=(13, *shape), chunks=(16, *shape), dtype=dtype)
    reports = convert([bag], out, cfg(), progress=False)
    assert not reports[0].error
    store = ClipStore(out)
    assert store.n_episodes == 1 and store.n_frames == 40 and store.data['rgb'].shape[0] == 40
    assert_consistent(store)
    # a creation killed half-way leaves only a hidden temporary folder, cleaned up by the next creation
    dead = subprocess.Popen([sys.executable, '-c', 'pass'])
    dead.wait()
    stale = tmp_path / f'.new.zarr.creating-{dead.pid}-abcd1234'
    (stale / 'data').mkdir(parents=True)
    convert([bag], tmp_path / 'new.zarr', cfg(), progress=False)
    assert not stale.exists() and ClipStore(tmp_path / 'new.zarr').n_episodes == 1


def test_several_stores_read_as_one_dataset(tmp_path):
    a, b = tmp_path / 'w0.zarr', tmp_path / 'w1.zarr'
    one = tmp_path / 'all.zarr'
    sa, sb, so = new_store(a), new_store(b), new_store(one)
    for i in range(3):
        sa.append_episode(episode(6 + i, i), {'uid': f'a{i}'})
        so.append_episode(episode(6 + i, i), {'uid': f'a{i}'})
    for i in range(3, 5):
        sb.append_episode(episode(6 + i, i), {'uid': f'b{i}'})
        so.append_episode(episode(6 + i, i), {'uid': f'b{i}'})
    ref = ClipDataset(one, 2, 3, split='all')
    for spec in ([a, b], f'{a},{b}', str(tmp_path / 'w*.zarr')):
        ds = ClipDataset(spec, 2, 3, split='all')
        assert isinstance(ds.store, MultiClipStore) and len(ds) == len(ref)
        for i in (0, 5, len(ds) - 1):
            got, want = ds[i], ref[i]
            for k in want:
                np.testing.assert_array_equal(got[k], want[k], err_msg=k)
            # what training code does with windows: global rows into store.data
            w = ds.windows[i]
            np.testing.assert_array_equal(ds.store.data['rgb'][w.start], ref.store.data['rgb'][ref.windows[i].start])
        for key in ('ee_pose', 'depth'):
            np.testing.assert_allclose(ds.stats[key]['mean'], ref.stats[key]['mean'], rtol=1e-6)
        assert ds.store.n_frames == ref.store.n_frames and ds.store.keys == ref.store.keys
    # the split is per episode uid: the same whether the episodes sit in one store or two
    for split in ('train', 'val'):
        multi, single = ClipDataset([a, b], split=split, val_fraction=0.4), ClipDataset(one, split=split,
                                                                                        val_fraction=0.4)
        assert ([multi.store.episodes[i]['uid'] for i in multi.episodes]
                == [single.store.episodes[i]['uid'] for i in single.episodes])
    assert isinstance(ClipDataset(str(a), 2, 3).store, ClipStore)     # one path: the single-store API
    other = tmp_path / 'x.zarr'
    new_store(other, size=8)
    with pytest.raises(ClipStoreError, match='resolution'):
        ClipDataset([a, other])
    with pytest.raises(ClipStoreError, match='no clip store matches'):
        resolve_stores(str(tmp_path / 'nothing*.zarr'))
    with pytest.raises(ClipStoreError, match='named twice'):
        resolve_stores([a, str(a)])


def test_meta_stays_valid_json_and_non_finite_rows_are_refused(tmp_path):
    path = tmp_path / 's.zarr'
    store = new_store(path)
    ep = episode(6)
    ep['depth'][:] = np.nan                  # an all-invalid depth episode: no Infinity in the statistics
    store.append_episode(ep, {'uid': 'a'})
    bad = episode(6, 1)
    bad['ee_pose'] = bad['ee_pose'].astype(np.float64)
    bad['ee_pose'][2, 0] = 1e300             # inf once stored as float32
    with pytest.raises(ClipStoreError, match='ee_pose has 1 non-finite'):
        store.append_episode(bad, {'uid': 'b'})
    text = (path / 'meta' / '.zattrs').read_text()
    meta = json.loads(text, parse_constant=lambda c: pytest.fail(f'{c} in meta/.zattrs'))
    assert len(meta['episodes']) == 1
    assert ClipStore(path).n_episodes == 1


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path('/proc').glob('[0-9]*/stat'):
        try:
            fields = stat.read_text().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != 'Z':
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0] != 'Z'
    except OSError:
        return False


@pytest.mark.skipif(not Path('/proc').is_dir(), reason='needs /proc')
def test_workers_die_with_a_killed_parent(bag_factory, tmp_path):
    bags = [str(bag_factory(**{**SMALL, 'duration_s': 8.0}, seed=s)) for s in range(20, 24)]
    cmd = [sys.executable, '-m', 'rodyn_ros.data.bag2dataset', *bags, '-o', str(tmp_path / 'w.zarr'),
           '--workers', '2', '--no-progress']
    proc = subprocess.Popen(cmd, env={**os.environ, 'PYTHONPATH': str(REPO)}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    kids: list[int] = []
    while time.time() < deadline and proc.poll() is None:
        kids = _children(proc.pid)
        if len(kids) >= 3:          # two workers and the resource tracker
            break
        time.sleep(0.05)
    assert proc.poll() is None and len(kids) >= 3, 'the workers never started'
    time.sleep(0.5)                 # past the worker initializer
    proc.kill()
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.1)
    left = [k for k in kids if _alive(k)]
    for k in left:                  # do not leave them behind if the test fails
        os.kill(k, 9)
    assert not left, f'processes {left} outlived their killed parent'


def test_the_already_done_check_is_redone_under_the_lock_at_commit(tmp_path):
    """Two writers that both saw an empty store do the same episode: the second commit is skipped, because
    append_new_episode re-reads the store under the write lock before committing."""
    path = tmp_path / 's.zarr'
    new_store(path)
    a, b = ClipStore(path, mode='a'), ClipStore(path, mode='a')
    assert a.n_episodes == b.n_episodes == 0   # both planned against the empty store
    assert a.append_new_episode(episode(5, 0), {'uid': 'x'}) == 0
    assert b.append_new_episode(episode(5, 0), {'uid': 'x'}) is None
    assert b.append_new_episode(episode(6, 1), {'uid': 'y'}) == 1
    assert [e['uid'] for e in ClipStore(path).episodes] == ['x', 'y']
