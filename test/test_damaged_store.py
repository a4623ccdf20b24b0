"""Damaged clip stores reach every command through one validating reader; concurrent synthesis commits once.

Each store here is a copy of the sample dataset damaged on disk the way a crash, a bad disk or a careless
edit does it; the commands run through `rodyn_ros.cli.main` as a user runs them."""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sample_paths import REPO, SAMPLE_DATASET
from tiny_models import write_tiny_checkpoints

from rodyn_ros.cli import main
from rodyn_ros.data.clip_dataset import ClipDataset
from rodyn_ros.data.clip_store import ClipStore, ClipStoreError

# chunk 3 of data/rgb holds frames 48..63: episode 1 (frames 27..54) and episode 2
DAMAGED_CHUNK = '3.0.0.0'


def _truncate_chunk(p: Path) -> None:
    chunk = p / 'data' / 'rgb' / DAMAGED_CHUNK
    chunk.write_bytes(chunk.read_bytes()[:100])


def _delete_chunk(p: Path) -> None:
    (p / 'data' / 'rgb' / DAMAGED_CHUNK).unlink()


def _random_meta_attrs(p: Path) -> None:
    (p / 'meta' / '.zattrs').write_bytes(np.random.default_rng(0).bytes(300))


def _delete_meta_attrs(p: Path) -> None:
    (p / 'meta' / '.zattrs').unlink()


def _delete_rgb_zarray(p: Path) -> None:
    (p / 'data' / 'rgb' / '.zarray').unlink()


def _million_row_chunks(p: Path) -> None:
    f = p / 'data' / 'rgb' / '.zarray'
    meta = json.loads(f.read_text())
    meta['shape'][0] = meta['chunks'][0] = 10 ** 6    # 12 GB per chunk if anyone believed it
    f.write_text(json.dumps(meta))


def _episode_length_lie(p: Path) -> None:
    f = p / 'meta' / '.zattrs'
    meta = json.loads(f.read_text())
    meta['episodes'][0]['n_frames'] = 10 ** 6
    f.write_text(json.dumps(meta))


DAMAGE = {   # name -> (damage, what the message must say)
    'truncated_chunk': (_truncate_chunk, r'episode 1, frames 27\.\.54 of data/rgb cannot be read \(error during '
                                         r'blosc decompression'),
    'deleted_chunk': (_delete_chunk, r'episode 1, frames 48\.\.54 of data/rgb cannot be read \(chunk file '
                                     r'data/rgb/3\.0\.0\.0 is missing'),
    'random_meta_attrs': (_random_meta_attrs, r'meta/\.zattrs is not valid JSON'),
    'deleted_meta_attrs': (_delete_meta_attrs, r'meta/\.zattrs is missing'),
    'deleted_rgb_zarray': (_delete_rgb_zarray, r'data/rgb/\.zarray is missing'),
    'million_row_chunks': (_million_row_chunks, r'data/rgb/\.zarray chunks \[1000000, 64, 64, 3\] of uint8 are '
                                                r'12,288,000,000 bytes each, more than the limit'),
    'episode_length_lie': (_episode_length_lie, r'episode 0 has 1000000 frames, meta/episode_ends gives it 27'),
}
CHUNK_DAMAGE = ('truncated_chunk', 'deleted_chunk')


def damaged(tmp_path: Path, name: str) -> Path:
    p = tmp_path / f'{name}.zarr'
    shutil.copytree(SAMPLE_DATASET, p)
    DAMAGE[name][0](p)
    return p


def _tree_digest(p: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(p.rglob('*')):
        h.update(str(f.relative_to(p)).encode())
        if f.is_file():
            h.update(f.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
    wm, _ = write_tiny_checkpoints(tmp_path_factory.mktemp('tiny'))
    return wm


@pytest.mark.parametrize('name', sorted(DAMAGE))
def test_export_dp3_refuses_a_damaged_store_naming_it(name, tmp_path, capsys):
    src = damaged(tmp_path, name)
    out = tmp_path / 'dp3.zarr'
    assert main(['export-dp3', '--data', str(src), '--out', str(out), '--no-progress']) == 2
    err = capsys.readouterr().err
    assert err.startswith(f'error: {src}') and 'Traceback' not in err, err
    assert re.search(DAMAGE[name][1], err), err
    assert not out.exists()   # never frames of zeros, never a half export


@pytest.mark.parametrize('name', sorted(DAMAGE))
def test_every_reader_refuses_a_damaged_store(name, tmp_path):
    """The validating reader is the one ClipStore / ClipDataset open: metadata at open, chunks when read."""
    src = damaged(tmp_path, name)
    with pytest.raises(ClipStoreError, match=DAMAGE[name][1]):
        store = ClipStore(src, mode='r')
        for i in range(store.n_episodes):
            store.episode(i)
    if name not in CHUNK_DAMAGE:
        with pytest.raises(ClipStoreError, match=DAMAGE[name][1]):
            ClipDataset(src, 2, 2, split='all')


def test_synthesize_from_a_damaged_store_names_it_and_leaves_no_output(tiny, tmp_path, capsys):
    src = damaged(tmp_path, 'truncated_chunk')
    out = tmp_path / 'imagined.zarr'
    argv = ['synthesize', '--data', str(src), '--checkpoint', str(tiny), '--out', str(out), '--episodes', '1',
            '--no-progress', '--threads', '1']
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert 'Traceback' not in err and f'{src}: episode 1, frames 27..54 of data/rgb cannot be read' in err, err
    assert not out.exists()   # the empty output store it created is removed again
    assert not list(tmp_path.glob('.imagined.zarr*'))
    src = damaged(tmp_path, 'random_meta_attrs')
    assert main([argv[0], '--data', str(src), *argv[3:]]) == 2
    assert 'meta/.zattrs is not valid JSON' in capsys.readouterr().err
    assert not out.exists()


def test_train_tokenizer_names_the_damaged_file(tmp_path, capsys):
    src = damaged(tmp_path, 'random_meta_attrs')
    assert main(['train-tokenizer', '--data', str(src), '--out', str(tmp_path / 'run'), '--steps', '1',
                 '--no-progress']) == 2
    err = capsys.readouterr().err
    assert f'{src}: meta/.zattrs is not valid JSON' in err and 'Traceback' not in err, err


def test_check_store_reports_health_without_changing_anything(tmp_path, capsys):
    good = tmp_path / 'good.zarr'
    shutil.copytree(SAMPLE_DATASET, good)
    before = _tree_digest(good)
    assert main(['check-store', str(good)]) == 0
    out = capsys.readouterr().out
    assert '12 episode(s), 347 frame(s)' in out and out.rstrip().endswith(f'{good}: OK'), out
    for name in sorted(DAMAGE):
        src = damaged(tmp_path, name)
        digest = _tree_digest(src)
        assert main(['check-store', str(src)]) == 1, name
        out = capsys.readouterr().out
        assert 'DAMAGED' in out, out
        if name in CHUNK_DAMAGE:   # every unreadable chunk listed, with the episodes it holds
            assert 'rgb: frames 48..63 (episodes 1..2)' in out and 'DAMAGED (1 unreadable chunk(s))' in out, out
        else:
            assert re.search(DAMAGE[name][1], out), out
        assert _tree_digest(src) == digest   # nothing written, nothing repaired
    assert _tree_digest(good) == before
    assert main(['check-store', str(tmp_path / 'nothing.zarr')]) == 2


def test_two_synthesize_runs_into_one_out_commit_each_episode_once(tiny, tmp_path):
    """--episodes 0-3 and 2-5 at the same time into one --out: 6 episodes, each once. Both runs plan against
    the same (empty) store; the check that an episode is not there yet is re-done under the write lock at
    the commit, so whichever run commits episode 2 or 3 second skips it."""
    out = tmp_path / 'imagined.zarr'
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'PYTHONPATH': str(REPO)}
    procs = [subprocess.Popen([sys.executable, '-m', 'rodyn_ros.cli', 'synthesize', '--data', str(SAMPLE_DATASET),
                               '--checkpoint', str(tiny), '--out', str(out), '--episodes', eps, '--batch', '1',
                               '--no-progress', '--threads', '1'],
                              env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for eps in ('0-3', '2-5')]
    try:
        results = [p.communicate(timeout=600) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (_, err) in zip(procs, results):
        assert p.returncode == 0, err
    store = ClipStore(out)
    sources = sorted(e['provenance']['source_episode'] for e in store.episodes)
    assert sources == [0, 1, 2, 3, 4, 5], sources
    uids = [e['uid'] for e in store.episodes]
    assert len(set(uids)) == len(uids) == 6
