"""The compiled fixed-shape decode step (rodyn_ros.model.fast_decode) against the eager rollout.

Cost: each model / batch size compiles once per process (inductor C++ codegen): ~10-20 s for the tiny model
and ~15-45 s for the default checkpoint on the 2-core dev CPU (less with a warm inductor cache in /tmp).
"""
from __future__ import annotations

import logging

import pytest
import torch
from test_world_model import sample_context, tiny_world_model

from rodyn_ros.model import fast_decode
from rodyn_ros.model.checkpoint_kinds import load_world_model
from rodyn_ros.model.transformer import KVCache

LOGIT_TOL = 5e-5   # measured <= ~3e-6 (float summation order in the fused kernels)


def run(wm, ctx, plan, compiled, temperature, top_k=None, seed=5, samples=2):
    s = wm.start(ctx, n_samples=samples, temperature=temperature, top_k=top_k, seed=seed)
    s.decoder = fast_decode.get_decoder(wm) if compiled else None
    s.trace = []
    return s.step(plan), torch.stack(s.trace)


def test_kv_cache_is_one_k_and_one_v_tensor_per_layer():
    c = KVCache(3, 2, 4, 10, 8, 'cpu', torch.float32)
    assert len(c.k) == len(c.v) == 3 and c.k[0].shape == (2, 4, 10, 8) and c.max_len == 10
    assert len({t.data_ptr() for t in c.k + c.v}) == 6


@pytest.fixture(scope='module')
def tiny():
    wm = tiny_world_model()
    ctx, plan = sample_context()
    # 6 actions with max_future_frames 4: the session slides (cache cleared and refilled) mid-rollout
    return wm, ctx, torch.cat([plan, plan[:, :2]], 1)


@pytest.mark.parametrize('temperature', [0.0, 1.0])
def test_compiled_equals_eager_on_the_tiny_model(tiny, temperature):
    wm, ctx, plan = tiny
    (eager, le), (comp, lc) = run(wm, ctx, plan, False, temperature), run(wm, ctx, plan, True, temperature)
    assert fast_decode.get_decoder(wm).failed is None
    assert fast_decode.get_decoder(wm).calls > 0
    assert torch.equal(eager.tokens, comp.tokens)        # the compiled step's promise: the same tokens
    assert float((le - lc).abs().max()) < LOGIT_TOL       # (its logits only to a tolerance)
    assert torch.equal(eager.rgb, comp.rgb)               # the same tokens, one eager decoder: the same images


def test_compiled_step_writes_the_cache_in_place(tiny):
    wm, ctx, plan = tiny
    s = wm.start(ctx, n_samples=2, seed=0)
    s.decoder = fast_decode.get_decoder(wm)
    ptrs = [t.data_ptr() for t in s.cache.k + s.cache.v]
    before = s.cache.length
    s.step(plan[:, :1])
    assert s.cache.length > before
    assert [t.data_ptr() for t in s.cache.k + s.cache.v] == ptrs


def test_enable_disable_switch_new_sessions(tiny):
    wm, ctx, _ = tiny
    try:
        fast_decode.enable(wm)
        assert wm.start(ctx).decoder is fast_decode.get_decoder(wm)
        assert wm.start(ctx, cache_mode='none').decoder is None
    finally:
        fast_decode.disable(wm)
    assert wm.start(ctx).decoder is None


def test_a_failing_compile_falls_back_to_eager_and_logs_once(tiny, caplog):
    wm, ctx, plan = tiny
    dec = fast_decode.FastDecoder(wm.transformer)

    def broken(*a, **k):
        raise RuntimeError('no compiler')
    dec._fn = broken
    s = wm.start(ctx, n_samples=2, temperature=1.0, seed=5)
    s.decoder = dec
    s.trace = []
    with caplog.at_level(logging.WARNING, logger='rodyn_ros.model.fast_decode'):
        r = s.step(plan)
    assert dec.failed and 'no compiler' in dec.failed
    assert sum('falling back' in m for m in caplog.messages) == 1
    eager, _ = run(wm, ctx, plan, False, 1.0)
    assert torch.equal(r.tokens, eager.tokens)   # the eager fallback is the eager path: bit-identical


def test_compiled_equals_eager_on_the_bundled_default_checkpoint():
    """A trained model: argmax and top-k sampled tokens identical, logits within LOGIT_TOL (one compile)."""
    from rodyn_ros.paths import model_path

    wm = load_world_model(model_path('default/world_model'))
    ctx, plan = sample_context()
    ctx, plan = {k: v[:1] for k, v in ctx.items()}, plan[:1]
    for temperature in (0.0, 1.0):
        (eager, le), (comp, lc) = (run(wm, ctx, plan, c, temperature, top_k=50, seed=11, samples=1)
                                   for c in (False, True))
        assert fast_decode.get_decoder(wm).failed is None
        assert torch.equal(eager.tokens, comp.tokens), temperature
        assert float((le - lc).abs().max()) < LOGIT_TOL, temperature
    assert len(fast_decode.get_decoder(wm).shapes) == 1
