"""The scene behind the arm (model/scene_plate.py) and the dynamics decoder's swap of it into its reference."""
from __future__ import annotations

import pytest
import torch
from test_tokenizer import TINY, sample_batch

from rodyn_ros import export as export_mod
from rodyn_ros.model import checkpoint as ckpt
from rodyn_ros.model.scene_plate import fill_holes, scene_plate
from rodyn_ros.model.tokenizer import Tokenizer, TokenizerConfig, reference_outputs


def test_fill_holes_keeps_known_pixels_and_fills_the_rest_from_their_neighbours():
    v = torch.zeros(2, 1, 6, 6)
    v[0, 0, :, :3], v[0, 0, :, 3:] = 1.0, 3.0     # left half 1, right half 3
    known = torch.ones(2, 1, 6, 6, dtype=torch.bool)
    known[0, 0, 2:4, 1:5] = False                   # a hole across the edge
    known[1] = False                                 # a row with nothing known
    v[1] = 7.0
    out = fill_holes(v, known)
    assert torch.equal(out[0][known[0]], v[0][known[0]])
    hole = out[0, 0, 2:4, 1:5]
    assert torch.all((hole >= 1.0) & (hole <= 3.0))
    assert torch.allclose(out[0, 0, 2:4, 1], torch.ones(2)) and torch.allclose(out[0, 0, 2:4, 4], torch.full((2,), 3.0))
    assert torch.equal(out[1], v[1])                 # nothing to fill from: unchanged


def test_scene_plate_takes_the_newest_frame_without_the_arm_and_fills_what_every_frame_covers():
    frames = {'rgb': torch.zeros(1, 2, 3, 4, 4)}
    frames['rgb'][:, 0] = 0.25    # the older frame
    frames['rgb'][:, 1] = 0.75    # the newest
    arm = torch.zeros(1, 2, 4, 4, dtype=torch.bool)
    arm[0, 1, 0, 0] = True        # arm in the newest frame only: the older frame's pixel
    arm[0, :, 3, 3] = True        # arm in both: filled from the neighbours (0.75 around it)
    plate, seen = scene_plate(frames, arm)
    assert plate['rgb'].shape == (1, 3, 4, 4)
    assert torch.allclose(plate['rgb'][0, :, 0, 0], torch.full((3,), 0.25))
    assert torch.allclose(plate['rgb'][0, :, 3, 3], torch.full((3,), 0.75))
    assert torch.allclose(plate['rgb'][0, :, 1, 1], torch.full((3,), 0.75))
    assert bool(seen[0, 0, 0, 0]) and not bool(seen[0, 0, 3, 3])


def _copying_decoder_with_a_free_frame(model):
    """rgb and depth gates shut on the reference (copy it); the mask decodes 'no arm' everywhere."""
    dec = model.dynamics_decoder
    for m in ('rgb', 'depth'):
        torch.nn.init.constant_(dec.gate_heads[m].bias, 40.0)
    torch.nn.init.constant_(dec.gate_heads['mask'].bias, -40.0)
    head = dec.heads['mask']
    torch.nn.init.zeros_(head.weight)
    torch.nn.init.constant_(head.bias, -40.0)
    if dec.refine is not None:
        for p in dec.refine['mask'].parameters():
            torch.nn.init.zeros_(p)


@pytest.mark.parametrize('fusion', ['rd', 'naive_concat'])
def test_where_the_arm_left_the_blend_copies_the_scene_behind_it_not_the_arm(fusion):
    torch.manual_seed(0)
    model = Tokenizer(TokenizerConfig(**{**TINY, 'reference': True, 'fusion': fusion, 'scene_plate': True})).eval()
    _copying_decoder_with_a_free_frame(model)
    batch = sample_batch()
    inputs = model.prepare(batch)
    ctx = {m: v[:, :2] for m, v in inputs.items()}
    arm = (batch['robot_mask'][:, :2] > 0) & batch['robot_mask_valid'][:, :2, None, None].bool()
    assert arm[:, 1].any(), 'the sample frames must show the arm'
    enc, memory = model.encode_context(ctx)
    dyn = model.encode_dynamics({m: v[:, 2:] for m, v in inputs.items()}, memory)
    out = model.decode_dynamics(dyn.z_q, memory)
    plate, _ = scene_plate({'rgb': ctx['rgb']}, arm)
    want = reference_outputs(plate)
    ref = memory.reference
    here = arm[:, 1]
    for k in range(out['rgb'].shape[1]):
        got = out['rgb'][:, k].permute(0, 2, 3, 1)
        torch.testing.assert_close(got[here], want['rgb'].permute(0, 2, 3, 1)[here], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(got[~here], ref['rgb'].permute(0, 2, 3, 1)[~here], atol=1e-4, rtol=1e-4)
        # depth is not swapped (scene_plate.SWAPPED): the reference's depth, arm and all
        torch.testing.assert_close(out['depth'][:, k, 0], ref['depth'][:, 0], atol=1e-4, rtol=1e-4)
    # an rgb-only decode swaps the same pixels (the mask is decoded for it, not returned)
    only = model.decode_dynamics(dyn.z_q, memory, outputs=('rgb',))
    assert set(only) == {'rgb'}
    torch.testing.assert_close(only['rgb'], out['rgb'])
    # off, the same decoder copies the arm where it was
    model.cfg.scene_plate = False
    _, plain_memory = model.encode_context(ctx)
    plain = model.decode_dynamics(dyn.z_q, plain_memory)
    got = plain['rgb'][:, 0].permute(0, 2, 3, 1)
    torch.testing.assert_close(got[here], ref['rgb'].permute(0, 2, 3, 1)[here], atol=1e-4, rtol=1e-4)
    assert not torch.allclose(got[here], want['rgb'].permute(0, 2, 3, 1)[here], atol=1e-2)


def test_samples_of_a_memory_carry_its_scene():
    torch.manual_seed(0)
    model = Tokenizer(TokenizerConfig(**{**TINY, 'reference': True, 'scene_plate': True})).eval()
    inputs = model.prepare(sample_batch())
    _, memory = model.encode_context({m: v[:, :2] for m, v in inputs.items()})
    rep = memory.repeat_interleave(3)
    assert rep.scene['rgb'].shape[0] == 6 and rep.scene_arm.shape[0] == 6
    torch.testing.assert_close(rep.select(slice(3, 4)).scene['rgb'], memory.scene['rgb'][1:2])


def test_scene_plate_needs_a_blending_tokenizer_with_a_mask(tmp_path):
    with pytest.raises(ValueError, match='scene_plate'):
        TokenizerConfig(**{**TINY, 'reference': True, 'modalities': ['rgb', 'depth'], 'scene_plate': True})
    with pytest.raises(ValueError, match='scene_plate'):
        TokenizerConfig(**{**TINY, 'scene_plate': True})
    model = Tokenizer(TokenizerConfig(**{**TINY, 'modalities': ['rgb', 'depth']}))
    src = tmp_path / 'tok'
    from dataclasses import asdict
    ckpt.save(src, 'tokenizer', {'model': asdict(model.cfg)}, dict(model.state_dict()), {})
    with pytest.raises(ckpt.CheckpointError, match='--scene-plate'):
        export_mod.export(src, tmp_path / 'out', scene_plate=True)


def test_a_known_arm_places_the_scene_in_colour_and_depth_and_overrides_the_decoded_mask():
    torch.manual_seed(0)
    model = Tokenizer(TokenizerConfig(**{**TINY, 'reference': True, 'scene_plate': True})).eval()
    _copying_decoder_with_a_free_frame(model)     # the decoded mask says 'free' everywhere
    batch = sample_batch()
    inputs = model.prepare(batch)
    ctx = {m: v[:, :2] for m, v in inputs.items()}
    arm = (batch['robot_mask'][:, :2] > 0) & batch['robot_mask_valid'][:, :2, None, None].bool()
    _, memory = model.encode_context(ctx)
    dyn = model.encode_dynamics({m: v[:, 2:] for m, v in inputs.items()}, memory)
    plate, _ = scene_plate({'rgb': ctx['rgb'], 'depth': ctx['depth']}, arm)
    want, ref, here = reference_outputs(plate), memory.reference, arm[:, 1]
    k = dyn.z_q.shape[1]
    free = model.decode_dynamics(dyn.z_q, memory, known_masks=torch.zeros(2, k, 64, 64))
    still = model.decode_dynamics(dyn.z_q, memory, known_masks=torch.ones(2, k, 64, 64))
    for f in range(k):
        torch.testing.assert_close(free['depth'][:, f, 0][here], want['depth'][:, 0][here], atol=1e-4, rtol=1e-4)
        got = free['rgb'][:, f].permute(0, 2, 3, 1)
        torch.testing.assert_close(got[here], want['rgb'].permute(0, 2, 3, 1)[here], atol=1e-4, rtol=1e-4)
        # the arm known to stay: the reference, arm and all, though the decoded mask calls it free
        torch.testing.assert_close(still['rgb'][:, f], ref['rgb'], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(still['depth'][:, f, 0], ref['depth'][:, 0], atol=1e-4, rtol=1e-4)


def test_a_session_places_the_scene_by_the_known_future_masks_it_is_given():
    """Wiring through RolloutSession: with scene_plate the depth changes only where the arm is known to have left
    (the given future masks); colour changes by the decoded masks too. Two windows (a slide) and two samples."""
    from dataclasses import replace

    from test_world_model import sample_context
    from tiny_models import TINY_TOK

    from rodyn_ros.model.transformer import TransformerConfig, WorldTransformer
    from rodyn_ros.model.world_model import WorldModel

    torch.manual_seed(0)
    tc = TokenizerConfig(**{**TINY_TOK, 'reference': True})
    wc = TransformerConfig(width=32, depth=2, heads=2, context_frames=2, context_tokens=tc.context_tokens,
                           dynamics_tokens=tc.dynamics_tokens, context_vocab=32, dynamics_vocab=32,
                           max_future_frames=2, mask_guidance=True)
    off = WorldModel(Tokenizer(tc), WorldTransformer(wc)).eval()
    on = WorldModel(Tokenizer(replace(tc, scene_plate=True)), off.transformer).eval()
    on.tokenizer.load_state_dict(off.tokenizer.state_dict())
    ctx, plan = sample_context()
    assert ((ctx['robot_mask'][:, -1] > 0) & ctx['robot_mask_valid'][:, -1, None, None].bool()).any()
    free = torch.zeros(2, plan.shape[1], 64, 64)
    run = lambda wm, masks: wm.start(ctx, n_samples=2, temperature=0, slide='imagined').step(plan, masks)  # noqa: E731
    first = slice(0, 2)          # the first window (past it the re-encoded colour differs, and so the context)
    a, b = run(off, None), run(on, None)
    assert torch.equal(a.tokens[:, :, first], b.tokens[:, :, first])
    assert torch.equal(a.depth[:, :, first].nan_to_num(-1), b.depth[:, :, first].nan_to_num(-1))
    assert not torch.equal(a.rgb[:, :, first], b.rgb[:, :, first])
    assert b.rgb.shape[2] == plan.shape[1] and torch.isfinite(b.depth).any()
    a, b = run(off, free), run(on, free)
    assert torch.equal(a.tokens[:, :, first], b.tokens[:, :, first])
    assert not torch.equal(a.depth[:, :, first].nan_to_num(-1), b.depth[:, :, first].nan_to_num(-1))


def test_a_moved_object_is_drawn_without_the_arm_and_stays_in_front_of_the_scene_plate(monkeypatch):
    """object_motion moves the object layer by its shift. Where the moved layer stands and this frame's arm does
    not, the blend's reference is the object taken from the reference with its arm replaced by the plate (an arm
    that covered it does not travel with it), and the plate does not paint the table over it (OBJECT_GUARD)."""
    from rodyn_ros.model import scene_plate as plate_mod

    torch.manual_seed(0)
    model = Tokenizer(TokenizerConfig(**{**TINY, 'reference': True, 'scene_plate': True, 'motion': True,
                                         'object_motion': True, 'object_code': True})).eval()
    _copying_decoder_with_a_free_frame(model)     # gates copy the reference; the decoded mask: no arm
    batch = sample_batch()
    inputs = model.prepare(batch)
    ctx = {m: v[:, :2] for m, v in inputs.items()}
    arm = (batch['robot_mask'][:, :2] > 0) & batch['robot_mask_valid'][:, :2, None, None].bool()
    here = arm[:, 1]                                # the reference's arm
    _, memory = model.encode_context(ctx)
    dyn = model.encode_dynamics({m: v[:, 2:] for m, v in inputs.items()}, memory)
    k = dyn.z_q.shape[1]
    layer = torch.full((2, 1, 64, 64), -20.0)
    layer[..., :32] = 20.0                          # the object: the left half of the frame
    right16 = torch.zeros(2, k, 2)
    right16[..., 0] = 0.5                           # moved 16 px right (grid units: 2 = the frame side)

    def decode(guard):
        monkeypatch.setattr(plate_mod, 'OBJECT_GUARD', guard)
        memory.object_layer = layer
        return model.decode_dynamics(dyn.z_q, memory, shift=right16)['rgb'][:, 0].permute(0, 2, 3, 1)

    guarded, unguarded = decode(4.0), decode(0.0)
    ref = memory.reference['rgb'].permute(0, 2, 3, 1)
    plate = reference_outputs(scene_plate({'rgb': ctx['rgb']}, arm)[0])['rgb'].permute(0, 2, 3, 1)
    arm_free = torch.where(here[..., None], plate, ref)
    region = torch.zeros_like(here)
    region[..., 20:44] = True                       # inside the moved layer (columns 16-47)
    source = torch.roll(arm_free, 16, dims=2)       # what was 16 px to the left
    torch.testing.assert_close(guarded[region], source[region], atol=1e-3, rtol=1e-3)
    left = region & here                            # where the reference had the arm, and it has gone
    assert left.any() and (region & ~here).any(), 'the arm must reach into the moved object'
    torch.testing.assert_close(unguarded[left], plate[left], atol=1e-3, rtol=1e-3)    # without: painted over
    assert not torch.allclose(source[left], plate[left], atol=1e-2)
    moved_arm = region & torch.roll(here, 16, dims=2) & ~here    # the arm would have travelled here with it
    assert moved_arm.any()
    assert not torch.allclose(guarded[moved_arm], torch.roll(ref, 16, dims=2)[moved_arm], atol=1e-2)


def test_the_place_a_moved_object_left_shows_the_scene_behind_it_in_the_swapped_modalities(monkeypatch):
    """OBJECT_SWAPPED (off by default): where the object layer was and its moved layer is not, off the arm, the
    blend's reference in those modalities is a plate with the object filled from its neighbours; a still object
    (no shift) is never touched."""
    from rodyn_ros.model import scene_plate as plate_mod
    from rodyn_ros.model import tokenizer as tok_mod

    torch.manual_seed(0)
    model = Tokenizer(TokenizerConfig(**{**TINY, 'reference': True, 'scene_plate': True, 'motion': True,
                                         'object_motion': True, 'object_code': True})).eval()
    _copying_decoder_with_a_free_frame(model)
    batch = sample_batch()
    inputs = model.prepare(batch)
    ctx = {m: v[:, :2] for m, v in inputs.items()}
    arm = (batch['robot_mask'][:, :2] > 0) & batch['robot_mask_valid'][:, :2, None, None].bool()
    layer = torch.full((2, 1, 64, 64), -20.0)
    layer[..., 8:40, 8:40] = 20.0                    # the object, in the reference

    def decode(swapped, shift_px):
        monkeypatch.setattr(plate_mod, 'OBJECT_SWAPPED', swapped)
        monkeypatch.setattr(tok_mod, 'OBJECT_SWAPPED', swapped)
        memory = memory_with_layer(model, ctx, layer)
        dyn = model.encode_dynamics({m: v[:, 2:] for m, v in inputs.items()}, memory)
        shift = torch.zeros(2, dyn.z_q.shape[1], 2)
        shift[..., 0] = shift_px / 32
        return model.decode_dynamics(dyn.z_q, memory, shift=shift)['depth'][:, 0, 0], memory

    still, _ = decode(('depth',), 0)
    moved, memory = decode(('depth',), 16)
    off, _ = decode((), 16)
    ref = memory.reference['depth'][:, 0]
    behind = reference_outputs(scene_plate({'rgb': ctx['rgb'], 'depth': ctx['depth']},
                                           arm | (torch.sigmoid(layer) > 0.25))[0])
    vacated = torch.zeros(2, 64, 64, dtype=torch.bool)
    vacated[:, 10:38, 10:22] = True                  # the layer's left part, which a 16 px shift right leaves
    vacated &= ~arm[:, 1]
    assert vacated.any()
    torch.testing.assert_close(moved[vacated], behind['depth'][:, 0][vacated], atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(off[vacated], ref[vacated], atol=1e-3, rtol=1e-3)
    assert not torch.allclose(ref[vacated], behind['depth'][:, 0][vacated], atol=1e-2)
    free = ~arm[:, 1]
    torch.testing.assert_close(still[free], ref[free], atol=1e-3, rtol=1e-3)   # no shift: nothing swapped


def memory_with_layer(model, ctx, logit):
    """The context's memory with the object layer set before the plate is built (encode_context builds the plate
    behind the object from the memory's layer)."""
    original = model.object_layer
    model.object_layer = lambda memory: memory.object_layer if memory.object_layer is not None else logit
    try:
        _, memory = model.encode_context(ctx)
    finally:
        model.object_layer = original
    memory.object_layer = logit
    return memory
