"""The Robot-Dynamic tokenizer: shapes and token counts per variant, learning, checkpoints, DDP, CLI."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from sample_paths import SAMPLE_DATASET

from rodyn_ros.data.clip_dataset import ClipDataset
from rodyn_ros.eval.reconstruction import KEYS
from rodyn_ros.model import checkpoint as ckpt
from rodyn_ros.model.checkpoint_kinds import load_tokenizer
from rodyn_ros.model.losses import LossConfig
from rodyn_ros.model.tokenizer import Tokenizer, TokenizerConfig
from rodyn_ros.runtime import collate
from rodyn_ros.train.reconstruction import TokenizerRunConfig, TrainConfig, compute_loss

REPO = Path(__file__).resolve().parents[1]
TINY = dict(width=32, heads=2, stem_depth=1, encoder_depth=1, decoder_depth=1, code_dim=8, context_codebook=64,
            dynamics_codebook=64, refine_channels=8, restart_every=0)


def sample_batch(n=2, t0=2, k=2):
    ds = ClipDataset(SAMPLE_DATASET, t0, k, split='all', keys=KEYS, stride=7)
    return collate([ds[i] for i in range(n)])


@pytest.mark.parametrize('variant, streams', [
    ({}, 1), ({'fusion': 'naive_concat'}, 3), ({'modalities': ['rgb']}, 1), ({'modalities': ['rgb', 'depth']}, 1),
    ({'modalities': ['rgb', 'mask'], 'fusion': 'naive_concat'}, 2), ({'patch': 4, 'dynamics_grid': 8}, 1),
    ({'reference': True}, 1), ({'reference': True, 'fusion': 'naive_concat'}, 3)])
def test_shapes_and_token_counts(variant, streams):
    cfg = TokenizerConfig(**{**TINY, **variant})
    model = Tokenizer(cfg)
    batch = sample_batch()
    out = model(model.prepare(batch), context_frames=2)
    grid, dyn = cfg.resolution // cfg.patch, cfg.dynamics_grid
    assert cfg.context_tokens == streams * grid ** 2 and cfg.dynamics_tokens == streams * dyn ** 2
    assert out['context_enc'].ids.shape == (2, 2, cfg.context_tokens)
    assert out['dynamics_enc'].ids.shape == (2, 2, cfg.dynamics_tokens)
    assert int(out['context_enc'].ids.max()) < cfg.context_codebook
    for part in ('context', 'dynamics'):
        assert set(out[part]) == set(cfg.modalities)
        assert out[part]['rgb'].shape == (2, 2, 3, 64, 64)
    phys = model.to_physical(out['dynamics'])
    assert phys['rgb'].dtype == torch.uint8 and phys['rgb'].shape == (2, 2, 64, 64, 3)
    if 'depth' in cfg.modalities:
        assert phys['depth'].shape == (2, 2, 64, 64)


def test_naive_concat_has_exactly_three_times_the_tokens():
    rd, naive = TokenizerConfig(), TokenizerConfig(fusion='naive_concat')
    assert naive.context_tokens == 3 * rd.context_tokens == 3 * 64
    assert naive.dynamics_tokens == 3 * rd.dynamics_tokens == 3 * 16


def test_decoding_ids_equals_decoding_the_quantized_vectors():
    model = Tokenizer(TokenizerConfig(**TINY)).eval()
    batch = sample_batch()
    inputs = model.prepare(batch)
    ctx = {m: v[:, :2] for m, v in inputs.items()}
    enc, memory = model.encode_context(ctx)
    a = model.decode_context(enc.z_q)
    b = model.decode_context(model.context_embed(enc.ids))
    torch.testing.assert_close(a['rgb'], b['rgb'], atol=1e-5, rtol=1e-5)
    fut = {m: v[:, 2:] for m, v in inputs.items()}
    dyn = model.encode_dynamics(fut, memory)
    c = model.decode_dynamics(model.dynamics_embed(dyn.ids), memory)
    torch.testing.assert_close(c['rgb'], model.decode_dynamics(dyn.z_q, memory)['rgb'], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize('fusion', ['rd', 'naive_concat'])
@torch.no_grad()
def test_reference_blend_copies_the_newest_context_frame_where_the_gate_is_shut(fusion):
    # A gate saturated at 1 must reproduce the newest context frame exactly (in decoder-output space); a gate
    # at 0 must give the new content alone, i.e. what the same decoder draws without blending.
    torch.manual_seed(0)
    model = Tokenizer(TokenizerConfig(**{**TINY, 'reference': True, 'fusion': fusion})).eval()
    batch = sample_batch()
    inputs = model.prepare(batch)
    enc, memory = model.encode_context({m: v[:, :2] for m, v in inputs.items()})
    dyn = model.encode_dynamics({m: v[:, 2:] for m, v in inputs.items()}, memory)
    dec = model.dynamics_decoder
    for m in model.cfg.modalities:
        torch.nn.init.constant_(dec.gate_heads[m].bias, 40.0)
    copied = model.to_physical(model.decode_dynamics(dyn.z_q, memory))
    last = {k: batch[k][:, 1] for k in ('rgb', 'depth', 'robot_mask')}
    for k in range(2):   # both future frames show the newest context frame
        assert torch.equal(copied['rgb'][:, k], last['rgb'])
        real = last['depth'].float()
        np.testing.assert_allclose(copied['depth'][:, k].numpy(), real.numpy(), rtol=1e-4, atol=1e-4)
        assert torch.equal(copied['mask'][:, k] > 0.5, last['robot_mask'] > 0)
    for m in model.cfg.modalities:
        torch.nn.init.constant_(dec.gate_heads[m].bias, -40.0)
    fresh = model.decode_dynamics(dyn.z_q, memory)
    dec.blend = False
    plain = model.decode_dynamics(dyn.z_q, memory)
    for m in model.cfg.modalities:
        torch.testing.assert_close(fresh[m], plain[m], atol=1e-5, rtol=1e-5)


def test_tiny_model_overfits_a_small_batch():
    torch.manual_seed(0)
    cfg = TokenizerRunConfig(model=TokenizerConfig(**{**TINY, 'context_codebook': 128, 'dynamics_codebook': 128}),
                             loss=LossConfig(), train=TrainConfig(context_frames=2, future_frames=2))
    model = Tokenizer(cfg.model)
    batch = sample_batch(n=2)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)

    def rgb_error():
        model.eval()
        with torch.no_grad():
            out = model(model.prepare(batch), 2)
            phys = {p: model.to_physical(out[p])['rgb'].float() for p in ('context', 'dynamics')}
        real = batch['rgb'].float()
        return ((phys['context'] - real[:, :2]).abs().mean() + (phys['dynamics'] - real[:, 2:]).abs().mean()) / 2

    before = float(rgb_error())
    for _ in range(80):
        model.train()
        inputs = model.prepare(batch)
        loss, _ = compute_loss(model, model(inputs, 2), inputs, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = float(rgb_error())
    assert after < before / 3, (before, after)   # mean absolute RGB error (0..255) falls 3x in 80 steps


def test_checkpoint_round_trip_is_bit_exact(tmp_path):
    cfg = TokenizerRunConfig(model=TokenizerConfig(**TINY))
    model = Tokenizer(cfg.model).eval()
    from rodyn_ros.config import to_dict

    tensors = {f'model.{k}': v for k, v in model.state_dict().items()}
    ckpt.save(tmp_path / 'tokenizer', 'tokenizer', to_dict(cfg), tensors)
    loaded = load_tokenizer(tmp_path / 'tokenizer')
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    batch = sample_batch()
    with torch.no_grad():
        o1 = model(model.prepare(batch), 2)
        o2 = loaded(loaded.prepare(batch), 2)
    assert torch.equal(o1['dynamics_enc'].ids, o2['dynamics_enc'].ids)
    assert torch.equal(o1['dynamics']['rgb'], o2['dynamics']['rgb'])


def test_corrupt_or_mismatched_checkpoints_are_refused(tmp_path):
    from rodyn_ros.config import to_dict

    cfg = TokenizerRunConfig(model=TokenizerConfig(**TINY))
    model = Tokenizer(cfg.model)
    tensors = {f'model.{k}': v for k, v in model.state_dict().items()}
    ckpt.save(tmp_path / 'tok', 'tokenizer', to_dict(cfg), tensors)
    st = tmp_path / 'tok.safetensors'
    raw = bytearray(st.read_bytes())
    raw[-100] ^= 0xFF
    st.write_bytes(bytes(raw))
    with pytest.raises(ckpt.CheckpointError, match='checksum'):
        load_tokenizer(tmp_path / 'tok')
    ckpt.save(tmp_path / 'tok', 'tokenizer', to_dict(cfg), tensors)
    (tmp_path / 'tok.json').write_text('{"format": "rodyn_checkpoint", "format_vers')
    with pytest.raises(ckpt.CheckpointError, match='not valid JSON'):
        load_tokenizer(tmp_path / 'tok')
    ckpt.save(tmp_path / 'tok', 'world_model', to_dict(cfg), tensors)
    with pytest.raises(ckpt.CheckpointError, match="a 'world_model' checkpoint, expected 'tokenizer'"):
        load_tokenizer(tmp_path / 'tok')
    wider = TokenizerRunConfig(model=TokenizerConfig(**{**TINY, 'width': 64}))
    ckpt.save(tmp_path / 'tok', 'tokenizer', to_dict(wider), tensors)   # config says 64, tensors are 32 wide
    with pytest.raises(ckpt.CheckpointError, match='shape differs'):
        load_tokenizer(tmp_path / 'tok')
    meta = json.loads((tmp_path / 'tok.json').read_text())
    meta['format_version'] = 7
    (tmp_path / 'tok.json').write_text(json.dumps(meta))
    with pytest.raises(ckpt.CheckpointError, match='format_version 7'):
        load_tokenizer(tmp_path / 'tok')
    with pytest.raises(ckpt.CheckpointError, match='expected'):
        load_tokenizer(tmp_path / 'nothing_here')


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _tiny_yaml(path: Path, steps: int) -> Path:
    lines = ['model:'] + [f'  {k}: {v}' for k, v in TINY.items()] + [
        'train:', f'  steps: {steps}', '  batch_size: 2', '  val_every: 2', '  ckpt_every: 2', '  log_every: 1',
        '  val_batches: 1', '  warmup_steps: 1', '  device: cpu']
    path.write_text('\n'.join(lines) + '\n')
    return path


def test_ddp_world_size_one_trains_resumes_and_evaluates(tmp_path):
    """torchrun with one gloo process: trains, writes checkpoints, resumes, then eval-tokenizer reads it."""
    out = tmp_path / 'run'
    env = {**os.environ, 'PYTHONPATH': str(REPO), 'OMP_NUM_THREADS': '1'}
    base = [sys.executable, '-m', 'torch.distributed.run', '--nproc_per_node=1', '--master_addr=127.0.0.1',
            f'--master_port={_free_port()}', '-m', 'rodyn_ros.cli', 'train-tokenizer', '--data', str(SAMPLE_DATASET),
            '--out', str(out), '--no-progress']
    first = subprocess.run([*base, '--config', str(_tiny_yaml(tmp_path / 'a.yaml', 2))], env=env, capture_output=True,
                           text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-3000:]
    log = [json.loads(line) for line in (out / 'log.jsonl').read_text().splitlines()]
    assert log[0]['event'] == 'start' and log[0]['world'] == 1
    meta = ckpt.read_meta(out / 'last', 'tokenizer')
    assert meta['extra']['step'] == 2
    base[base.index(f'--master_port={base[5].split("=")[1]}')] = f'--master_port={_free_port()}'
    second = subprocess.run([*base, '--config', str(_tiny_yaml(tmp_path / 'b.yaml', 4))], env=env,
                            capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr[-3000:]
    steps = [r['step'] for r in map(json.loads, (out / 'log.jsonl').read_text().splitlines()) if r['event'] == 'train']
    assert steps == [1, 2, 3, 4]                                   # resumed at 3, not restarted
    assert ckpt.read_meta(out / 'last', 'tokenizer')['extra']['step'] == 4
    assert (out / 'val_000004.png').is_file()
    ev = subprocess.run([sys.executable, '-m', 'rodyn_ros.cli', 'eval-tokenizer', '--checkpoint',
                         str(out / 'tokenizer'), '--data', str(SAMPLE_DATASET), '--max-batches', '1',
                         '--out', str(tmp_path / 'eval.json')],
                        env=env, capture_output=True, text=True, timeout=300)
    assert ev.returncode == 0, ev.stderr[-3000:]
    assert 'LPIPS: skipped' in ev.stdout and '| dynamics |' in ev.stdout
    res = json.loads((tmp_path / 'eval.json').read_text())['results']
    assert np.isfinite(res['dynamics']['psnr']) and 'mask_iou' in res['context']
    other = subprocess.run([*base, '--config', str(_tiny_yaml(tmp_path / 'b.yaml', 6)), '--set', 'model.width=16'],
                           env=env, capture_output=True, text=True, timeout=300)
    assert other.returncode != 0 and 'another model config' in other.stderr


def test_reference_content_loss_trains_the_pre_blend_content():
    """With reference: true and loss.content > 0 the loss has a term on the new content alone, and it carries
    gradient to the content heads even where the gate copies the reference."""
    torch.manual_seed(0)
    cfg = TokenizerRunConfig(model=TokenizerConfig(**{**TINY, 'reference': True}), loss=LossConfig(content=0.5),
                             train=TrainConfig(context_frames=2, future_frames=2))
    model = Tokenizer(cfg.model)
    for m in cfg.model.modalities:   # gate shut: the blended output ignores the content heads
        torch.nn.init.constant_(model.dynamics_decoder.gate_heads[m].bias, 40.0)
    batch = sample_batch()
    inputs = model.prepare(batch)
    out = model(inputs, 2)
    loss, logs = compute_loss(model, out, inputs, batch, cfg)
    assert logs['dynamics/content'] > 0
    loss.backward()
    assert float(model.dynamics_decoder.heads['rgb'].weight.grad.abs().sum()) > 0
    no_content = TokenizerRunConfig(model=cfg.model, loss=LossConfig(content=0.0), train=cfg.train)
    model.zero_grad()
    out = model(inputs, 2)
    loss, logs = compute_loss(model, out, inputs, batch, no_content)
    assert 'dynamics/content' not in logs
    loss.backward()
    assert float(model.dynamics_decoder.heads['rgb'].weight.grad.abs().sum()) < 1e-6


def test_sigterm_saves_the_last_checkpoint_and_the_run_resumes(tmp_path):
    """`kill` (SIGTERM) of a training run saves `last` at the step it reached, as Ctrl-C does (exit 143 and
    a message saying how to resume), instead of losing everything since the last periodic checkpoint."""
    import signal
    import time

    cfg = _tiny_yaml(tmp_path / 'long.yaml', 100000)
    cfg.write_text(cfg.read_text().replace('ckpt_every: 2', 'ckpt_every: 100000').replace('val_every: 2',
                                                                                         'val_every: 100000'))
    out = tmp_path / 'run'
    env = {**os.environ, 'PYTHONPATH': str(REPO), 'OMP_NUM_THREADS': '1'}
    proc = subprocess.Popen([sys.executable, '-m', 'rodyn_ros.cli', 'train-tokenizer', '--data', str(SAMPLE_DATASET),
                             '--out', str(out), '--config', str(cfg), '--no-progress'], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / 'log.jsonl'

    def steps() -> list[int]:
        if not log.is_file():
            return []
        return [r['step'] for r in map(json.loads, log.read_text().splitlines()) if r['event'] == 'train']

    try:
        deadline = time.monotonic() + 240
        while len(steps()) < 3 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert len(steps()) >= 3, proc.communicate(timeout=30)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err[-3000:]
    assert 'terminated (SIGTERM)' in err and 'run the same command to resume' in err
    saved = ckpt.read_meta(out / 'last', 'tokenizer')['extra']['step']
    assert saved >= 3 and saved >= max(steps()), (saved, steps())


def test_init_fine_tunes_from_a_tokenizer_or_a_world_model_and_train_ar_follows_the_lineage(tmp_path):
    """train-tokenizer --init: a new run starts from another checkpoint's tokenizer (its architecture and
    weights, not the config's), records where it came from, and train-ar --init then accepts a world model of
    the tokenizer it was fine-tuned from; an unrelated tokenizer is still refused."""
    from tiny_models import write_tiny_checkpoints

    from rodyn_ros.config import ConfigError, load_config, to_dict
    from rodyn_ros.train import ar
    from rodyn_ros.train.reconstruction import train

    run = TokenizerRunConfig(model=TokenizerConfig(**TINY, depth_mean=1.2, depth_std=0.3))
    torch.manual_seed(0)
    start = Tokenizer(run.model)
    ckpt.save(tmp_path / 'tok', 'tokenizer', to_dict(run), {f'model.{k}': v for k, v in start.state_dict().items()})
    tiny = {'train.steps': 2, 'train.batch_size': 2, 'train.val_every': 100, 'train.ckpt_every': 100,
            'train.log_every': 1, 'train.warmup_steps': 1, 'train.device': 'cpu', 'train.lr': 1e-12,
            'model.width': 16}                           # ignored: the architecture is the init's
    for source, prefix in ((tmp_path / 'tok', 'model.'), (write_tiny_checkpoints(tmp_path)[0], 'tokenizer.')):
        out = tmp_path / f'ft_{source.name}'
        train(load_config(TokenizerRunConfig, overrides={**tiny, 'train.init': str(source)}), SAMPLE_DATASET, out,
              progress=False)
        got = load_tokenizer(out / 'tokenizer').state_dict()
        _, want = ckpt.load(source)
        names = [k[len(prefix):] for k in want if k.startswith(prefix)]
        assert set(got) == set(names)
        # lr ~0: every weight is the init's, but for the codebooks' running statistics
        assert all(torch.allclose(got[k], want[prefix + k].float(), atol=1e-6) for k in names if 'vq' not in k)
        meta = ckpt.read_meta(out / 'tokenizer', 'tokenizer')
        src_sha = ckpt.read_meta(source)['sha256'] if prefix == 'model.' else 'tiny'
        assert meta['extra']['init'] == {'from': str(source), 'kind': ckpt.read_meta(source)['kind'],
                                         'tokenizer_sha256': src_sha, 'ancestors': []}
        assert meta['config']['model']['width'] == 32
        start_event = json.loads((out / 'log.jsonl').read_text().splitlines()[0])
        assert start_event['init']['from'] == str(source)
    with pytest.raises(ConfigError, match='expected a tokenizer or a world model'):
        train(load_config(TokenizerRunConfig, overrides={**tiny, 'train.init': str(tmp_path / 'mask_net')}),
              SAMPLE_DATASET, tmp_path / 'bad', progress=False)

    common = {'train.future_frames': 2, 'train.batch_size': 4, 'train.steps': 2, 'train.val_every': 100,
              'train.ckpt_every': 100, 'train.device': 'cpu', 'model.width': 32, 'model.depth': 1,
              'model.heads': 2, 'model.max_future_frames': 2}
    ar.train(load_config(ar.ARRunConfig, overrides={**common, 'train.tokenizer': str(tmp_path / 'tok')}),
             SAMPLE_DATASET, tmp_path / 'ar', progress=False)
    follow = {**common, 'train.tokenizer': str(tmp_path / 'ft_tok' / 'tokenizer'),
              'train.init': str(tmp_path / 'ar' / 'world_model')}
    ar.train(load_config(ar.ARRunConfig, overrides=follow), SAMPLE_DATASET, tmp_path / 'ar_ft', progress=False)
    assert ckpt.read_meta(tmp_path / 'ar_ft' / 'world_model')['config']['tokenizer_sha256'] == \
        ckpt.read_meta(tmp_path / 'ft_tok' / 'tokenizer')['sha256']
    unrelated = {**follow, 'train.tokenizer': str(tmp_path / 'ft_world_model' / 'tokenizer')}
    with pytest.raises(ConfigError, match='another tokenizer'):
        ar.train(load_config(ar.ARRunConfig, overrides=unrelated), SAMPLE_DATASET, tmp_path / 'ar_bad',
                 progress=False)


def test_object_weight_raises_the_cost_of_errors_on_object_pixels_only():
    """loss.object_weight: an error on movable-object pixels costs more with it, an error elsewhere costs less
    (the weighted mean's denominator grows), and no object mask (or weight 0) is the plain loss."""
    from rodyn_ros.model.losses import reconstruction_losses

    target = {'rgb': torch.zeros(2, 3, 8, 8)}
    objects = torch.zeros(2, 1, 8, 8)
    objects[:, :, 2:4, 2:4] = 1
    on_object, elsewhere = torch.zeros(2, 3, 8, 8), torch.zeros(2, 3, 8, 8)
    on_object[:, :, 2:4, 2:4] = 1
    elsewhere[:, :, 6:8, 6:8] = 1
    robot = torch.zeros(2, 1, 8, 8)
    plain, weighted = LossConfig(), LossConfig(object_weight=4.0)

    def l1(pred, cfg, obj):
        return float(reconstruction_losses({'rgb': pred}, target, robot, cfg, obj)['rgb_l1'])
    assert l1(on_object, weighted, objects) > 3 * l1(on_object, plain, objects)
    assert l1(elsewhere, weighted, objects) < l1(elsewhere, plain, objects)
    assert l1(on_object, weighted, None) == l1(on_object, plain, objects) == l1(on_object, plain, None)


def test_bad_config_files_and_output_paths_are_one_line_errors(tmp_path, capsys):
    """Malformed YAML, a YAML list, a directory as --config, `--set a.b.c` through a setting, and an output
    path that is a file: `error: ...` and exit status 2 from `rodyn`, never a traceback."""
    from rodyn_ros import cli
    from rodyn_ros.config import ConfigError, load_config
    from rodyn_ros.train.reconstruction import TokenizerRunConfig

    (tmp_path / 'broken.yaml').write_text('train: [1,\n')
    (tmp_path / 'list.yaml').write_text('- 1\n- 2\n')
    for path, match in ((tmp_path / 'broken.yaml', 'not readable YAML'), (tmp_path / 'list.yaml', 'a mapping'),
                        (tmp_path, 'is a directory')):
        with pytest.raises(ConfigError, match=match):
            load_config(TokenizerRunConfig, path)
    (tmp_path / 'lr.yaml').write_text('train:\n  lr: 0.001\n')
    with pytest.raises(ConfigError, match='train.lr is a setting, not a section'):
        load_config(TokenizerRunConfig, tmp_path / 'lr.yaml', {'train.lr.x': 1})
    with pytest.raises(ConfigError, match='train.lr: expected a number'):
        load_config(TokenizerRunConfig, None, {'train.lr.x': 1})
    (tmp_path / 'a_file').write_text('x\n')
    base = ['train-tokenizer', '--data', str(SAMPLE_DATASET), '--steps', '1']
    for extra in (['--out', str(tmp_path / 'run'), '--config', str(tmp_path / 'broken.yaml')],
                  ['--out', str(tmp_path / 'a_file')],
                  ['--out', str(tmp_path / 'res'), '--set', 'model.resolution=128']):   # a 64x64 store
        assert cli.main(base + extra) == 2
        err = capsys.readouterr().err
        assert err.startswith('error: ') and 'Traceback' not in err, err
    assert 'does not match the data' in err and not (tmp_path / 'res').exists()


def test_motion_path_starts_as_the_plain_blend_and_moves_every_modality_together():
    """model.motion: with its heads at their zero start the warp is the identity, so a fine-tune that adds the
    motion path to a checkpoint begins from that checkpoint's exact outputs; a displacement field moves rgb,
    depth and mask by the same pixels (backward: output p shows the reference at p + flow)."""
    from rodyn_ros.model.tokenizer import warp_reference
    from rodyn_ros.train.reconstruction import load_init

    torch.manual_seed(0)
    plain = Tokenizer(TokenizerConfig(**{**TINY, 'reference': True})).eval()
    moving = Tokenizer(TokenizerConfig(**{**TINY, 'reference': True, 'motion': True})).eval()
    load_init(moving, {f'model.{k}': v for k, v in plain.state_dict().items()})
    batch = sample_batch()
    with torch.no_grad():
        a, b = plain(plain.prepare(batch), 2), moving(moving.prepare(batch), 2)
    for m in plain.cfg.modalities:
        assert torch.equal(a['dynamics'][m], b['dynamics'][m]), m
    assert b['dynamics_flow'].abs().max() == 0

    ref = {'rgb': torch.zeros(1, 3, 16, 16), 'depth': torch.zeros(1, 2, 16, 16), 'mask': torch.zeros(1, 1, 16, 16)}
    for v in ref.values():
        v[0, :, 5, 9] = 1.0
    flow = torch.zeros(1, 2, 16, 16)
    flow[:, 0], flow[:, 1] = 3 * 2 / 16, -2 * 2 / 16          # pull from 3 px right and 2 px up
    for m, v in warp_reference(ref, flow).items():
        assert torch.nonzero(v[0, 0] > 0.5).tolist() == [[7, 6]], m
    with pytest.raises(ValueError, match='needs reference: true'):
        TokenizerConfig(**{**TINY, 'motion': True})
    with pytest.raises(ckpt.CheckpointError, match='missing'):   # only the motion heads may be absent
        load_init(moving, {f'model.{k}': v for k, v in plain.state_dict().items() if 'gate_heads' not in k})


def test_object_flow_loss_is_zero_at_the_masks_centroid_shift_and_trains_the_flow():
    """loss.flow_object: on a square that moved 4 px right, the flow that pulls its pixels from 4 px left costs
    nothing, a zero flow costs 4 px; frames whose mask vanished or whose reference has none do not count. Through
    the tokenizer, the term reaches the motion heads."""
    from rodyn_ros.model.losses import object_flow_loss

    ref, fut = torch.zeros(3, 1, 32, 32), torch.zeros(3, 1, 32, 32)
    ref[:, :, 10:16, 8:14] = 1
    fut[:, :, 10:16, 12:18] = 1
    fut[1] = 0                                   # vanished: not counted
    ref[2] = 0                                   # no reference mask: not counted
    right = torch.zeros(3, 2, 32, 32)
    right[:, 0] = -4 * 2 / 32
    assert float(object_flow_loss(right, fut, ref)) == pytest.approx(0.0, abs=1e-5)
    assert float(object_flow_loss(torch.zeros(3, 2, 32, 32), fut, ref)) == pytest.approx(4.0, rel=1e-4)
    assert float(object_flow_loss(right, torch.zeros_like(fut), ref)) == 0.0

    torch.manual_seed(0)
    cfg = TokenizerRunConfig(model=TokenizerConfig(**{**TINY, 'reference': True, 'motion': True}),
                             loss=LossConfig(warp=0.5, flow_object=1.0),
                             train=TrainConfig(context_frames=2, future_frames=2))
    model = Tokenizer(cfg.model)
    batch = sample_batch()
    batch['object_mask'] = torch.zeros_like(batch['robot_mask'])
    batch['object_mask'][:, :2, 20:26, 20:26] = 1      # an object that moves 3 px down after the context
    batch['object_mask'][:, 2:, 23:29, 20:26] = 1
    batch['object_mask_valid'] = torch.ones_like(batch['robot_mask_valid'])
    inputs = model.prepare(batch)
    loss, logs = compute_loss(model, model(inputs, 2), inputs, batch, cfg)
    assert logs['dynamics/flow_object'] == pytest.approx(3.0, rel=1e-3) and logs['dynamics/warp'] > 0
    loss.backward()
    assert float(model.dynamics_decoder.flow_coarse.bias.grad.abs().sum()) > 0


def test_freeze_context_trains_the_dynamics_pair_only(tmp_path):
    """train.freeze_context: the context pair's weights and codebook are exactly those of the start checkpoint
    (no context loss, no code restarts), while the dynamics pair learns."""
    from rodyn_ros.config import load_config, to_dict
    from rodyn_ros.train.reconstruction import train

    run = TokenizerRunConfig(model=TokenizerConfig(**{**TINY, 'reference': True}))
    torch.manual_seed(0)
    start = Tokenizer(run.model)
    ckpt.save(tmp_path / 'tok', 'tokenizer', to_dict(run), {f'model.{k}': v for k, v in start.state_dict().items()})
    overrides = {'train.steps': 3, 'train.batch_size': 2, 'train.val_every': 100, 'train.ckpt_every': 100,
                 'train.log_every': 1, 'train.warmup_steps': 1, 'train.device': 'cpu', 'train.lr': 1e-2,
                 'train.init': str(tmp_path / 'tok'), 'train.freeze_context': True, 'model.reference': True,
                 'model.motion': True,
                 'loss.warp': 0.5}
    train(load_config(TokenizerRunConfig, overrides=overrides), SAMPLE_DATASET, tmp_path / 'ft', progress=False)
    got, want = load_tokenizer(tmp_path / 'ft' / 'tokenizer'), start.state_dict()
    assert got.cfg.motion
    for k, v in got.state_dict().items():
        if k.startswith('context_'):
            assert torch.equal(v, want[k]), k
    assert not torch.equal(got.state_dict()['dynamics_decoder.flow_coarse.weight'],
                           torch.zeros_like(got.state_dict()['dynamics_decoder.flow_coarse.weight']))


def test_motion_gate_copies_the_unmoved_reference_where_it_says_stay():
    """model.motion_gate: per pixel the blend's reference is the moved one (gate 1) or the unmoved one (gate 0),
    so a still object is copied exactly even where the flow is not exactly zero; a fine-tune may add the gate
    to a motion checkpoint."""
    from rodyn_ros.train.reconstruction import load_init

    torch.manual_seed(0)
    base = {**TINY, 'reference': True, 'motion': True}
    gated = Tokenizer(TokenizerConfig(**base, motion_gate=True)).eval()
    load_init(gated, {f'model.{k}': v for k, v in Tokenizer(TokenizerConfig(**base)).state_dict().items()})
    dec = gated.dynamics_decoder
    # added by the fine-tune, the gate starts at 'unmoved' (the plain blend), the flow at zero
    from rodyn_ros.model.tokenizer import MOTION_STAY_LOGIT
    assert torch.all(dec.flow_stay.bias == MOTION_STAY_LOGIT) and not dec.flow_stay.weight.any()
    assert torch.sigmoid(torch.tensor(MOTION_STAY_LOGIT)) < 0.02
    torch.nn.init.constant_(dec.flow_coarse.bias, 0.3)            # a flow that is not zero anywhere
    batch = sample_batch()
    inputs = gated.prepare(batch)
    _, memory = gated.encode_context({m: v[:, :2] for m, v in inputs.items()})
    dyn = gated.encode_dynamics({m: v[:, 2:] for m, v in inputs.items()}, memory)
    for m in gated.cfg.modalities:                                 # the blend's gate: copy its reference
        torch.nn.init.constant_(dec.gate_heads[m].bias, 40.0)
    with torch.no_grad():
        torch.nn.init.constant_(dec.flow_stay.bias, -40.0)         # stay: the unmoved newest context frame
        stay = gated.to_physical(gated.decode_dynamics(dyn.z_q, memory))
        torch.nn.init.constant_(dec.flow_stay.bias, 40.0)          # move: the warped frame
        moved = gated.to_physical(gated.decode_dynamics(dyn.z_q, memory))
    for k in range(2):
        assert torch.equal(stay['rgb'][:, k], batch['rgb'][:, 1])
    assert not torch.equal(moved['rgb'][:, 0], batch['rgb'][:, 1])
    with pytest.raises(ValueError, match='needs motion: true'):
        TokenizerConfig(**{**TINY, 'reference': True, 'motion_gate': True})


def test_gate_target_opens_the_motion_gate_where_the_moved_reference_is_nearer():
    """loss.gate_target: the target is 1 where the warped rgb is nearer the real frame, 0 where the unmoved one
    is, and pixels within gate_margin do not count; through the tokenizer its gradient reaches the gate's head
    (model.motion_gate) and points the right way."""
    from rodyn_ros.model.losses import gate_target_loss

    target = torch.zeros(1, 3, 4, 4)
    warped, unmoved = target.clone(), target.clone()
    unmoved[..., :2, :] = 0.5                  # top half: the moved reference is right
    warped[..., 2:, :2] = 0.5                  # bottom left: the unmoved one is; bottom right: a tie
    logit = torch.zeros(1, 1, 4, 4, requires_grad=True)
    loss = gate_target_loss(logit, warped, unmoved, target, margin=0.02)
    loss.backward()
    g = logit.grad[0, 0]
    assert (g[:2] < 0).all() and (g[2:, :2] > 0).all() and (g[2:, 2:] == 0).all()   # open / shut / no say
    assert float(loss.detach()) == pytest.approx(float(torch.log(torch.tensor(2.0))), rel=1e-5)
    assert float(gate_target_loss(logit, target, target, target, 0.02)) == 0.0         # nothing decided
    logit.grad = None                          # keep_exact: where the copy is already right, stay shut
    gate_target_loss(logit, warped, unmoved, target, margin=0.02, keep_exact=True).backward()
    g = logit.grad[0, 0]
    assert (g[:2] < 0).all() and (g[2:] > 0).all()

    torch.manual_seed(0)
    cfg = TokenizerRunConfig(model=TokenizerConfig(**{**TINY, 'reference': True, 'motion': True,
                                                      'motion_gate': True}),
                             loss=LossConfig(warp=0.5, gate_target=1.0),
                             train=TrainConfig(context_frames=2, future_frames=2))
    model = Tokenizer(cfg.model)
    with torch.no_grad():                      # a non-zero flow, so the warped reference differs from the unmoved
        model.dynamics_decoder.flow_coarse.bias.fill_(0.3)
    batch = sample_batch()
    inputs = model.prepare(batch)
    loss, logs = compute_loss(model, model(inputs, 2), inputs, batch, cfg)
    assert logs['dynamics/gate_target'] > 0
    loss.backward()
    assert float(model.dynamics_decoder.flow_stay.weight.grad.abs().sum()) > 0


def test_eval_tokenizer_reads_a_world_models_tokenizer_half(tmp_path):
    """eval-tokenizer on a world-model checkpoint measures its tokenizer: the same tensors as the tokenizer
    half loaded on its own, and a mask-net checkpoint is still refused by kind (exit 2, no traceback)."""
    from tiny_models import write_tiny_checkpoints

    from rodyn_ros import cli
    from rodyn_ros.model.checkpoint_kinds import load_tokenizer_with_meta, load_world_model

    wm, mask = write_tiny_checkpoints(tmp_path)
    tok, meta = load_tokenizer_with_meta(wm)
    assert meta['sha256'] == ckpt.read_meta(wm, 'world_model')['config']['tokenizer_sha256']
    ref = load_world_model(wm).tokenizer
    assert all(torch.equal(a, b) for a, b in zip(tok.state_dict().values(), ref.state_dict().values()))
    out = tmp_path / 'eval.json'
    assert cli.main(['eval-tokenizer', '--checkpoint', str(wm), '--data', str(SAMPLE_DATASET), '--max-batches', '1',
                     '--batch-size', '2', '--future-frames', '2', '--out', str(out)]) == 0
    assert np.isfinite(json.loads(out.read_text())['results']['dynamics']['psnr'])
    assert cli.main(['eval-tokenizer', '--checkpoint', str(mask), '--data', str(SAMPLE_DATASET)]) == 2


def test_object_motion_starts_at_the_checkpoint_and_moves_the_object_layer_rigidly():
    """model.object_motion: added by a fine-tune it changes nothing at first (no pixel is the object, zero
    shift); a layer that covers a square, given a shift, pulls exactly the square's moved pixels from where it
    was (in front of the dense field) and draws them from the moved reference; loss.object_layer trains the
    layer towards the reference's object mask and loss.object_shift the shift towards the mask's centroid
    shift."""
    from rodyn_ros.model.losses import object_layer_loss
    from rodyn_ros.model.tokenizer import OBJECT_LAYER_LOGIT
    from rodyn_ros.train.reconstruction import load_init

    torch.manual_seed(0)
    base = {**TINY, 'reference': True, 'motion': True, 'motion_gate': True}
    plain = Tokenizer(TokenizerConfig(**base)).eval()
    obj = Tokenizer(TokenizerConfig(**base, object_motion=True)).eval()
    load_init(obj, {f'model.{k}': v for k, v in plain.state_dict().items()})
    batch = sample_batch()
    with torch.no_grad():
        a, b = plain(plain.prepare(batch), 2), obj(obj.prepare(batch), 2)
    for m in plain.cfg.modalities:   # sigmoid(-6) of the dense field is replaced by a zero shift: 1e-3 close
        assert torch.allclose(a['dynamics'][m], b['dynamics'][m], atol=2e-3), m
    assert b['dynamics_object_shift'].abs().max() == 0
    assert torch.all(torch.sigmoid(b['dynamics_object_layer_logit']) < 0.01)
    with pytest.raises(ValueError, match='needs motion: true'):
        TokenizerConfig(**{**TINY, 'reference': True, 'object_motion': True})

    # a layer that is exactly the square at rows 4-7, cols 4-7; a shift of +4 px right (grid units: 4 * 2 / 16)
    dec = obj.dynamics_decoder
    res = obj.cfg.resolution
    square = torch.full((1, 1, res, res), -40.0)
    square[..., 4:8, 4:8] = 40.0
    dec.flow_object_layer.forward = lambda x: square.expand(x.shape[0], -1, -1, -1)
    shift = torch.tensor([[4 * 2 / res, 0.0]])
    dec.object_shift = lambda x, layer: shift.expand(x.shape[0], -1)
    inputs = obj.prepare(batch)
    with torch.no_grad():
        out = obj(inputs, 2)
    flow = out['dynamics_flow'][0, 0]
    assert torch.allclose(flow[0, 4:8, 8:12], torch.full((4, 4), -4 * 2 / res), atol=1e-5)   # pulls 4 px left
    ref = inputs['rgb'][0, 1]
    warped = out['dynamics_warped']['rgb'][0, 0]
    assert torch.allclose(warped[:, 4:8, 8:12], ref[:, 4:8, 4:8], atol=1e-5)   # the square, moved rigidly
    del dec.flow_object_layer.forward, dec.object_shift

    # the layer's loss (BCE + dice): it pulls the object's pixels in; only frames with a mask count
    logit = torch.full((2, 1, 8, 8), OBJECT_LAYER_LOGIT, requires_grad=True)
    mask = torch.zeros(2, 1, 8, 8)
    mask[:, :, 2:4, 2:4] = 1
    loss = object_layer_loss(logit, mask, torch.tensor([True, False]))
    loss.backward()
    assert float(loss.detach()) > 1.0 and (logit.grad[0, 0, 2:4, 2:4] < 0).all() and (logit.grad[1] == 0).all()
    assert float(object_layer_loss(logit, mask, torch.tensor([False, False]))) == 0.0

    cfg = TokenizerRunConfig(model=TokenizerConfig(**base, object_motion=True),
                             loss=LossConfig(warp=0.5, flow_object=1.0, object_layer=1.0, object_shift=1.0),
                             train=TrainConfig(context_frames=2, future_frames=2))
    model = Tokenizer(cfg.model)
    with torch.no_grad():   # a layer that already sees something, so the shift matters to the flow
        model.dynamics_decoder.flow_object_layer[-1].bias.fill_(0.0)
    batch['object_mask'] = torch.zeros_like(batch['robot_mask'])
    batch['object_mask'][:, :2, 20:26, 20:26] = 1
    batch['object_mask'][:, 2:, 23:29, 20:26] = 1
    batch['object_mask_valid'] = torch.ones_like(batch['robot_mask_valid'])
    inputs = model.prepare(batch)
    loss, logs = compute_loss(model, model(inputs, 2), inputs, batch, cfg)
    assert logs['dynamics/object_layer'] > 0 and logs['dynamics/flow_object'] > 0
    assert logs['dynamics/object_shift'] == pytest.approx(3.0, rel=1e-3)   # zero shift, 3 px down
    loss.backward()
    assert float(model.dynamics_decoder.flow_object_shift[-1].weight.grad.abs().sum()) > 0
    assert float(model.dynamics_decoder.flow_object_layer[-1].weight.grad.abs().sum()) > 0


def test_object_motion_heads_get_their_own_learning_rate_scale():
    """train.object_motion_lr_scale: the optimizer's second group holds exactly object_motion's heads, with the
    scale that engine.run_loop multiplies the schedule's rate by; a model without them has one group."""
    from rodyn_ros.model.tokenizer import OBJECT_MOTION_HEADS
    from rodyn_ros.train.reconstruction import param_groups

    tc = TrainConfig(object_motion_lr_scale=25.0)
    base = {**TINY, 'reference': True, 'motion': True, 'motion_gate': True}
    model = Tokenizer(TokenizerConfig(**base, object_motion=True))
    groups = param_groups(model, tc)
    heads = {id(p) for n, p in model.named_parameters() if n.split('.')[1] in OBJECT_MOTION_HEADS}
    assert len(groups) == 2 and groups[1]['lr_scale'] == 25.0 and {id(p) for p in groups[1]['params']} == heads
    assert len(groups[0]['params']) + len(heads) == len(list(model.parameters()))
    assert len(param_groups(Tokenizer(TokenizerConfig(**base)), tc)) == 1
    with pytest.raises(Exception, match='object_motion_lr_scale'):
        TrainConfig(object_motion_lr_scale=0.0)


def test_object_shift_loss_counts_only_frames_whose_object_is_in_view():
    """loss.object_shift: the shift that matches the mask's centroid shift costs nothing, a still object's
    target is zero, and a frame whose object vanished or halved does not count."""
    from rodyn_ros.model.losses import object_shift_loss

    ref, fut = torch.zeros(3, 1, 32, 32), torch.zeros(3, 1, 32, 32)
    ref[:, :, 10:16, 8:14] = 1
    fut[0, :, 12:18, 13:19] = 1                  # moved 5 px right, 2 px down
    fut[1, :, 10:16, 8:14] = 1                   # still
    fut[2, :, 10:12, 8:10] = 1                   # mostly hidden: not counted
    right = torch.tensor([[5 * 2 / 32, 2 * 2 / 32], [0.0, 0.0], [9.0, 9.0]])
    assert float(object_shift_loss(right, fut, ref)) == pytest.approx(0.0, abs=1e-5)
    assert float(object_shift_loss(torch.zeros(3, 2), fut, ref)) == pytest.approx(3.5, rel=1e-5)   # (7 + 0) / 2
    assert float(object_shift_loss(right, torch.zeros_like(fut), ref)) == 0.0


def test_object_layer_warmup_fits_the_layer_alone_on_single_frames():
    """train.object_layer_warmup: before a fine-tune's first step the object layer is fitted alone on single
    training frames of the store's object masks; its loss falls, and nothing but the layer changes."""
    from rodyn_ros.train.reconstruction import fit_object_layer

    torch.manual_seed(0)
    model = Tokenizer(TokenizerConfig(**{**TINY, 'reference': True, 'motion': True, 'object_motion': True}))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    res = fit_object_layer(model, SAMPLE_DATASET, TrainConfig(object_layer_warmup=40), 'cpu', progress=False)
    assert res['last'] < res['first']
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith('dynamics_decoder.flow_object_layer.') for k in changed)


def test_object_min_shift_treats_sub_threshold_shifts_as_none():
    """model.object_min_shift: a shift under the threshold (pixels, on both axes) becomes zero, so the object is
    copied where it was; a longer one is kept as it is."""
    torch.manual_seed(0)
    base = {**TINY, 'reference': True, 'motion': True, 'motion_gate': True, 'object_motion': True}
    dec = Tokenizer(TokenizerConfig(**base, object_min_shift=1.0)).dynamics_decoder
    res = dec.cfg.resolution
    with torch.no_grad():
        head = dec.flow_object_shift[-1]
        raw = lambda px: float(torch.atanh(torch.tensor(px * 2 / res / (2 * dec.cfg.max_flow))))  # noqa: E731
        head.bias.copy_(torch.tensor([raw(0.4), 0.0, 0.0]))            # 0.4 px right: under the threshold
        x, layer = torch.randn(2, dec.cfg.context_grid ** 2, dec.cfg.width), torch.ones(2, 1, res, res)
        assert torch.equal(dec.object_shift(x, layer), torch.zeros(2, 2))
        head.bias.copy_(torch.tensor([0.0, raw(3.0), 0.0]))            # 3 px down: kept
        shift = dec.object_shift(x, layer)
        assert torch.allclose(shift[:, 1] * res / 2, torch.full((2,), 3.0), rtol=1e-4) and (shift[:, 0] == 0).all()
    with pytest.raises(ValueError, match='object_min_shift'):
        TokenizerConfig(**base, object_min_shift=-1.0)


def test_eval_tokenizer_object_shift_oracle_and_min_shift(tmp_path, capsys):
    """rodyn eval-tokenizer --object-shift oracle (the masks' centroid shift in place of the read-out) and
    --object-min-shift run on an object_motion checkpoint and say so in their JSON; a checkpoint without
    object_motion is refused with a clear error."""
    import json

    from rodyn_ros import cli
    from rodyn_ros.config import to_dict

    torch.manual_seed(0)
    for name, extra in (('obj', {'object_motion': True}), ('plain', {})):
        run = TokenizerRunConfig(model=TokenizerConfig(**{**TINY, 'reference': True, 'motion': True, **extra}))
        ckpt.save(tmp_path / name, 'tokenizer', to_dict(run),
                  {f'model.{k}': v for k, v in Tokenizer(run.model).state_dict().items()})
    base = ['eval-tokenizer', '--data', str(SAMPLE_DATASET), '--split', 'all', '--batch-size', '2', '--max-batches',
            '1']
    for extra in (['--object-shift', 'oracle'], ['--object-min-shift', '1.0']):
        out = tmp_path / f'{extra[0][2:]}.json'
        assert cli.main([*base, '--checkpoint', str(tmp_path / 'obj'), *extra, '--out', str(out)]) == 0
        res = json.loads(out.read_text())
        assert res['object_shift'] == ('oracle' if 'oracle' in extra else 'model')
        assert res['object_min_shift'] == (1.0 if '1.0' in extra else 0.0) and 'dynamics' in res['results']
    capsys.readouterr()
    assert cli.main([*base, '--checkpoint', str(tmp_path / 'plain'), '--object-shift', 'oracle']) == 2
    assert 'no model.object_motion' in capsys.readouterr().err
    assert cli.main([*base, '--checkpoint', str(tmp_path / 'obj'), '--object-min-shift', '-2']) == 2
    assert 'object_min_shift' in capsys.readouterr().err
    # rodyn export --object-min-shift: the threshold set in the copy's config, the weights unchanged
    assert cli.main(['export', str(tmp_path / 'obj'), str(tmp_path / 'obj_min'), '--object-min-shift', '1.5']) == 0
    copy = load_tokenizer(tmp_path / 'obj_min')
    assert copy.cfg.object_min_shift == 1.5 and load_tokenizer(tmp_path / 'obj').cfg.object_min_shift == 0.0
    assert cli.main(['export', str(tmp_path / 'plain'), str(tmp_path / 'p2'), '--object-min-shift', '1']) == 2
    assert 'no tokenizer with model.object_motion' in capsys.readouterr().err
    # an invalid value is refused by the config's own check, named by its flag, and nothing is written
    assert cli.main(['export', str(tmp_path / 'obj'), str(tmp_path / 'bad'), '--object-min-shift', '-1']) == 2
    assert '--object-min-shift: ' in capsys.readouterr().err and not list(tmp_path.glob('bad*'))
