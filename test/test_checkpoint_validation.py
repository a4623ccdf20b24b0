"""Tampered checkpoint sidecars (issue 11 item 5): every lie or nonsense value in the JSON config is a
CheckpointError raised quickly, before any module is allocated, and `rodyn evaluate` exits 2 with 'error:'.

The sidecar's sha256 covers only the tensor file, so editing the config keeps the checksum valid: these are
exactly the files a user could end up with.
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from rodyn_ros.config import to_dict
from rodyn_ros.model import checkpoint as ckpt
from rodyn_ros.model.checkpoint_kinds import load_mask_net, load_tokenizer, load_world_model, save_tokenizer
from rodyn_ros.model.mask_net import MaskNetConfig
from rodyn_ros.model.tokenizer import Tokenizer, TokenizerConfig
from rodyn_ros.model.transformer import TransformerConfig

sys.path.insert(0, str(Path(__file__).parent))
from tiny_models import TINY_TOK, write_tiny_checkpoints  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MAX_SECONDS = 10.0          # CPU s: a rejected load is well under a second; building a 17 GB model is not
MAX_RSS_GROWTH_MB = 300     # peak RSS growth allowed while loading a tampered checkpoint


@pytest.fixture(scope='module')
def originals(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp('ckpts')
    wm, mask = write_tiny_checkpoints(root)
    torch.manual_seed(0)
    tc = TokenizerConfig(**TINY_TOK)
    tok = root / 'tokenizer'
    save_tokenizer(tok, Tokenizer(tc), {'model': to_dict(tc), 'steps': 1})
    return {'world_model': wm, 'mask_net': mask, 'tokenizer': tok}


LOADERS = {'world_model': load_world_model, 'mask_net': load_mask_net, 'tokenizer': load_tokenizer}


KEEP = object()


def tampered(originals, kind: str, dest: Path, edit) -> Path:
    """A copy of the `kind` checkpoint whose sidecar JSON is edited in place by edit(sidecar dict), or replaced
    by what edit returns (anything but None / KEEP)."""
    src_t, src_j = ckpt.paths(originals[kind])
    prefix = dest / kind
    dst_t, dst_j = ckpt.paths(prefix)
    dst_t.write_bytes(src_t.read_bytes())
    meta = json.loads(src_j.read_text())
    out = edit(meta)
    dst_j.write_text(json.dumps(meta if out is None or out is KEEP else out))
    return prefix


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def assert_rejected(kind: str, prefix: Path, match: str | None = None) -> str:
    before, t0 = _maxrss_mb(), time.process_time()     # CPU time: not stretched by a loaded machine
    with pytest.raises(ckpt.CheckpointError, match=match) as info:
        LOADERS[kind](prefix)
    elapsed, grown = time.process_time() - t0, _maxrss_mb() - before
    assert elapsed < MAX_SECONDS, f'rejection took {elapsed:.1f} s of CPU'
    assert grown < MAX_RSS_GROWTH_MB, f'peak RSS grew by {grown:.0f} MB while rejecting'
    return str(info.value)


def _set(path: tuple[str, ...], value):
    def edit(meta):
        node = meta
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
    return edit


# (kind, where in the sidecar, value, expected message fragment)
BAD_VALUES = [
    ('world_model', ('config', 'tokenizer', 'width'), 65536, 'width'),
    ('world_model', ('config', 'model', 'width'), 65536, 'width'),
    ('world_model', ('config', 'tokenizer', 'heads'), 0, 'heads'),
    ('world_model', ('config', 'model', 'heads'), 0, 'heads'),
    ('world_model', ('config', 'tokenizer', 'mlp_ratio'), 1e308, 'mlp_ratio'),
    ('world_model', ('config', 'model', 'mlp_ratio'), 1e308, 'mlp_ratio'),
    ('world_model', ('config', 'model', 'depth'), 'six', 'depth'),
    ('world_model', ('config', 'tokenizer', 'patch'), 0, 'patch'),
    ('world_model', ('config', 'model', 'context_vocab'), -5, 'context_vocab'),
    ('world_model', ('config', 'model', 'action_std'), [1.0] * 7 + [float('nan')], 'action_std'),
    ('world_model', ('config', 'model'), [1, 2, 3], 'mapping'),
    ('world_model', ('config', 'tokenizer'), 'tokenizer', 'mapping'),
    ('world_model', ('config', 'data'), [1, 2], 'data'),
    # the training data's numbers the predictor / evaluation derive frame spacing and sizes from
    ('world_model', ('config', 'data', 'rate_hz'), 1e-300, 'data.rate_hz must be a finite number in [0.01, 1000]'),
    ('world_model', ('config', 'data', 'rate_hz'), 1e300, 'data.rate_hz'),
    ('world_model', ('config', 'data', 'rate_hz'), -20, 'data.rate_hz'),
    ('world_model', ('config', 'data', 'rate_hz'), '20', 'data.rate_hz must be a number'),
    ('world_model', ('config', 'data', 'resolution'), [10 ** 9, 64], 'data.resolution[0]'),
    ('world_model', ('config', 'data', 'action_names'), list(range(10 ** 4)), 'data.action_names'),
    ('tokenizer', ('config', 'model', 'width'), 65536, 'width'),
    ('tokenizer', ('config', 'model', 'heads'), 0, 'heads'),
    ('tokenizer', ('config', 'model', 'mlp_ratio'), 1e308, 'mlp_ratio'),
    ('tokenizer', ('config', 'model', 'width'), '32', 'width'),
    ('tokenizer', ('config', 'model', 'context_codebook'), 10 ** 12, 'context_codebook'),
    ('tokenizer', ('config', 'model'), [], 'mapping'),
    ('mask_net', ('config', 'channels'), 65536, 'channels'),
    ('mask_net', ('config', 'channels'), 0, 'channels'),
    ('mask_net', ('config', 'channels'), 'eight', 'channels'),
    ('mask_net', ('config', 'depth_std'), 0.0, 'depth_std'),
    ('mask_net', ('config', 'resolution'), 1e308, 'resolution'),
]


@pytest.mark.parametrize('kind,path,value,match', BAD_VALUES,
                         ids=[f'{k}-{".".join(p[1:])}={str(v)[:12]}' for k, p, v, _ in BAD_VALUES])
def test_bad_config_value_is_checkpoint_error(originals, tmp_path, kind, path, value, match):
    msg = assert_rejected(kind, tampered(originals, kind, tmp_path, _set(path, value)))
    assert match in msg, msg


@pytest.mark.parametrize('kind', sorted(LOADERS))
def test_sidecar_not_an_object(originals, tmp_path, kind):
    prefix = tampered(originals, kind, tmp_path, lambda meta: [meta])
    assert 'JSON object' in assert_rejected(kind, prefix)


@pytest.mark.parametrize('kind', sorted(LOADERS))
def test_config_not_a_mapping(originals, tmp_path, kind):
    prefix = tampered(originals, kind, tmp_path, _set(('config',), [1, 2, 3]))
    assert '"config" must be a mapping' in assert_rejected(kind, prefix)


@pytest.mark.parametrize('kind', sorted(LOADERS))
def test_sidecar_scalar_or_null(originals, tmp_path, kind):
    for value in (None, 3, 'text'):
        _, jpath = ckpt.paths(tampered(originals, kind, tmp_path, lambda meta: KEEP))
        jpath.write_text(json.dumps(value))
        prefix = jpath.with_suffix('')
        assert_rejected(kind, prefix)


# In-range values that lie about the tensors: caught by comparing with the safetensors header before any
# module is built for real (a tokenizer of width 4096 and 64-layer stacks would take several GB).
LIES = [
    ('tokenizer', {'width': 4096, 'heads': 8, 'encoder_depth': 64, 'decoder_depth': 64}),
    ('tokenizer', {'context_codebook': 65536}),
    ('tokenizer', {'code_dim': 16}),
    ('world_model', {'width': 4096, 'depth': 64, 'heads': 8}),
    ('world_model', {'depth': 3}),
    ('mask_net', {'channels': 1024}),
    ('mask_net', {'channels': 12}),
]


@pytest.mark.parametrize('kind,change', LIES, ids=[f'{k}-{"-".join(c)}' for k, c in LIES])
def test_config_disagreeing_with_tensor_header(originals, tmp_path, kind, change):
    def edit(meta):
        node = {'tokenizer': lambda: meta['config']['model'], 'world_model': lambda: meta['config']['model'],
                'mask_net': lambda: meta['config']}[kind]()
        node.update(change)
    msg = assert_rejected(kind, tampered(originals, kind, tmp_path, edit))
    assert 'does not match the tensor file' in msg or 'implies' in msg, msg


def test_untampered_copies_still_load(originals, tmp_path):
    for kind, load in LOADERS.items():
        assert load(tampered(originals, kind, tmp_path, lambda meta: None)) is not None


def test_corrupt_safetensors_header(originals, tmp_path):
    prefix = tampered(originals, 'mask_net', tmp_path, lambda meta: None)
    tpath, jpath = ckpt.paths(prefix)
    data = bytearray(tpath.read_bytes())
    data[:8] = (10 ** 12).to_bytes(8, 'little')     # header length far beyond the file
    tpath.write_bytes(bytes(data))
    meta = json.loads(jpath.read_text())
    meta['sha256'] = ckpt._sha256(tpath)
    jpath.write_text(json.dumps(meta))
    assert 'header length' in assert_rejected('mask_net', prefix)


def test_configs_reject_out_of_range_directly():
    for bad in ({'width': 65536}, {'heads': 0}, {'mlp_ratio': float('inf')}, {'mlp_ratio': 0.0},
                {'resolution': 0}, {'depth_std': -1.0}, {'width': True}):
        with pytest.raises(ValueError):
            TokenizerConfig(**bad)
    for bad in ({'width': 0}, {'heads': 0}, {'mlp_ratio': 1e308}, {'dropout': 1.0}, {'context_frames': 10 ** 6},
                {'rope_base': float('nan')}):
        with pytest.raises(ValueError):
            TransformerConfig(**bad)
    for bad in ({'channels': 6}, {'resolution': 60}, {'depth_std': float('nan')}):
        with pytest.raises(ValueError):
            MaskNetConfig(**bad)
    TokenizerConfig(), TransformerConfig(), MaskNetConfig()   # defaults are valid


def test_evaluate_cli_exits_2_on_tampered_checkpoint(originals, tmp_path):
    prefix = tampered(originals, 'world_model', tmp_path, _set(('config', 'model', 'heads'), 0))
    env = {**os.environ, 'PYTHONPATH': str(ROOT)}
    proc = subprocess.run([sys.executable, '-m', 'rodyn_ros.cli', 'evaluate', '--checkpoint', str(prefix),
                           '--data', str(ROOT / 'samples' / 'metaworld_64.zarr'), '--out', str(tmp_path / 'out'),
                           '--no-progress'],
                          capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert 'error:' in proc.stderr and 'heads' in proc.stderr, proc.stderr[-2000:]
    assert 'Traceback' not in proc.stderr, proc.stderr[-2000:]
