"""Smaller hostile cases: a FIFO as a bag's metadata.yaml, a write that fails (full disk), a refused --set that
must not leave a run folder, a store without meta/.zattrs under train-tokenizer."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

from sample_paths import REPO, SAMPLE_BAG, SAMPLE_DATASET

from rodyn_ros.cli import main

ENV = {**os.environ, 'OMP_NUM_THREADS': '1', 'PYTHONPATH': str(REPO)}


def test_a_fifo_as_metadata_yaml_is_named_and_never_read(tmp_path):
    bag = tmp_path / 'bag'
    shutil.copytree(SAMPLE_BAG, bag)
    (bag / 'metadata.yaml').unlink()
    os.mkfifo(bag / 'metadata.yaml')   # opening it for reading would block until a writer comes
    proc = subprocess.run([sys.executable, '-m', 'rodyn_ros.cli', 'bag2dataset', str(bag), '--out',
                           str(tmp_path / 'out.zarr'), '--no-progress'],
                          env=ENV, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert f'{bag}/metadata.yaml: not a regular file (a FIFO)' in proc.stdout, proc.stdout
    assert 'Traceback' not in proc.stderr and not (tmp_path / 'out.zarr').exists()


# The child limits the size of any file it writes (RLIMIT_FSIZE): each write past it fails with EFBIG, the same
# OSError without a file name that a full disk (ENOSPC) gives, at the same place.
FILE_LIMIT = '''
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
from rodyn_ros.cli import main
sys.exit(main(sys.argv[2:]))
'''


def test_a_failed_write_names_the_store_and_leaves_nothing(tmp_path):
    out = tmp_path / 'out.zarr'
    for limit, says in ((20_000, f'error: {out}: cannot write episode 0: File too large'),
                        (300, f'error: cannot create the clip store {out}: File too large')):
        proc = subprocess.run([sys.executable, '-c', FILE_LIMIT, str(limit), 'bag2dataset',
                               str(SAMPLE_BAG), '--out', str(out), '--no-progress'],
                              env=ENV, cwd=REPO, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2, proc.stderr[-2000:]
        assert says in proc.stderr and 'bytes free there' in proc.stderr, proc.stderr[-2000:]
        assert 'Traceback' not in proc.stderr
        assert not out.exists() and not list(tmp_path.glob('.out.zarr*'))   # no empty or half-built store


def test_a_refused_override_leaves_no_run_folder(tmp_path, capsys):
    for command in ('train-tokenizer', 'train-mask'):
        run = tmp_path / command
        assert main([command, '--data', str(SAMPLE_DATASET), '--out', str(run), '--set', 'train.batch_size=-5',
                     '--steps', '1', '--no-progress']) == 2
        err = capsys.readouterr().err
        assert 'train.batch_size must be an integer >= 1, got -5' in err, err
        assert not run.exists()


def test_train_tokenizer_names_a_missing_meta_attrs(tmp_path, capsys):
    store = tmp_path / 'store.zarr'
    shutil.copytree(SAMPLE_DATASET, store)
    (store / 'meta' / '.zattrs').unlink()
    assert main(['train-tokenizer', '--data', str(store), '--out', str(tmp_path / 'run'), '--steps', '1',
                 '--no-progress']) == 2
    err = capsys.readouterr().err
    assert f'{store}: meta/.zattrs is missing' in err and 'no episode' not in err, err
    assert not (tmp_path / 'run').exists()
