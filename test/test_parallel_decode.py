"""Parallel (few-pass) decoding of a frame's dynamic tokens (issue 13): the masked query stream in training,
the same attention at serving time through the KV cache, and the P-pass rollout."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from test_world_model import ND, random_batch, sample_context, tiny_transformer, tiny_world_model

from rodyn_ros.model.transformer import query_layout


def parallel_pair():
    """The same weights with and without the query stream (the parallel model has one extra parameter)."""
    par = tiny_transformer(parallel_decoding=True)
    plain = tiny_transformer()
    state = {k: v for k, v in par.state_dict().items() if k != 'mask_embed'}
    plain.load_state_dict(state)
    return par, plain


def test_query_stream_leaves_the_next_token_loss_unchanged():
    par, plain = parallel_pair()
    ctx, dyn, act, masks = random_batch()
    with torch.no_grad():
        a = par(ctx, dyn, act, masks, generator=torch.Generator().manual_seed(0))
        b = plain(ctx, dyn, act, masks)
    torch.testing.assert_close(a['logits'], b['logits'], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a['ce'], b['ce'], atol=1e-5, rtol=1e-5)
    masked = a['masked']                                       # (B, K, Nd), at least one [M] per frame
    assert masked.shape == dyn.shape and masked.any(-1).all()
    manual = F.cross_entropy(a['logits_parallel'].flatten(0, 1)[masked.flatten()], dyn.flatten()[masked.flatten()])
    torch.testing.assert_close(a['ce_parallel'], manual)


def test_query_layout_sees_the_past_and_its_own_frame_only():
    starts = torch.tensor([5, 9])
    pos, mask = query_layout(12, starts, 3, 'cpu')
    assert pos.tolist() == list(range(12)) + [5, 6, 7, 9, 10, 11]
    assert torch.equal(mask[:12, :12], torch.ones(12, 12, dtype=torch.bool).tril())
    assert not mask[:12, 12:].any()                            # the clean stream never sees a query block
    assert mask[12, :5].all() and not mask[12, 5:12].any()     # frame 0's block: positions before its tokens
    assert mask[15, :9].all() and not mask[15, 9:12].any()
    assert mask[12:15, 12:15].all() and not mask[12:15, 15:].any() and not mask[15:, 12:15].any()


def test_cached_query_pass_equals_the_training_attention():
    """A query block fed through the KV cache (prefix committed, block not written) gives the hidden states
    the training forward gives the same block: serving attends exactly as training did."""
    model = tiny_transformer(parallel_decoding=True)
    ctx, dyn, act, masks = random_batch(b=2, k=3)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        x, where = model.sequence(ctx, dyn, act, masks)
        q, masked = model.query_stream(dyn, g)
        starts = where['predict'][::ND] + 1
        pos, amask = query_layout(x.shape[1], starts, ND, 'cpu')
        full = model.hidden(torch.cat([x, q], 1), positions=pos, attn_mask=amask)
        for f in range(3):
            s = int(starts[f])
            cache = model.new_cache(2)
            model.hidden(x[:, :s - 1], cache)                   # everything before [S] of frame f, committed
            block = q[:, f * ND:(f + 1) * ND]
            h = model.hidden(torch.cat([x[:, s - 1:s], block], 1), cache, commit=1)   # pass 1: [S] + block
            assert cache.length == s
            torch.testing.assert_close(h[:, 1:], full[:, x.shape[1] + f * ND:x.shape[1] + (f + 1) * ND],
                                       atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(h[:, 0], full[:, s - 1], atol=1e-5, rtol=1e-5)
            again = model.hidden(block, cache, commit=0)       # a later pass: nothing committed
            assert cache.length == s
            torch.testing.assert_close(again, h[:, 1:], atol=1e-5, rtol=1e-5)


def test_query_stream_trains():
    model = tiny_transformer(parallel_decoding=True).train()
    ctx, dyn, act, masks = random_batch(b=4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(150):
        res = model(ctx, dyn, act, masks, generator=g)
        loss = res['ce'] + res['ce_parallel']
        losses.append(float(res['ce_parallel'].detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert losses[0] > 2.5 and sum(losses[-10:]) / 10 < 0.5, (losses[0], losses[-10:])


def parallel_world_model():
    wm = tiny_world_model(reward_head=True)
    par = tiny_world_model(reward_head=True)
    cfg = par.transformer.cfg
    from dataclasses import replace

    from rodyn_ros.model.transformer import WorldTransformer
    torch.manual_seed(1)
    par.transformer = WorldTransformer(replace(cfg, parallel_decoding=True)).eval()
    return wm, par


def test_parallel_rollout_shapes_determinism_and_passes():
    _, wm = parallel_world_model()
    ctx, plan = sample_context()
    nd = wm.transformer.cfg.dynamics_tokens
    runs = {p: wm.rollout(ctx, plan, n_samples=2, temperature=1.0, top_k=10, seed=3, passes=p)
            for p in (1, 2, nd)}
    for r in runs.values():
        assert r.tokens.shape == (2, 2, 4, nd) and r.rgb.shape == (2, 2, 4, 64, 64, 3) and r.reward.shape == (2, 2, 4)
        assert int(r.tokens.min()) >= 0 and int(r.tokens.max()) < wm.transformer.cfg.dynamics_vocab
    again = wm.rollout(ctx, plan, n_samples=2, temperature=1.0, top_k=10, seed=3, passes=2)
    assert torch.equal(again.tokens, runs[2].tokens)            # a seed gives the same tokens
    other = wm.rollout(ctx, plan, n_samples=2, temperature=1.0, top_k=10, seed=4, passes=2)
    assert not torch.equal(other.tokens, runs[2].tokens)
    # Stepping one action at a time gives what one call gives (the session carries the pending tokens).
    session = wm.start(ctx, n_samples=2, temperature=1.0, top_k=10, seed=3, passes=2)
    steps = torch.cat([session.step(plan[:, k]).tokens for k in range(plan.shape[1])], 2)
    assert torch.equal(steps, runs[2].tokens)


def test_greedy_parallel_with_one_pass_per_token_matches_the_cached_argmax():
    """passes = Nd at temperature 0 reveals one token per pass, the most confident: each revealed token is
    the argmax of the pass that revealed it, given what was revealed before."""
    _, wm = parallel_world_model()
    ctx, plan = sample_context()
    tr = wm.transformer
    r = wm.rollout(ctx, plan[:, :1], temperature=0, passes=tr.cfg.dynamics_tokens)
    # Recompute frame 1 pass by pass outside the session.
    session = wm.start(ctx, temperature=0)
    s = tr.transition(plan[:, 0].float(), session.next_mask)
    nd = tr.cfg.dynamics_tokens
    ids = torch.zeros(2, nd, dtype=torch.long)
    known = torch.zeros(2, nd, dtype=torch.bool)
    with torch.no_grad():
        h = tr.hidden(torch.cat([s, tr.embed_query(ids, ~known)], 1), session.cache, commit=1)[:, 1:]
        for p in range(nd):
            if p:
                h = tr.hidden(tr.embed_query(ids, ~known), session.cache, commit=0)
            probs = torch.softmax(tr.logits(h), -1)
            conf, arg = probs.max(-1)
            conf = conf.masked_fill(known, -1)
            pick = conf.argmax(-1)
            rows = torch.arange(2)
            ids[rows, pick] = arg[rows, pick]
            known[rows, pick] = True
    assert torch.equal(r.tokens[:, 0, 0], ids)


def test_passes_are_checked():
    plain, par = parallel_world_model()
    ctx, plan = sample_context()
    with pytest.raises(ValueError, match='parallel_decoding'):
        plain.rollout(ctx, plan, passes=2)
    with pytest.raises(ValueError, match='passes must be in'):
        par.rollout(ctx, plan, passes=0)
    with pytest.raises(ValueError, match='passes must be in'):
        par.rollout(ctx, plan, passes=par.transformer.cfg.dynamics_tokens + 1)
    with pytest.raises(ValueError, match='persistent'):
        par.rollout(ctx, plan, passes=2, cache_mode='none')
    # A parallel-trained model still decodes token by token (the paper's way) when passes is None.
    assert par.rollout(ctx, plan, temperature=0).tokens.shape[-1] == par.transformer.cfg.dynamics_tokens


def test_parallel_rollout_slides_past_max_future_frames():
    _, wm = parallel_world_model()
    ctx, plan = sample_context()
    session = wm.start(ctx, n_samples=1, seed=0, passes=2)
    r = session.step(torch.cat([plan, plan], 1))               # 8 frames, max_future_frames 4: one slide
    assert r.tokens.shape[2] == 8 and session.slides == 1


def test_fine_tune_from_a_checkpoint_adds_the_query_stream_and_evaluates_both_ways(tmp_path):
    """train-ar --init: the new run starts from the checkpoint's weights (its next-token loss where that run
    ended, not at chance), trains the query stream (ce_parallel falls), and evaluate --passes adds its row."""
    import json

    from sample_paths import SAMPLE_DATASET
    from test_world_model import TINY_TOK

    from rodyn_ros.cli import main
    from rodyn_ros.config import load_config, to_dict
    from rodyn_ros.model import checkpoint as ckpt
    from rodyn_ros.model.checkpoint_kinds import load_world_model
    from rodyn_ros.model.tokenizer import Tokenizer, TokenizerConfig
    from rodyn_ros.train.ar import ARRunConfig, train
    from rodyn_ros.train.reconstruction import TokenizerRunConfig

    tcfg = TokenizerRunConfig(model=TokenizerConfig(**TINY_TOK))
    tcfg.model.depth_mean, tcfg.model.depth_std = 1.2, 0.3
    torch.manual_seed(0)
    ckpt.save(tmp_path / 'tok', 'tokenizer', to_dict(tcfg),
              {f'model.{k}': v for k, v in Tokenizer(tcfg.model).state_dict().items()})
    common = {'train.tokenizer': str(tmp_path / 'tok'), 'train.future_frames': 4, 'train.batch_size': 8,
              'train.lr': 3e-3, 'train.warmup_steps': 5, 'train.val_every': 20, 'train.ckpt_every': 20,
              'train.device': 'cpu', 'train.val_batches': 2}
    base = load_config(ARRunConfig, overrides={**common, 'model.width': 32, 'model.depth': 2, 'model.heads': 2,
                                               'model.max_future_frames': 4, 'train.steps': 60})
    train(base, SAMPLE_DATASET, tmp_path / 'ar', progress=False)
    first_ce = json.loads((tmp_path / 'ar' / 'log.jsonl').read_text().splitlines()[1])['ce']
    # The fine-tune's own model keys (width 64 here) are ignored: the architecture is the checkpoint's. Its
    # dropout, a training knob, is the fine-tune's.
    fine = load_config(ARRunConfig, overrides={**common, 'model.width': 64, 'model.parallel_decoding': True,
                                               'model.dropout': 0.1,
                                               'train.init': str(tmp_path / 'ar' / 'world_model'),
                                               'train.steps': 40})
    train(fine, SAMPLE_DATASET, tmp_path / 'par', progress=False)
    log = [json.loads(x) for x in (tmp_path / 'par' / 'log.jsonl').read_text().splitlines()]
    rows = [r for r in log if r['event'] == 'train']
    assert rows[0]['ce'] < first_ce * 0.8                         # started from the trained weights
    assert rows[-1]['ce_parallel'] < rows[0]['ce_parallel']
    assert any('val_ce_parallel' in r for r in log)
    wm = load_world_model(tmp_path / 'par' / 'world_model')
    assert wm.transformer.cfg.parallel_decoding and wm.transformer.cfg.width == 32
    assert wm.transformer.cfg.dropout == 0.1
    code = main(['evaluate', '--checkpoint', str(tmp_path / 'par' / 'world_model'), '--passes', '2',
                 '--data', str(SAMPLE_DATASET), '--horizon', '4', '--samples', '1', '--max-windows', '1',
                 '--no-action-following', '--no-rewards', '--out', str(tmp_path / 'eval'), '--no-progress'])
    assert code == 0
    res = json.loads((tmp_path / 'eval' / 'results.json').read_text())
    assert {'RoDyn', 'RoDyn, 2 passes'} <= set(res['results'])
    # --passes on a token-by-token checkpoint, and an --init of another tokenizer, are clear errors.
    assert main(['evaluate', '--checkpoint', str(tmp_path / 'ar' / 'world_model'), '--passes', '2', '--data',
                 str(SAMPLE_DATASET), '--out', str(tmp_path / 'e2'), '--no-progress']) == 2
    torch.manual_seed(1)
    ckpt.save(tmp_path / 'tok2', 'tokenizer', to_dict(tcfg),
              {f'model.{k}': v for k, v in Tokenizer(tcfg.model).state_dict().items()})
    other = load_config(ARRunConfig, overrides={**common, 'train.tokenizer': str(tmp_path / 'tok2'),
                                                'train.init': str(tmp_path / 'ar' / 'world_model')})
    from rodyn_ros.config import ConfigError
    with pytest.raises(ConfigError, match='another tokenizer'):
        train(other, SAMPLE_DATASET, tmp_path / 'bad', progress=False)


def test_compiled_passes_equal_eager_passes():
    """The compiled fixed-shape pass (fast_decode) gives the eager pass's hidden states (float rounding) and,
    here, the same tokens; a frame's first pass, with and without the previous frame's tokens, and the later
    passes each compile once."""
    from rodyn_ros.model import fast_decode
    from rodyn_ros.model.rollout import RolloutSession

    _, wm = parallel_world_model()
    ctx, plan = sample_context()
    tr = wm.transformer
    dec = fast_decode.get_decoder(wm)
    with torch.no_grad():
        nd = tr.cfg.dynamics_tokens
        for commit in (1, nd + 1):
            a, b = tr.new_cache(2), tr.new_cache(2)
            prefix = torch.randn(2, 9, tr.cfg.width)
            tr.hidden(prefix, a), tr.hidden(prefix, b)
            x = torch.randn(2, commit + nd, tr.cfg.width)
            eager = tr.hidden(x, a, commit=commit)
            comp = dec.passes(x, b, commit)
            assert a.length == b.length == 9 + commit
            torch.testing.assert_close(comp, eager, atol=5e-5, rtol=1e-4)
            torch.testing.assert_close(b.k[0][:, :, :a.length], a.k[0][:, :, :a.length], atol=5e-5, rtol=1e-4)
        for temperature in (0.0, 1.0):
            runs = [RolloutSession(wm, ctx, 2, temperature, 10, 3, 'persistent', c, passes=2).step(plan)
                    for c in (False, True)]
            assert torch.equal(runs[0].tokens, runs[1].tokens)
    nd = tr.cfg.dynamics_tokens     # the rollouts' three pass shapes (n, commit), beside the direct calls above
    assert dec.failed is None and {(nd + 1, 1), (2 * nd + 1, nd + 1), (nd, 0)} <= {k[1:3] for k in dec.pass_shapes}
