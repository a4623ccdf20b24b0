"""model.object_code: the object's shift found by block matching at the encoder, coded as two more tokens per
future frame, decoded by the object layer, predicted by the transformer in their own slots."""
from __future__ import annotations

import pytest
import torch
from test_tokenizer import TINY, sample_batch

from rodyn_ros.model.tokenizer import Tokenizer, TokenizerConfig, match_object_shift, quantize_shift
from rodyn_ros.model.transformer import TransformerConfig, WorldTransformer
from rodyn_ros.model.world_model import WorldModel
from rodyn_ros.train.ar import load_init

CODED = {**TINY, 'reference': True, 'motion': True, 'motion_gate': True, 'object_motion': True, 'object_code': True}


def coded_world_model(**kw) -> WorldModel:
    """A tiny, untrained world model on an object_code tokenizer (kw: more TransformerConfig keys)."""
    torch.manual_seed(0)
    tok = Tokenizer(TokenizerConfig(**CODED)).eval()
    tc = tok.cfg
    tr = WorldTransformer(TransformerConfig(
        width=32, depth=2, heads=2, context_frames=2, context_tokens=tc.context_tokens,
        context_vocab=tc.context_codebook, max_future_frames=4, parallel_decoding=True,
        dynamics_tokens=tc.dynamics_tokens, dynamics_vocab=tc.dynamics_vocab, code_tokens=2,
        code_vocab=tc.code_vocab, **kw)).eval()
    return WorldModel(tok, tr).eval()


def scene(shift: tuple[float, float], size: int = 64, robot_over: bool = False):
    """A textured background, and a textured 10x12 object at rows 20-29, cols 24-35, moved by `shift` (x, y) in
    the future frame (sub-pixel by bilinear resampling), uncovering new texture; optionally the robot covering the
    object's top there."""
    g = torch.Generator().manual_seed(0)
    ref = torch.rand(1, 3, size, size, generator=g) * 2 - 1
    layer = torch.zeros(1, 1, size, size)
    layer[..., 20:30, 24:36] = 1
    dx, dy = shift
    ys, xs = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing='ij')
    grid = torch.stack([(xs - dx) / size * 2 - 1, (ys - dy) / size * 2 - 1], -1)[None]
    moved_obj = torch.nn.functional.grid_sample(ref * layer, grid, align_corners=False)
    moved_layer = torch.nn.functional.grid_sample(layer, grid, align_corners=False)
    uncovered = torch.rand(1, 3, size, size, generator=g) * 2 - 1      # what lay under the object
    background = torch.where(layer > 0, uncovered, ref) if shift != (0.0, 0.0) else ref
    fut = background * (1 - moved_layer) + moved_obj
    mask = torch.full((1, 1, size, size), -6.0)
    if robot_over:
        mask[..., :25 + int(dy), :] = 6.0
        fut = torch.where(mask > 0, torch.zeros_like(fut), fut)
    return {'rgb': ref}, {'rgb': fut, 'mask': mask}, layer


@pytest.mark.parametrize('shift', [(3.0, -2.0), (-7.0, 5.0), (2.5, 0.0), (0.0, 0.0), (12.0, 9.0)])
def test_block_matching_finds_the_objects_shift(shift):
    ref, fut, layer = scene(shift)
    got = match_object_shift(ref, fut, layer, max_px=16, margin=0.2)[0]
    assert torch.allclose(got, torch.tensor(shift), atol=0.3), (got, shift)


def test_block_matching_ignores_the_robot_over_the_object_and_a_missing_layer():
    ref, fut, layer = scene((4.0, 0.0), robot_over=True)   # its top half covered: the rest still matches
    assert torch.allclose(match_object_shift(ref, fut, layer, 16, 0.2)[0], torch.tensor([4.0, 0.0]), atol=0.3)
    still, _, _ = scene((0.0, 0.0))
    noisy = {'rgb': still['rgb'] + 0.01 * torch.randn(still['rgb'].shape, generator=torch.Generator().manual_seed(1))}
    assert match_object_shift(still, noisy, layer, 16, 0.2).abs().max() == 0   # zero unless clearly better
    ref, fut, _ = scene((4.0, 0.0))
    assert match_object_shift(ref, fut, torch.zeros_like(layer), 16, 0.2).abs().max() == 0   # no object


def test_shift_codes_round_to_the_nearest_value():
    cfg = TokenizerConfig(**CODED)
    v = cfg.shift_values
    assert len(v) == cfg.code_vocab == 2 * len(cfg.object_code_bins) + 1 and v[len(v) // 2] == 0.0
    idx = quantize_shift(torch.tensor([[0.2, -0.2], [2.6, -8.8], [40.0, -40.0]]), v)
    assert [[v[i] for i in row] for row in idx.tolist()] == [[0.0, 0.0], [2.5, -8.0], [16.0, -16.0]]
    with pytest.raises(ValueError, match='needs object_motion: true'):
        TokenizerConfig(**{**CODED, 'object_motion': False})
    with pytest.raises(ValueError, match='increasing'):
        TokenizerConfig(**{**CODED, 'object_code_bins': [1.0, 0.5]})
    with pytest.raises(ValueError, match='max_flow'):
        TokenizerConfig(**{**CODED, 'object_code_bins': [1.0, 20.0]})


def test_coded_frames_carry_two_more_tokens_that_decode_to_their_shift():
    torch.manual_seed(0)
    tok = Tokenizer(TokenizerConfig(**CODED)).eval()
    cfg = tok.cfg
    assert cfg.dynamics_tokens == cfg.quantized_tokens + 2 and cfg.dynamics_vocab == cfg.dynamics_codebook + 29
    inputs = tok.prepare(sample_batch())
    with torch.no_grad():
        _, memory = tok.encode_context({m: v[:, :2] for m, v in inputs.items()})
        dyn = tok.encode_dynamics({m: v[:, 2:] for m, v in inputs.items()}, memory)
        assert dyn.ids.shape == (2, 2, cfg.dynamics_tokens) and dyn.shift.shape == (2, 2, 2)
        assert int(dyn.ids[..., :-2].max()) < cfg.dynamics_codebook <= int(dyn.ids[..., -2:].min())
        assert torch.allclose(tok.code_shift(dyn.ids[..., -2:] - cfg.dynamics_codebook), dyn.shift)
        a = tok.decode_dynamics(dyn.z_q, memory, shift=dyn.shift)
        b = tok.decode_ids(dyn.ids, memory)
        for m in a:
            assert torch.allclose(a[m], b[m], atol=1e-5), m
        # a coded shift moves the layer: with a layer over the whole frame, a +4 px code pulls the frame 4 px
        ids = dyn.ids.clone()
        four = cfg.shift_values.index(4.0)
        ids[..., -2] = cfg.dynamics_codebook + four
        _, shift = tok.split_ids(ids)
        assert torch.allclose(shift[..., 0], torch.full((2, 2), 4 * 2 / cfg.resolution))
        with pytest.raises(ValueError, match='needs it'):
            tok.decode_dynamics(dyn.z_q, memory)
        bad = dyn.ids.clone()
        bad[0, 0, -1] = cfg.dynamics_vocab
        with pytest.raises(ValueError, match='object_code ids'):
            tok.decode_ids(bad, memory)


def test_the_transformer_draws_each_slot_from_its_own_ids_and_widens_a_plain_checkpoint():
    torch.manual_seed(0)
    tok = Tokenizer(TokenizerConfig(**CODED)).eval()
    tc = tok.cfg
    common = dict(width=32, depth=2, heads=2, context_frames=2, context_tokens=tc.context_tokens,
                  context_vocab=tc.context_codebook, max_future_frames=4, parallel_decoding=True)
    plain = WorldTransformer(TransformerConfig(**common, dynamics_tokens=tc.quantized_tokens,
                                               dynamics_vocab=tc.dynamics_codebook))
    tr = WorldTransformer(TransformerConfig(**common, dynamics_tokens=tc.dynamics_tokens,
                                            dynamics_vocab=tc.dynamics_vocab, code_tokens=2, code_vocab=tc.code_vocab))
    load_init(tr, plain.state_dict())   # the trained rows kept, [E] moved to its new id
    old = plain.state_dict()
    n = tc.context_codebook + tc.dynamics_codebook
    assert torch.equal(tr.token_embed.weight[:n], old['token_embed.weight'][:n])
    assert torch.equal(tr.token_embed.weight[tr.cfg.pad_id], old['token_embed.weight'][n])
    assert torch.equal(tr.head.weight[:tc.dynamics_codebook], old['head.weight'])
    assert torch.equal(tr.dynamics_slot[:tc.quantized_tokens], old['dynamics_slot'])
    with pytest.raises(ValueError, match='both or neither'):
        TransformerConfig(**common, dynamics_tokens=18, dynamics_vocab=93, code_tokens=2)

    wm = WorldModel(tok, tr).eval()
    with pytest.raises(ValueError, match='disagree'):
        WorldModel(tok, plain)
    batch = sample_batch(k=0)
    ctx = {k: batch[k] for k in ('rgb', 'depth', 'robot_mask', 'robot_mask_valid')}
    ctx.update(ee_pose=torch.zeros(2, 2, 7), gripper=torch.zeros(2, 2))
    plan = torch.linspace(0, 0.05, 24).view(1, 3, 8).repeat(2, 1, 1)
    for passes in (None, 4):
        res = wm.rollout(ctx, plan, n_samples=2, passes=passes, seed=3)
        ids = res.tokens
        assert ids.shape[-1] == tc.dynamics_tokens
        assert int(ids[..., :-2].max()) < tc.dynamics_codebook <= int(ids[..., -2:].min())
        assert int(ids.max()) < tc.dynamics_vocab and res.rgb.shape[-3:] == (64, 64, 3)
    h = torch.randn(3, 32)
    assert (tr.logits(h, tc.dynamics_tokens - 1)[:, :tc.dynamics_codebook] <= -1e4).all()
    assert (tr.logits(h, 0)[:, tc.dynamics_codebook:] <= -1e4).all()
    with pytest.raises(ValueError, match='slot'):
        tr.logits(h)


def test_eval_tokenizer_scores_the_coded_shift_against_the_object_masks():
    from rodyn_ros.eval.reconstruction import code_shift_errors

    om = torch.zeros(1, 4, 64, 64)
    om[:, :2, 10:20, 10:20] = 1            # context: still
    om[:, 2, 10:20, 13:23] = 1             # future frame 1: moved 3 px right
    om[:, 3, 10:20, 10:20] = 1             # future frame 2: back where it was
    batch = {'object_mask': om, 'object_mask_valid': torch.ones(1, 4, dtype=torch.bool)}
    px = torch.tensor([[[3.0, 0.0], [0.5, 0.0]]])                       # right; a still object moved by mistake
    got = code_shift_errors(px / 32, batch, 2, 64)
    assert got['object_code_error_px'] == [0.0] and got['object_code_still_moved'] == [1.0]


def test_a_coded_tokenizer_two_fine_tunes_away_trains_a_world_model_and_its_shift_predictor(tmp_path):
    """The whole path on the shipped sample: an object-layer tokenizer and a world model on it; a fine-tune
    that adds object_code, and another one after it (its lineage lists both earlier tokenizers); train-ar on the
    last one from the plain world model (the token tables widened), which reports the code slots' accuracy and
    rolls out frames whose code ids decode; a shift predictor trained alone on that world model."""
    import json
    import shutil

    from sample_paths import SAMPLE_DATASET

    from rodyn_ros.config import ConfigError, load_config, to_dict
    from rodyn_ros.model import checkpoint as ckpt
    from rodyn_ros.model.checkpoint_kinds import load_world_model
    from rodyn_ros.train import ar
    from rodyn_ros.train.reconstruction import TokenizerRunConfig, train

    plain = {k: v for k, v in CODED.items() if k != 'object_code'}
    run = TokenizerRunConfig(model=TokenizerConfig(**plain, depth_mean=1.2, depth_std=0.3))
    torch.manual_seed(0)
    ckpt.save(tmp_path / 'tok', 'tokenizer', to_dict(run),
              {f'model.{k}': v for k, v in Tokenizer(run.model).state_dict().items()})
    tiny = {'train.steps': 1, 'train.batch_size': 2, 'train.val_every': 100, 'train.ckpt_every': 100,
            'train.warmup_steps': 1, 'train.device': 'cpu', 'train.lr': 1e-4}
    adds = {f'model.{k}': True for k in ('reference', 'motion', 'motion_gate', 'object_motion', 'object_code')}
    train(load_config(TokenizerRunConfig, overrides={**tiny, **adds, 'train.init': str(tmp_path / 'tok')}),
          SAMPLE_DATASET, tmp_path / 'coded', progress=False)
    train(load_config(TokenizerRunConfig, overrides={**tiny, 'train.init': str(tmp_path / 'coded' / 'tokenizer')}),
          SAMPLE_DATASET, tmp_path / 'coded2', progress=False)
    meta = ckpt.read_meta(tmp_path / 'coded2' / 'tokenizer', 'tokenizer')
    assert meta['config']['model']['object_code'] is True
    assert meta['extra']['init']['ancestors'] == [ckpt.read_meta(tmp_path / 'tok')['sha256']]

    common = {'train.future_frames': 2, 'train.batch_size': 4, 'train.steps': 2, 'train.val_every': 2,
              'train.ckpt_every': 100, 'train.device': 'cpu', 'model.width': 32, 'model.depth': 1,
              'model.heads': 2, 'model.max_future_frames': 2, 'model.parallel_decoding': True}
    ar.train(load_config(ar.ARRunConfig, overrides={**common, 'train.tokenizer': str(tmp_path / 'tok')}),
             SAMPLE_DATASET, tmp_path / 'ar', progress=False)
    ar.train(load_config(ar.ARRunConfig, overrides={**common, 'train.tokenizer': str(tmp_path / 'coded2' / 'tokenizer'),
                                                    'train.init': str(tmp_path / 'ar' / 'world_model')}),
             SAMPLE_DATASET, tmp_path / 'ar_coded', progress=False)
    log = [json.loads(x) for x in (tmp_path / 'ar_coded' / 'log.jsonl').read_text().splitlines()]
    assert 0.0 <= [r for r in log if r['event'] == 'val'][-1]['val_code_acc'] <= 1.0
    wm = load_world_model(tmp_path / 'ar_coded' / 'world_model')
    tc = wm.tokenizer.cfg
    assert wm.transformer.cfg.dynamics_tokens == tc.dynamics_tokens == tc.quantized_tokens + 2
    batch = sample_batch(k=0)
    ctx = {k: batch[k] for k in ('rgb', 'depth', 'robot_mask', 'robot_mask_valid')}
    ctx.update(ee_pose=torch.zeros(2, 2, 7), gripper=torch.zeros(2, 2))
    res = wm.rollout(ctx, torch.zeros(2, 2, 8), n_samples=1, passes=2)
    assert int(res.tokens[..., -2:].min()) >= tc.dynamics_codebook and torch.isfinite(res.rgb.float()).all()

    # the shift predictor (test_shift_predictor.py) trained alone on that world model: the transformer stays
    shift = {**common, 'train.tokenizer': str(tmp_path / 'coded2' / 'tokenizer'), 'train.steps': 3,
             'train.val_every': 3, 'train.lr': 1e-2, 'train.init': str(tmp_path / 'ar_coded' / 'world_model'),
             'model.shift_predictor': True, 'train.shift_only': True}
    with pytest.raises(ConfigError, match='shift_only'):
        ar.train(load_config(ar.ARRunConfig, overrides={**shift, 'model.shift_predictor': False}),
                 SAMPLE_DATASET, tmp_path / 'bad', progress=False)
    with pytest.raises(ConfigError, match='no object_code'):
        ar.train(load_config(ar.ARRunConfig, overrides={**shift, 'train.tokenizer': str(tmp_path / 'tok'),
                                                        'train.init': str(tmp_path / 'ar' / 'world_model')}),
                 SAMPLE_DATASET, tmp_path / 'bad2', progress=False)
    (tmp_path / 'ar_shift').mkdir()
    for f in (tmp_path / 'ar_coded').glob('tokens_*.npz'):   # the same tokenizer and windows: the cache is reused
        shutil.copy(f, tmp_path / 'ar_shift' / f.name)
    ar.train(load_config(ar.ARRunConfig, overrides=shift), SAMPLE_DATASET, tmp_path / 'ar_shift', progress=False)
    val = [json.loads(x) for x in (tmp_path / 'ar_shift' / 'log.jsonl').read_text().splitlines()
           if json.loads(x)['event'] == 'val'][-1]
    assert 0.0 <= val['val_shift_code_acc'] <= 1.0 and val['val_shift_err_px'] >= 0.0
    before = load_world_model(tmp_path / 'ar_coded' / 'world_model').transformer.state_dict()
    after = load_world_model(tmp_path / 'ar_shift' / 'world_model')
    own = after.transformer.state_dict()
    assert all(torch.equal(before[k], own[k]) for k in before), 'shift_only changed the transformer'
    assert any(k.startswith('shift_predictor.') for k in own) and 'shift_delta_std' in own
    assert all(v > 0 for v in after.transformer.cfg.shift_delta_std)
    res = after.rollout(ctx, torch.zeros(2, 2, 8), n_samples=1, passes=2)
    assert int(res.tokens[..., -2:].min()) >= tc.dynamics_codebook


def test_code_slots_are_drawn_at_the_models_code_temperature():
    """code_temperature 0: the shift tokens are the most likely ones whatever the rollout's temperature (in one
    parallel pass the first frame's logits do not depend on the seed, so every seed draws the same shift); at 1
    they are sampled like the others. rodyn export sets it in a copy."""
    wm = coded_world_model()
    tr = wm.transformer
    batch = sample_batch(k=0)
    ctx = {k: batch[k] for k in ('rgb', 'depth', 'robot_mask', 'robot_mask_valid')}
    ctx.update(ee_pose=torch.zeros(2, 2, 7), gripper=torch.zeros(2, 2))

    def first_codes(seed):
        return wm.rollout(ctx, torch.zeros(2, 1, 8), n_samples=4, passes=1, seed=seed).tokens[:, :, 0, -2:]

    assert tr.cfg.code_temperature == 0.0
    greedy = [first_codes(s) for s in range(3)]
    assert all(torch.equal(greedy[0], g) for g in greedy)
    tr.cfg.code_temperature = 1.0
    sampled = [first_codes(s) for s in range(3)]
    assert not all(torch.equal(sampled[0], g) for g in sampled)


def test_export_sets_the_code_temperature_of_a_coded_world_model(tmp_path):
    from tiny_models import write_tiny_checkpoints

    from rodyn_ros.export import export
    from rodyn_ros.model import checkpoint as ckpt

    plain, _ = write_tiny_checkpoints(tmp_path)
    with pytest.raises(ckpt.CheckpointError, match='no world model with object_code'):
        export(plain, tmp_path / 'copy', code_temperature=0.5)
    meta, tensors = ckpt.load(plain)
    tok_cfg = TokenizerConfig(**{**meta['config']['tokenizer'], **{k: v for k, v in CODED.items()
                                                                  if k not in TINY}})
    model = {**meta['config']['model'], 'dynamics_tokens': tok_cfg.dynamics_tokens,
             'dynamics_vocab': tok_cfg.dynamics_vocab, 'code_tokens': 2, 'code_vocab': tok_cfg.code_vocab}
    from dataclasses import asdict
    config = {**meta['config'], 'tokenizer': asdict(tok_cfg), 'model': model}
    ckpt.save(tmp_path / 'coded', 'world_model', config, tensors, meta['extra'])
    export(tmp_path / 'coded', tmp_path / 'warm', code_temperature=0.5)
    assert ckpt.read_meta(tmp_path / 'warm')['config']['model']['code_temperature'] == 0.5
    with pytest.raises(ckpt.CheckpointError, match='code_temperature'):
        export(tmp_path / 'coded', tmp_path / 'bad', code_temperature=-1.0)
