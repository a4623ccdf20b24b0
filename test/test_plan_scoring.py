"""Scores-only rollouts (`WorldModel.score`, `outputs='scores'`): K candidate plans from one context give the
rewards and robot masks of the full rollout, without decoding colour or depth."""
from __future__ import annotations

import pytest
import torch
from test_world_model import sample_context, tiny_world_model

from rodyn_ros.model.checkpoint_kinds import load_world_model
from rodyn_ros.paths import model_path


def candidate_plans(plan: torch.Tensor, k: int) -> torch.Tensor:
    """K distinct plans (K, H, 8) around a recorded one: shifted in x / z, gripper as recorded."""
    g = torch.Generator().manual_seed(5)
    plans = plan[None].repeat(k, 1, 1)
    plans[:, :, [0, 2]] += 0.05 * torch.randn(k, 1, 2, generator=g)
    return plans


def full_rollout(wm, ctx, plans, n_samples, **kw):
    """The same K x N imagined futures with every output decoded: one session, per-sample plans."""
    session = wm.start(ctx, plans.shape[0] * n_samples, **kw)
    return session.step(plans.repeat_interleave(n_samples, 0)[None])


@pytest.mark.parametrize('mask_guidance', [True, False])
def test_scores_equal_the_full_rollouts_rewards_and_masks(mask_guidance):
    wm = tiny_world_model(mask_guidance, reward_head=True)
    ctx, plan = sample_context()
    one = {k: v[:1] for k, v in ctx.items()}
    plans = candidate_plans(plan[0], 3)
    got = wm.score(one, plans, n_samples=2, seed=7, top_k=5)
    want = full_rollout(wm, one, plans, 2, seed=7, top_k=5)
    assert got.rgb is None and got.depth is None
    assert torch.equal(got.tokens, want.tokens)           # the same draws, in the same order
    assert torch.equal(got.reward, want.reward)           # the same batch through the same heads: exactly
    assert torch.equal(got.mask, want.mask)
    assert got.reward.shape == (1, 6, 4) and got.mask.shape == (1, 6, 4, 64, 64)


def test_scores_on_the_bundled_checkpoint_with_parallel_decoding():
    """The shipped model (mask guidance, reward head, parallel decoding, fp16 weights): scores equal the full
    rollout's for the same seed, different plans get different scores, and the mask is a probability."""
    wm = load_world_model(model_path('default/world_model'))
    ctx, plan = sample_context()
    one = {k: v[:1] for k, v in ctx.items()}
    plans = candidate_plans(plan[0], 4)
    passes = 4 if wm.transformer.cfg.parallel_decoding else None
    got = wm.score(one, plans, n_samples=1, seed=3, passes=passes)
    want = full_rollout(wm, one, plans, 1, seed=3, passes=passes)
    assert torch.equal(got.tokens, want.tokens) and torch.equal(got.reward, want.reward)
    assert torch.equal(got.mask, want.mask) and 0 <= got.mask.min() and got.mask.max() <= 1
    assert len({tuple(r.tolist()) for r in got.reward[0]}) > 1


def test_a_scores_session_slides_past_max_future_frames_like_a_full_one():
    """Past max_future_frames the session re-encodes its newest frames: a scores session decodes them in full
    then (they become the context), so its later rewards still equal the full session's."""
    wm = tiny_world_model(True, reward_head=True)
    ctx, plan = sample_context()
    one = {k: v[:1] for k, v in ctx.items()}
    long = torch.cat([plan[:1], plan[:1] + 0.01], dim=1)   # 8 frames, max_future_frames is 4
    scores = wm.start(one, 2, seed=1, outputs='scores').step(long)
    full = wm.start(one, 2, seed=1).step(long)
    assert torch.equal(scores.tokens, full.tokens) and torch.equal(scores.reward, full.reward)
    assert torch.equal(scores.mask, full.mask)


def test_bad_score_requests_are_refused():
    wm = tiny_world_model(True, reward_head=True)
    ctx, plan = sample_context()
    one = {k: v[:1] for k, v in ctx.items()}
    with pytest.raises(ValueError, match='one context'):
        wm.score(ctx, plan[:1].repeat(2, 1, 1))
    with pytest.raises(ValueError, match='plans must be'):
        wm.score(one, plan[0])
    with pytest.raises(ValueError, match='horizon 5 outside'):
        wm.score(one, torch.cat([plan[:1], plan[:1, :1]], dim=1))
    bad = candidate_plans(plan[0], 2)
    bad[1, 2, 0] = float('nan')
    with pytest.raises(ValueError, match='NaN'):
        wm.score(one, bad)
    with pytest.raises(ValueError, match="outputs 'pixels'"):
        wm.start(one, outputs='pixels')
