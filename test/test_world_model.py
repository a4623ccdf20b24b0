"""The mask-guided transformer and the world model: causality, loss placement, KV cache, action
conditioning, overfitting, train-ar / evaluate end to end on the shipped sample."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from sample_paths import SAMPLE_DATASET

from rodyn_ros.config import load_config, to_dict
from rodyn_ros.model import checkpoint as ckpt
from rodyn_ros.model.checkpoint_kinds import load_world_model
from rodyn_ros.model.tokenizer import Tokenizer, TokenizerConfig
from rodyn_ros.model.transformer import TransformerConfig, WorldTransformer
from rodyn_ros.model.world_model import WorldModel
from rodyn_ros.train.ar import ARRunConfig, train
from rodyn_ros.train.reconstruction import TokenizerRunConfig

TINY_TOK = dict(width=32, heads=2, stem_depth=1, encoder_depth=1, decoder_depth=1, code_dim=8,
                context_codebook=32, dynamics_codebook=32, refine_channels=0, restart_every=0)
NC, ND, V = 6, 3, 20


def tiny_transformer(**kw) -> WorldTransformer:
    torch.manual_seed(0)
    cfg = TransformerConfig(width=32, depth=2, heads=2, context_frames=2, context_tokens=NC, dynamics_tokens=ND,
                            context_vocab=V, dynamics_vocab=V, max_future_frames=4, **kw)
    return WorldTransformer(cfg).eval()


def random_batch(b=2, k=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randint(0, V, (b, 2, NC), generator=g), torch.randint(0, V, (b, k, ND), generator=g),
            torch.randn(b, 2 + k - 1, 8, generator=g), torch.rand(b, 2 + k - 1, 16, 16, generator=g))


def test_causality_later_tokens_never_change_earlier_logits():
    model = tiny_transformer()
    ctx, dyn, act, masks = random_batch()
    with torch.no_grad():
        base = model(ctx, dyn, act, masks)['logits']
        for frame, tok in ((0, 2), (1, 0), (2, 1)):
            changed = dyn.clone()
            changed[:, frame, tok] = (changed[:, frame, tok] + 1) % V
            act2 = act.clone()
            act2[:, 2 + frame:] += 1.0                    # and every later action
            out = model(ctx, changed, act2, masks)['logits']
            first = frame * ND + tok + 1                  # the first prediction that may see the change
            torch.testing.assert_close(out[:, :first], base[:, :first], rtol=0, atol=1e-6)
            assert not torch.allclose(out[:, first:], base[:, first:])


def test_loss_is_cross_entropy_on_dynamic_tokens_only():
    model = tiny_transformer()
    ctx, dyn, act, masks = random_batch()
    res = model(ctx, dyn, act, masks)
    assert res['logits'].shape == (2, 3 * ND, V)             # one prediction per dynamic token, none for context
    manual = F.cross_entropy(res['logits'].flatten(0, 1), dyn.flatten())
    torch.testing.assert_close(res['ce'], manual)
    valid = torch.tensor([[True, True, False], [True, True, False]])   # last future frame padded
    dyn_pad = dyn.clone()
    dyn_pad[:, 2] = model.cfg.pad_id
    padded = model(ctx, dyn_pad, act, masks, frame_valid=valid)
    short = model(ctx, dyn[:, :2], act[:, :3], masks[:, :3])
    torch.testing.assert_close(padded['ce'], short['ce'], atol=1e-5, rtol=1e-5)
    x, where = model.sequence(ctx, dyn, act, masks)
    assert x.shape[1] == 2 * (NC + 1) + 3 * ND + 2
    assert where['predict'][0] == 2 * (NC + 1) - 1           # the last context [S] predicts the first token


def test_action_and_mask_enter_the_transition_token():
    on, off = tiny_transformer(), tiny_transformer(mask_guidance=False)
    ctx, dyn, act, masks = random_batch()
    with torch.no_grad():
        a = on(ctx, dyn, act, masks)['logits']
        b = on(ctx, dyn, act + 0.5, masks)['logits']
        c = on(ctx, dyn, act, 1 - masks)['logits']
        d = off(ctx, dyn, act, masks)['logits']
        e = off(ctx, dyn, act, 1 - masks)['logits']
    assert not torch.allclose(a, b) and not torch.allclose(a, c)
    torch.testing.assert_close(d, e)                          # P_mask off: the mask is ignored


def test_tiny_transformer_overfits():
    model = tiny_transformer().train()
    ctx, dyn, act, masks = random_batch(b=4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss = model(ctx, dyn, act, masks)['ce']
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert first > 2.5 and float(loss.detach()) < 0.1, (first, float(loss.detach()))


def tiny_world_model(mask_guidance=True, reward_head=False) -> WorldModel:
    torch.manual_seed(0)
    tc = TokenizerConfig(**TINY_TOK)
    wc = TransformerConfig(width=32, depth=2, heads=2, context_frames=2, context_tokens=tc.context_tokens,
                           dynamics_tokens=tc.dynamics_tokens, context_vocab=32, dynamics_vocab=32,
                           max_future_frames=4, mask_guidance=mask_guidance, reward_head=reward_head)
    return WorldModel(Tokenizer(tc), WorldTransformer(wc)).eval()


def sample_context():
    from rodyn_ros.data.clip_dataset import ClipDataset
    from rodyn_ros.runtime import collate

    ds = ClipDataset(SAMPLE_DATASET, 2, 4, split='all', stride=9,
                     keys=['rgb', 'depth', 'robot_mask', 'robot_mask_valid', 'ee_pose', 'gripper', 'action'])
    b = collate([ds[0], ds[3]])
    ctx = {k: v[:, :2] for k, v in b.items() if k not in ('action', 'episode', 'start')}
    return ctx, b['action'][:, 1:5]


@pytest.mark.parametrize('mask_guidance', [True, False])
def test_kv_cache_rollout_equals_no_cache_rollout(mask_guidance):
    wm = tiny_world_model(mask_guidance, reward_head=True)
    ctx, plan = sample_context()
    runs = {mode: wm.rollout(ctx, plan, n_samples=2, temperature=0, cache_mode=mode)
            for mode in ('persistent', 'reprefill', 'none')}
    for mode in ('reprefill', 'none'):
        assert torch.equal(runs['persistent'].tokens, runs[mode].tokens), mode
        torch.testing.assert_close(runs['persistent'].reward, runs[mode].reward, atol=1e-4, rtol=1e-4)
    sampled = [wm.rollout(ctx, plan, n_samples=3, temperature=1.0, top_k=10, seed=7, cache_mode=m).tokens
               for m in ('persistent', 'none')]
    assert torch.equal(sampled[0], sampled[1])                 # same seed, same samples, with or without cache
    r = runs['persistent']
    assert r.rgb.shape == (2, 2, 4, 64, 64, 3) and r.depth.shape == (2, 2, 4, 64, 64) and r.reward.shape == (2, 2, 4)


@pytest.mark.parametrize('mask_guidance', [True, False])
def test_stepping_one_action_at_a_time_equals_one_rollout(mask_guidance):
    wm = tiny_world_model(mask_guidance, reward_head=True)
    ctx, plan = sample_context()
    whole = wm.rollout(ctx, plan, n_samples=2, temperature=1.0, top_k=10, seed=5)
    session = wm.start(ctx, n_samples=2, temperature=1.0, top_k=10, seed=5)
    steps = [session.step(plan[:, k]) for k in range(plan.shape[1])]          # (B, A): one action each
    assert torch.equal(torch.cat([s.tokens for s in steps], 2), whole.tokens)
    assert torch.equal(torch.cat([s.rgb for s in steps], 2), whole.rgb)
    if mask_guidance:   # (the predictor's stream_frames relies on this: the same frames either way)
        assert torch.equal(torch.cat([s.mask for s in steps], 2), whole.mask)
        torch.testing.assert_close(torch.cat([s.depth for s in steps], 2), whole.depth, equal_nan=True)
    torch.testing.assert_close(torch.cat([s.reward for s in steps], 2), whole.reward, atol=1e-5, rtol=1e-5)
    chunked = wm.start(ctx, n_samples=2, temperature=1.0, top_k=10, seed=5)
    parts = [chunked.step(plan[:, :1]), chunked.step(plan[:, 1:3]), chunked.step(plan[:, 3:])]
    assert torch.equal(torch.cat([p.tokens for p in parts], 2), whole.tokens)
    per_sample = wm.start(ctx, n_samples=2, temperature=1.0, top_k=10, seed=5)
    same = per_sample.step(plan[:, None].expand(-1, 2, -1, -1))                # (B, N, k, A), equal per sample
    assert torch.equal(same.tokens, whole.tokens)
    with pytest.raises(ValueError, match='actions have 7 values'):
        wm.start(ctx).step(plan[:, :, :7])
    with pytest.raises(ValueError, match='NaN or inf'):
        wm.start(ctx).step(torch.full_like(plan, float('nan')))


@pytest.mark.parametrize('mask_guidance', [True, False])
@pytest.mark.parametrize('slide', ['imagined', 'anchored'])
def test_session_slides_its_context_window_past_max_future_frames(mask_guidance, slide, monkeypatch):
    """max_future_frames = 4: frames 5.. come from a new window whose context is the newest two imagined
    frames ('anchored': with their static scene set back to the newest observed frame, `anchor_static`; this
    model has no object layer, so by the tolerances alone, widened here so that the anchor shows); with argmax
    sampling they equal a fresh rollout started from those two frames."""
    from rodyn_ros.model import rollout
    from rodyn_ros.model.rollout import anchor_static

    monkeypatch.setattr(rollout, 'ANCHOR_RGB', 0.5)
    monkeypatch.setattr(rollout, 'ANCHOR_DEPTH', 0.5)

    wm = tiny_world_model(mask_guidance, reward_head=True)
    ctx, plan = sample_context()
    long_plan = torch.cat([plan, plan.flip(1), plan[:, :2]], 1)               # 10 actions
    session = wm.start(ctx, n_samples=1, temperature=0, slide=slide)
    r = session.step(long_plan)
    assert r.tokens.shape == (2, 1, 10, wm.transformer.cfg.dynamics_tokens) and r.rgb.shape[2] == 10
    assert session.slides == 2 and session.frames_done == 10
    assert torch.equal(r.tokens[:, :, :4], wm.rollout(ctx, plan, temperature=0).tokens)
    mask = r.mask[:, 0, 2:4]
    new_ctx = {'rgb': r.rgb[:, 0, 2:4], 'depth': r.depth[:, 0, 2:4],
               'robot_mask': (mask > 0.5).float(), 'robot_mask_valid': torch.ones(2, 2, dtype=torch.bool),
               'ee_pose': long_plan[:, 2:4, :7], 'gripper': long_plan[:, 2:4, 7]}
    if slide == 'anchored':
        anchor = {'rgb': ctx['rgb'][:, -1], 'depth': ctx['depth'][:, -1]}
        frames = [anchor_static({'rgb': new_ctx['rgb'][:, t], 'depth': new_ctx['depth'][:, t]}, anchor, None)
                  for t in range(2)]
        for k in ('rgb', 'depth'):
            new_ctx[k] = torch.stack([f[k] for f in frames], 1)
    fresh = wm.rollout(new_ctx, long_plan[:, 4:8], temperature=0)
    assert torch.equal(r.tokens[:, :, 4:8], fresh.tokens)
    # the frames are drawn on the reference the slide made
    assert (r.rgb[:, :, 4:8].int() - fresh.rgb.int()).abs().max() <= 1
    if slide == 'anchored':   # and that is not the imagined one
        other = wm.start(ctx, n_samples=1, temperature=0, slide='imagined').step(long_plan)
        assert torch.equal(other.rgb[:, :, :4], r.rgb[:, :, :4])
        assert not torch.equal(other.rgb[:, :, 4:], r.rgb[:, :, 4:])
    torch.testing.assert_close(r.reward[:, :, 4:8], fresh.reward, atol=1e-5, rtol=1e-5)


def test_anchor_static_sets_the_unchanged_scene_back_to_the_observed_frame():
    """Outside `changed`, and wherever a pixel still looks observed, the anchor's values come back; what differs
    by more than the tolerances inside `changed` stays imagined; a pixel without observed depth keeps its
    imagined depth."""
    from rodyn_ros.model.rollout import ANCHOR_DEPTH, ANCHOR_RGB, anchor_static, dilate

    gen = torch.Generator().manual_seed(0)
    anchor = {'rgb': torch.randint(60, 190, (2, 8, 8, 3), generator=gen, dtype=torch.uint8),
              'depth': 0.5 + torch.rand(2, 8, 8, generator=gen)}
    anchor['depth'][0, 0, 0] = float('nan')
    frame = {'rgb': anchor['rgb'] + 4, 'depth': anchor['depth'] * 1.01, 'robot_mask': torch.zeros(2, 8, 8)}
    frame['depth'][0, 0, 0] = 0.7
    frame['rgb'][:, 2:4, 2:4] = 250                         # the arm, moved in: far beyond the tolerances
    frame['depth'][:, 2:4, 2:4] = 0.2
    frame['rgb'][:, 6, 6] = anchor['rgb'][:, 6, 6] + 100    # a ghost outside every changed region
    changed = torch.zeros(2, 8, 8, dtype=torch.bool)
    changed[:, 1:5, 1:5] = True
    out = anchor_static(frame, anchor, changed)
    assert out['rgb'].dtype == torch.uint8 and 'robot_mask' in out
    static = ~changed
    assert torch.equal(out['rgb'][static], anchor['rgb'][static])                 # the ghost is gone too
    known = torch.isfinite(anchor['depth'])
    torch.testing.assert_close(out['depth'][static & known], anchor['depth'][static & known])
    assert float(out['depth'][0, 0, 0]) == pytest.approx(0.7)                     # no observed depth there
    assert torch.equal(out['rgb'][:, 2:4, 2:4], frame['rgb'][:, 2:4, 2:4])        # the arm stays
    assert torch.equal(out['depth'][:, 2:4, 2:4], frame['depth'][:, 2:4, 2:4])
    drift = changed.clone()
    drift[:, 2:4, 2:4] = False                             # in changed, but within half the tolerances: snapped
    assert 4 / 255 < ANCHOR_RGB / 2 and 0.01 < ANCHOR_DEPTH / 2
    assert torch.equal(out['rgb'][drift], anchor['rgb'][drift])
    # without a changed region only the tolerances decide: the ghost stays
    assert torch.equal(anchor_static(frame, anchor, None)['rgb'][:, 6, 6], frame['rgb'][:, 6, 6])
    grown = dilate(changed[:1], 1)
    assert grown[0, 0:6, 0:6].all() and not grown[0, 6:, :].any()


def test_cache_modes_agree_on_the_bundled_default_checkpoint():
    """A trained model reacts to position and cache bugs that a random tiny one hides: tokens and the logits
    of every sampled token must agree between the persistent cache, re-prefill and no cache at all."""
    from rodyn_ros.paths import model_path

    wm = load_world_model(model_path('default/world_model'))
    ctx, plan = sample_context()
    ctx, plan = {k: v[:1] for k, v in ctx.items()}, plan[:1]                   # 4 frames, 64 sampled tokens
    runs = {}
    for mode in ('persistent', 'reprefill', 'none'):
        s = wm.start(ctx, temperature=1.0, top_k=50, seed=11, cache_mode=mode)
        s.trace = []
        runs[mode] = (s.step(plan), torch.stack(s.trace))
    ref_tokens, ref_logits = runs['none']
    for mode in ('persistent', 'reprefill'):
        tokens, logits = runs[mode]
        assert torch.equal(tokens.tokens, ref_tokens.tokens), mode
        assert float((logits - ref_logits).abs().max()) < 2e-3, mode


def test_rollout_is_deterministic_per_seed_and_checks_its_inputs():
    wm = tiny_world_model()
    ctx, plan = sample_context()
    a = wm.rollout(ctx, plan, n_samples=2, seed=3).tokens
    assert torch.equal(a, wm.rollout(ctx, plan, n_samples=2, seed=3).tokens)
    assert not torch.equal(a, wm.rollout(ctx, plan, n_samples=2, seed=4).tokens)
    with pytest.raises(ValueError, match='horizon 5 outside 1..4'):
        wm.rollout(ctx, torch.cat([plan, plan[:, :1]], 1))
    with pytest.raises(ValueError, match='2 context frames, got 1'):
        wm.rollout({k: v[:, :1] for k, v in ctx.items()}, plan)


def test_actions_condition_the_rollout():
    """Train for a few steps on a tiny set whose future tokens depend on the action only: rollouts of the same
    context under different plans must then differ, and follow the plan."""
    wm = tiny_world_model()
    tr = wm.transformer.train()
    ctx, _ = sample_context()
    with torch.no_grad():
        enc, _ = wm.tokenizer.encode_context(wm.tokenizer.prepare(ctx))
    g = torch.Generator().manual_seed(0)
    opt = torch.optim.AdamW(tr.parameters(), lr=3e-3)
    nd = tr.cfg.dynamics_tokens
    for _ in range(120):
        act = torch.rand(8, 5, 8, generator=g) * 2 - 1
        bucket = ((act[:, 1:, 0] + 1) * 2).long().clamp(0, 3)           # 4 bins of the planned x
        dyn = bucket[:, :, None].expand(8, 4, nd)
        loss = tr(enc.ids[:1].expand(8, -1, -1), dyn, act, torch.rand(8, 5, 16, 16, generator=g))['ce']
        opt.zero_grad()
        loss.backward()
        opt.step()
    tr.eval()
    plans = {x: torch.full((2, 4, 8), x) for x in (-0.9, 0.9)}
    toks = {x: wm.rollout(ctx, p, temperature=0).tokens for x, p in plans.items()}
    assert not torch.equal(toks[-0.9], toks[0.9])
    assert (toks[-0.9] == 0).float().mean() > 0.9 and (toks[0.9] == 3).float().mean() > 0.9


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
    """A tiny tokenizer checkpoint (random init) and a tiny world model trained on its tokens for a few steps."""
    root = tmp_path_factory.mktemp('ar')
    tcfg = TokenizerRunConfig(model=TokenizerConfig(**TINY_TOK))
    tcfg.model.depth_mean, tcfg.model.depth_std = 1.2, 0.3
    tok = Tokenizer(tcfg.model)
    tensors = {f'model.{k}': v for k, v in tok.state_dict().items()}
    ckpt.save(root / 'tok' / 'tokenizer', 'tokenizer', to_dict(tcfg), tensors)
    cfg = load_config(ARRunConfig, overrides={
        'model.width': 32, 'model.depth': 2, 'model.heads': 2, 'model.max_future_frames': 4,
        'train.tokenizer': str(root / 'tok' / 'tokenizer'), 'train.future_frames': 4, 'train.steps': 60,
        'train.batch_size': 8, 'train.lr': 3e-3, 'train.warmup_steps': 5, 'train.val_every': 30,
        'train.ckpt_every': 30, 'train.device': 'cpu', 'train.val_batches': 2})
    summary = train(cfg, SAMPLE_DATASET, root / 'ar', progress=False)
    return root, summary


def test_train_ar_writes_a_self_contained_checkpoint_that_learned(trained):
    root, summary = trained
    assert summary['step'] == 60
    log = [json.loads(x) for x in (root / 'ar' / 'log.jsonl').read_text().splitlines()]
    ce = [r['ce'] for r in log if r['event'] == 'train']
    assert ce[-1] < ce[0] * 0.7, ce                            # the teacher-forced loss falls
    assert (root / 'ar' / 'tokens_train.npz').is_file()
    wm = load_world_model(root / 'ar' / 'world_model')
    assert wm.transformer.cfg.reward_head and wm.transformer.cfg.action_std != [1.0] * 8   # stats from the data
    ctx, plan = sample_context()
    r = wm.rollout(ctx, plan, n_samples=2, temperature=1.0, seed=1)
    assert r.rgb.shape == (2, 2, 4, 64, 64, 3) and r.reward.shape == (2, 2, 4)
    meta = ckpt.read_meta(root / 'ar' / 'last', 'world_model')
    assert meta['extra']['step'] == 60


def test_train_ar_fine_tunes_a_world_model_on_its_own_tokenizer_half(trained, tmp_path):
    """--tokenizer may name a world model (a shipped one comes without its tokenizer file): the fine-tune
    encodes with that model's tokenizer half, answers to the sha256 of the tokenizer it was trained on (so
    --init of the same model is accepted), and writes a checkpoint whose tokenizer is that half."""
    root, _ = trained
    wm_prefix = root / 'ar' / 'world_model'
    cfg = load_config(ARRunConfig, overrides={
        'train.tokenizer': str(wm_prefix), 'train.init': str(wm_prefix), 'train.future_frames': 4,
        'train.steps': 2, 'train.batch_size': 4, 'train.val_every': 10, 'train.ckpt_every': 10,
        'train.device': 'cpu'})
    summary = train(cfg, SAMPLE_DATASET, tmp_path / 'ft', progress=False)
    assert summary['step'] == 2
    before, after = load_world_model(wm_prefix), load_world_model(tmp_path / 'ft' / 'world_model')
    assert all(torch.equal(a, b) for a, b in zip(before.tokenizer.state_dict().values(),
                                                 after.tokenizer.state_dict().values()))
    assert (ckpt.read_meta(tmp_path / 'ft' / 'world_model', 'world_model')['config']['tokenizer_sha256']
            == ckpt.read_meta(wm_prefix, 'world_model')['config']['tokenizer_sha256'])
    with pytest.raises(ckpt.CheckpointError, match='mask_net'):
        from tiny_models import write_tiny_checkpoints
        _, mask = write_tiny_checkpoints(tmp_path / 'tiny')
        train(load_config(ARRunConfig, overrides={'train.tokenizer': str(mask), 'train.device': 'cpu'}),
              SAMPLE_DATASET, tmp_path / 'bad', progress=False)


def test_window_stride_caches_every_other_window(trained, tmp_path):
    """train.window_stride 2: the token cache holds the windows starting at every other frame of each episode
    (about half of the stride-1 cache the fixture built), keyed so that a stride-1 cache is never reused."""
    from rodyn_ros.data.clip_dataset import ClipDataset

    root, _ = trained
    cfg = load_config(ARRunConfig, overrides={
        'model.width': 32, 'model.depth': 2, 'model.heads': 2, 'model.max_future_frames': 4,
        'train.tokenizer': str(root / 'tok' / 'tokenizer'), 'train.future_frames': 4, 'train.steps': 1,
        'train.batch_size': 4, 'train.val_every': 10, 'train.ckpt_every': 10, 'train.device': 'cpu',
        'train.window_stride': 2})
    train(cfg, SAMPLE_DATASET, tmp_path, progress=False)
    with np.load(root / 'ar' / 'tokens_train.npz') as every, np.load(tmp_path / 'tokens_train.npz') as half:
        n1, n2 = len(every['ctx']), len(half['ctx'])
        assert str(every['key']) != str(half['key'])
    assert n1 == len(ClipDataset(SAMPLE_DATASET, 2, 4, 'train'))
    assert n2 == len(ClipDataset(SAMPLE_DATASET, 2, 4, 'train', stride=2)) and n1 // 2 <= n2 < n1


def test_evaluate_reports_models_and_baselines(trained, tmp_path):
    from rodyn_ros.cli import main

    root, _ = trained
    code = main(['evaluate', '--checkpoint', str(root / 'ar' / 'world_model'), '--ablation',
                 f'again={root / "ar" / "world_model"}', '--data', str(SAMPLE_DATASET), '--horizon', '4',
                 '--samples', '2', '--max-windows', '2', '--out', str(tmp_path), '--no-progress'])
    assert code == 0
    res = json.loads((tmp_path / 'results.json').read_text())
    assert set(res['results']) == {'RoDyn', 'again', 'copy-last-frame', 'tokenizer reconstruction'}
    r = res['results']['RoDyn']
    assert r['best']['psnr'] >= r['mean']['psnr'] and r['best']['depth_absrel'] <= r['mean']['depth_absrel']
    assert np.isfinite(r['mean']['psnr_robot']) and np.isfinite(r['mean']['psnr_object']) and 'mask_iou' in r['mean']
    # copy-last-frame recomputed independently (plain numpy on the store's arrays, the two windows evaluate
    # picks: the first and the last of the val split at stride T0 + K)
    from rodyn_ros.data.clip_dataset import ClipDataset

    ds = ClipDataset(SAMPLE_DATASET, 2, 4, split='val', stride=6)
    psnr, psnr_obj, moved_obj = [], [], []
    for i in (0, len(ds) - 1):
        w = ds[i]
        real, last = w['rgb'][2:].astype(np.float64) / 255, w['rgb'][1].astype(np.float64) / 255
        err = ((real - last) ** 2).mean(-1)                                    # (K, H, W)
        psnr.append(np.mean([10 * np.log10(1 / max(e.mean(), 1e-10)) for e in err]))
        obj = w['object_mask'][2:] > 0
        psnr_obj.append(np.nanmean([min(100.0, 10 * np.log10(1 / max(e[o].mean(), 1e-10))) if o.any() else np.nan
                                    for e, o in zip(err, obj)]))
        moved = [o.any() and (np.abs(r - last).max(-1)[o] > 0.5 / 255).any() for r, o in zip(real, obj)]
        vals = [min(100.0, 10 * np.log10(1 / max(e[o].mean(), 1e-10))) for e, o, m in zip(err, obj, moved) if m]
        if vals:
            moved_obj.append(np.mean(vals))
    base = res['results']['copy-last-frame']['mean']
    assert moved_obj    # the sample's two windows: one with the object still, one with it moving
    assert abs(base['psnr_object_moved'] - np.mean(moved_obj)) < 1e-3 and base['psnr_object_moved'] < 100
    assert base['psnr_object_still'] == 100.0          # still objects: copy-last-frame is exact (capped)
    assert abs(base['psnr'] - np.mean(psnr)) < 1e-3 and abs(base['psnr_object'] - np.mean(psnr_obj)) < 1e-3
    f = res['action_following']['RoDyn']
    assert set(f) >= {'recorded', 'hold', 'mirrored', 'recorded_minus_hold'} and f['windows'] == 2
    u = res['depth_uncertainty']['RoDyn']
    assert u['windows'] == 2 and 0 < u['pixels'] <= 4000 and -1 <= u['spearman_pooled'] <= 1
    assert abs(f['recorded_minus_hold'] - (f['recorded'] - f['hold'])) < 1e-9
    assert set(res['tasks']) == {ds.store.episodes[int(ds[i]['episode'])]['task'] for i in (0, len(ds) - 1)}
    table = (tmp_path / 'table.md').read_text()
    assert 'RoDyn (best of 2)' in table and 'copy-last-frame' in table and 'FVD: not computed' in table
    assert 'PSNR in object mask' in table and 'Action following' in table
    assert (tmp_path / 'grid.png').is_file() and (tmp_path / 'rollout.gif').is_file()


def test_evaluate_past_max_future_frames_slides_and_draws_the_horizon_curve(trained, tmp_path):
    """--horizon 10 on a model of max_future_frames 4: the rollouts step a sliding session, the curve has the
    buckets 1-8 and 9-10 with copy-last-frame beside the model (recomputed here in numpy, with the stricter
    pooled changed-object-pixel PSNR), no tokenizer row (past the offsets the dynamics pair encodes), and
    horizon.png is written."""
    from rodyn_ros.cli import main
    from rodyn_ros.data.clip_dataset import ClipDataset

    root, _ = trained
    code = main(['evaluate', '--checkpoint', str(root / 'ar' / 'world_model'), '--data', str(SAMPLE_DATASET),
                 '--horizon', '10', '--samples', '1', '--max-windows', '1', '--out', str(tmp_path), '--no-progress',
                 '--no-action-following', '--no-rewards'])
    assert code == 0
    res = json.loads((tmp_path / 'results.json').read_text())
    assert set(res['results']) == {'RoDyn', 'copy-last-frame'} and res['slide'] == 'anchored'
    hc = res['horizon_curve']
    assert hc['buckets'] == [[1, 8], [9, 10]] and set(hc['rows']) == {'RoDyn', 'copy-last-frame'}
    assert set(hc['rows']['RoDyn']) == {'8', '10'} and np.isfinite(hc['rows']['RoDyn']['10']['psnr'])
    w = ClipDataset(SAMPLE_DATASET, 2, 10, split='val', stride=12)[0]
    real, last = w['rgb'][2:].astype(np.float64) / 255, w['rgb'][1].astype(np.float64) / 255
    err = ((real - last) ** 2).mean(-1)
    for (lo, hi), key in (((1, 8), '8'), ((9, 10), '10')):
        want = np.mean([10 * np.log10(1 / max(e.mean(), 1e-10)) for e in err[lo - 1:hi]])
        assert abs(hc['rows']['copy-last-frame'][key]['psnr'] - want) < 1e-3
    obj = w['object_mask'][2:] > 0
    changed = (np.abs(real - last).max(-1) > 8 / 255) & obj
    changed &= (changed.reshape(10, -1).sum(1) >= 3)[:, None, None]
    assert changed.any()                                # the window's last frame: the object starts to move
    want = 10 * np.log10(1 / err[changed].mean())
    assert abs(res['results']['copy-last-frame']['mean']['psnr_object_changed'] - want) < 1e-3
    assert 'Quality by horizon' in (tmp_path / 'table.md').read_text()
    assert (tmp_path / 'horizon.png').is_file()


def test_evaluate_gives_each_distinct_tokenizer_its_own_ceiling_row(trained, tmp_path):
    """Two world models on different tokenizers: each gets its tokenizer's reconstruction row (a design
    comparison needs both ceilings); a second copy of the same model does not."""
    from tiny_models import write_tiny_checkpoints

    from rodyn_ros.eval.rollouts import evaluate, markdown

    root, _ = trained
    first = root / 'ar' / 'world_model'
    other = write_tiny_checkpoints(tmp_path, max_future=4)[0]
    report = evaluate({'RoDyn': load_world_model(first), 'same': load_world_model(first),
                       'other': load_world_model(other)}, SAMPLE_DATASET, horizon=4, samples=1, max_windows=1,
                      progress=False, action_following=False)
    assert set(report['results']) == {'RoDyn', 'same', 'other', 'copy-last-frame', 'tokenizer reconstruction',
                                      'tokenizer reconstruction (other)'}
    a, b = (report['results'][k]['mean']['psnr'] for k in ('tokenizer reconstruction',
                                                           'tokenizer reconstruction (other)'))
    assert a != b
    assert '| tokenizer reconstruction (other) |' in markdown(report)


def test_evaluate_computes_fvd_with_i3d_weights_given_by_path(trained, tmp_path):
    from safetensors.torch import save_file

    from rodyn_ros.eval.fvd import I3D, load_i3d
    from rodyn_ros.eval.rollouts import evaluate, markdown

    torch.manual_seed(0)
    path = tmp_path / 'i3d.safetensors'
    save_file({k: v.contiguous() for k, v in I3D().state_dict().items()}, str(path))
    root, _ = trained
    report = evaluate({'RoDyn': load_world_model(root / 'ar' / 'world_model')}, SAMPLE_DATASET, horizon=4,
                      samples=1, max_windows=3, progress=False, action_following=False, i3d=load_i3d(path),
                      i3d_size=32)
    fvd = report['fvd']
    assert set(fvd) == {'RoDyn', 'copy-last-frame', 'tokenizer reconstruction'}
    assert all(np.isfinite(v) and v >= -1e-6 for v in fvd.values())
    assert '| RoDyn | ' in markdown(report) and 'FVD (I3D features' in markdown(report)


def test_bundled_default_checkpoint_loads_and_rolls_out():
    """The shipped models/default (float16 export) loads into float32 modules and imagines plausible frames."""
    from rodyn_ros.model.checkpoint_kinds import load_mask_net
    from rodyn_ros.paths import model_path

    wm = load_world_model(model_path('default/world_model'))
    assert wm.data_info['rate_hz'] == 20.0 and wm.data_info['resolution'] == [64, 64]
    assert wm.data_info['action_names'] == ['x', 'y', 'z', 'qx', 'qy', 'qz', 'qw', 'gripper']
    assert next(wm.parameters()).dtype == torch.float32
    ctx, plan = sample_context()
    r = wm.rollout(ctx, torch.cat([plan, plan], 1), temperature=0)
    assert r.rgb.shape == (2, 1, 8, 64, 64, 3) and torch.isfinite(r.depth).any()
    real = ctx['rgb'][:, -1].float()
    assert (r.rgb[:, 0, 0].float() - real).abs().mean() < 40      # the first imagined frame resembles the scene
    one = {k: v[:1] for k, v in ctx.items()}                         # scores only (the motion gate's mask-only
    s = wm.score(one, torch.cat([plan, plan], 1)[:1].repeat(3, 1, 1), temperature=0)   # decode path)
    assert s.reward.shape == (1, 3, 8) and s.rgb is None and s.mask.shape == (1, 3, 8, 64, 64)
    net = load_mask_net(model_path('default/mask_net'))
    assert net.predict(ctx['rgb'][0], ctx['depth'][0]).shape == (2, 64, 64)


def test_export_half_round_trip(tmp_path):
    from tiny_models import write_tiny_checkpoints

    from rodyn_ros.export import export

    wm_path, _ = write_tiny_checkpoints(tmp_path)
    export(wm_path, tmp_path / 'half', half=True)
    meta = ckpt.read_meta(tmp_path / 'half', 'world_model')
    assert meta['extra']['dtype'] == 'float16'
    a, b = load_world_model(wm_path), load_world_model(tmp_path / 'half')
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert y.dtype == x.dtype and torch.allclose(x.float(), y.float(), atol=1e-2, rtol=1e-2), k
    umask = os.umask(0o022)
    try:                                    # an existing checkpoint is replaced only with force, never by itself
        with pytest.raises(ckpt.CheckpointError, match='already exist'):
            export(wm_path, tmp_path / 'half')
        with pytest.raises(ckpt.CheckpointError, match='being exported'):
            export(tmp_path / 'half', tmp_path / 'half', force=True)
        path = export(wm_path, tmp_path / 'half', force=True)
    finally:
        os.umask(umask)
    assert ckpt.read_meta(tmp_path / 'half', 'world_model')['extra']['dtype'] == 'as trained'
    assert (path.stat().st_mode & 0o777) == 0o644          # not safetensors' 0600


def test_samples_of_a_context_share_one_prefill():
    """n samples of a context: its prefix is prefilled once and the cache rows copied; the cache then holds
    what prefilling every sample's copy would, and the rollout is the one-context rollout repeated."""
    from rodyn_ros.model.rollout import RolloutSession

    wm = tiny_world_model(True, reward_head=True)
    ctx, plan = sample_context()
    session = RolloutSession(wm, ctx, n_samples=3, temperature=0)
    tr = wm.transformer
    full = tr.new_cache(6)
    with torch.no_grad():
        tr.step(session.seq[0], full)     # the repeated prefix, fed whole
    assert session.cache.length == full.length == session.seq[0].shape[1]
    for a, b in zip(session.cache.k + session.cache.v, full.k + full.v):
        torch.testing.assert_close(a[:, :, :full.length], b[:, :, :full.length], atol=1e-5, rtol=1e-5)
    greedy = session.step(plan)
    for s in range(3):                     # temperature 0: every sample equals the 1-sample rollout
        one = wm.rollout(ctx, plan, n_samples=1, temperature=0)
        assert torch.equal(greedy.tokens[:, s], one.tokens[:, 0])


def test_few_out_conv_matches_conv2d_and_trains_as_conv2d():
    """FewOutConv2d (the decoder's pixel heads): without autograd on CPU its GEMM + shifted adds equal
    nn.Conv2d up to rounding; with autograd it is nn.Conv2d (same output, gradients), and other shapes fall back."""
    from torch import nn

    from rodyn_ros.model.layers import FewOutConv2d

    torch.manual_seed(0)
    for b, cin, cout, h, w in ((1, 32, 1, 64, 64), (4, 32, 3, 64, 48), (2, 16, 2, 9, 7), (3, 5, 4, 1, 1)):
        fast = FewOutConv2d(cin, cout, 3, padding=1)
        ref = nn.Conv2d(cin, cout, 3, padding=1)
        ref.load_state_dict(fast.state_dict())
        x = torch.randn(b, cin, h, w)
        with torch.no_grad():
            torch.testing.assert_close(fast(x), ref(x), atol=1e-5, rtol=1e-5)
    xg = torch.randn(2, 8, 16, 16, requires_grad=True)
    fast = FewOutConv2d(8, 1, 3, padding=1)
    ref = nn.Conv2d(8, 1, 3, padding=1)
    ref.load_state_dict(fast.state_dict())
    assert torch.equal(fast(xg), ref(xg))                 # the autograd path is nn.Conv2d's
    fast(xg).sum().backward()
    assert xg.grad is not None and fast.weight.grad is not None
    wide = FewOutConv2d(8, 8, 3, padding=1)               # more outputs than the fast path takes: nn.Conv2d
    with torch.no_grad():
        assert torch.equal(wide(xg), nn.Conv2d.forward(wide, xg))
    no_bias = FewOutConv2d(8, 2, 3, padding=1, bias=False)
    with torch.no_grad():
        torch.testing.assert_close(no_bias(xg), nn.Conv2d.forward(no_bias, xg), atol=1e-5, rtol=1e-5)


def test_known_future_masks_replace_the_predicted_ones_in_mask_guidance():
    """future_masks feed mask guidance: the model's own predicted masks given back reproduce its tokens bit for
    bit (the same inputs to P_mask), other masks change them; shapes, NaN and a model without guidance are
    refused."""
    wm = tiny_world_model(mask_guidance=True, reward_head=True)
    ctx, plan = sample_context()
    own = wm.rollout(ctx, plan, n_samples=2, temperature=1.0, top_k=10, seed=3)
    again = wm.rollout(ctx, plan, n_samples=2, temperature=1.0, top_k=10, seed=3, future_masks=own.mask)
    assert torch.equal(again.tokens, own.tokens)
    full = torch.ones(2, plan.shape[1], 64, 64)
    changed = wm.rollout(ctx, plan, n_samples=2, temperature=1.0, top_k=10, seed=3, future_masks=full)
    assert torch.equal(changed.tokens[:, :, 0], own.tokens[:, :, 0])      # frame 1 follows the observed mask
    assert not torch.equal(changed.tokens, own.tokens)
    session = wm.start(ctx, n_samples=2, temperature=1.0, top_k=10, seed=3)   # step by step, (B, k, h, w) each
    steps = [session.step(plan[:, k], own.mask[:, :, k:k + 1]) for k in range(plan.shape[1])]
    assert torch.equal(torch.cat([s.tokens for s in steps], 2), own.tokens)
    with pytest.raises(ValueError, match=r'future_masks must be \(B=2, k=4, h, w\)'):
        wm.rollout(ctx, plan, future_masks=full[:, :2])
    with pytest.raises(ValueError, match='NaN or inf'):
        wm.rollout(ctx, plan, future_masks=torch.full_like(full, float('nan')))
    with pytest.raises(ValueError, match='the model predicts 64x64'):
        wm.rollout(ctx, plan, future_masks=torch.ones(2, 4, 32, 32))
    with pytest.raises(ValueError, match='no mask guidance'):
        tiny_world_model(mask_guidance=False).rollout(ctx, plan, future_masks=full)


def test_evaluate_rendered_future_masks_row(trained, tmp_path):
    """--future-masks both: a second row per model guided by the recorded (sim: exact) future masks, with its
    action following (recorded and hold; mirrored has no known mask) beside the predicted-mask row."""
    from rodyn_ros.cli import main

    root, _ = trained
    code = main(['evaluate', '--checkpoint', str(root / 'ar' / 'world_model'), '--data', str(SAMPLE_DATASET),
                 '--horizon', '4', '--samples', '2', '--max-windows', '2', '--out', str(tmp_path), '--no-progress',
                 '--future-masks', 'both', '--no-rewards'])
    assert code == 0
    res = json.loads((tmp_path / 'results.json').read_text())
    assert {'RoDyn', 'RoDyn, rendered masks'} <= set(res['results']) and res['future_masks'] == 'both'
    f = res['action_following']
    assert set(f['RoDyn, rendered masks']) == {'recorded', 'hold', 'recorded_minus_hold', 'windows'}
    assert 'mirrored' in f['RoDyn']
    for row in ('RoDyn', 'RoDyn, rendered masks'):
        assert np.isfinite(res['results'][row]['mean']['psnr']) and 0 <= f[row]['recorded'] <= 1
    assert '| RoDyn, rendered masks |' in (tmp_path / 'table.md').read_text()


def test_depth_uncertainty_pairs_the_spread_with_the_error():
    """Samples spread around the truth by a per-pixel amount: the spread ranks the error exactly (rho 1);
    pixels invalid in any sample or the real frame are left out; the sample keeps at most per_window pixels."""
    from rodyn_ros.eval.ranking import spearman
    from rodyn_ros.eval.rollouts import depth_uncertainty

    real = torch.full((2, 8, 8), 1.0)
    scale = torch.linspace(0.01, 0.2, 128).view(2, 8, 8)
    depth = torch.stack([real + scale, real + 3 * scale, real + 2 * scale])     # mean error 2s, spread ~0.8s
    depth[0, 0, 0, 0] = float('nan')
    real[1, 7, 7] = float('nan')
    spread, error = depth_uncertainty(depth, real, np.random.default_rng(0))
    assert spread.size == 126
    assert spearman(spread, error) > 0.999
    assert depth_uncertainty(depth, real, np.random.default_rng(0), per_window=10)[0].size == 10
