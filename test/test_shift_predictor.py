"""model.shift_predictor: object_code's shift tokens predicted from the object layer, the robot mask and the action
(model/shift_predictor.py), trained teacher-forced on the token cache and used by every rollout in place of the
transformer's code logits."""
from __future__ import annotations

import dataclasses

import pytest
import torch
from test_object_code import coded_world_model
from test_tokenizer import sample_batch

from rodyn_ros.model import shift_predictor as sp
from rodyn_ros.model.transformer import TransformerConfig, WorldTransformer

A = 8


def pushes(n: int, gen: torch.Generator):
    """Synthetic transitions on a 16x16 grid: an object square, a gripper blob beside it or far from it, and the EE
    moving in x; the object moves 2 px per 1 cm of EE motion only when the gripper touches it from the side the
    EE moves towards it."""
    layer, mask = torch.zeros(n, 16, 16), torch.zeros(n, 16, 16)
    action, state = torch.zeros(n, A), torch.zeros(n, A)
    target = torch.zeros(n, 2)
    for i in range(n):
        r, c = (int(v) for v in torch.randint(3, 10, (2,), generator=gen))
        layer[i, r:r + 3, c + 2:c + 5] = 1
        touching = bool(torch.rand((), generator=gen) < 0.5)
        if touching:
            mask[i, r:r + 3, c:c + 2] = 1             # just left of the object
        else:
            mask[i, 0:2, 14:16] = 1                   # in a far corner
        dx = float(torch.rand((), generator=gen) * 0.02)    # metres this frame, towards +x
        state[i, 0] = 0.3
        action[i, 0] = 0.3 + dx
        target[i, 0] = 200 * dx if touching else 0.0
    return layer, mask, action, state, target


def test_the_predictor_learns_that_a_pushed_object_moves_with_the_gripper():
    """A real, tiny training run: from 'never moves' (its initial output) to well under that baseline's error."""
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    net = sp.ShiftPredictor(A, 8)
    mean, std, dstd = torch.zeros(A), torch.ones(A), torch.full((A,), 0.01)
    layer, mask, action, state, target = pushes(256, gen)
    vec = sp.step_vector(action, state, torch.zeros(256, 2), mean, std, dstd)
    assert net(layer, mask, vec).abs().max() == 0            # starts as "the object does not move"
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(150):
        idx = torch.randint(0, 256, (32,), generator=gen)
        loss = sp.shift_loss(net(layer[idx], mask[idx], vec[idx]), target[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    tl, tm, ta, ts, tt = pushes(128, gen)
    with torch.no_grad():
        err = (net(tl, tm, sp.step_vector(ta, ts, torch.zeros(128, 2), mean, std, dstd)) - tt).abs().mean()
    baseline = tt.abs().mean()
    assert err < 0.25 * baseline, (float(err), float(baseline))


def test_teacher_forced_steps_are_the_encoders_steps_and_move_the_layer_to_where_the_object_is():
    layer = torch.zeros(1, 16, 16)
    layer[0, 4:8, 4:8] = 1
    moved = sp.moved(layer, torch.tensor([[4.0, 8.0]]), resolution=64)       # 4 px = 1 cell of 16 at 64
    assert torch.allclose(moved[0, 6:10, 5:9], torch.ones(4, 4)) and float(moved.sum()) == pytest.approx(16)
    assert not sp.layer_present(torch.zeros(1, 16, 16), 64) and sp.layer_present(layer, 64)

    seen = []

    class Recorder(torch.nn.Module):
        target = 'step'

        def forward(self, layer, mask, vector):
            seen.append(layer.clone())
            return torch.zeros(layer.shape[0], 2)

    shifts = torch.tensor([[[1.0, 0.0], [3.0, 0.0], [3.0, 1.0]]])            # cumulative, from the reference
    actions = torch.zeros(1, 4, A)                                          # T0 = 2, K = 3: 4 transitions
    pred, target = sp.training_predictions(Recorder(), layer, torch.zeros(1, 4, 16, 16), actions, torch.zeros(1, A),
                                           shifts, 2, 64, torch.zeros(A), torch.ones(A), torch.ones(A))
    assert torch.equal(target, torch.tensor([[[1.0, 0.0], [2.0, 0.0], [0.0, 1.0]]]))
    assert pred.shape == (1, 3, 2)
    # frame k's step sees the layer where the encoder put the object after frame k - 1
    assert torch.allclose(seen[0][1], sp.moved(layer, torch.tensor([[1.0, 0.0]]), 64)[0])
    assert torch.allclose(seen[0][2], sp.moved(layer, torch.tensor([[3.0, 0.0]]), 64)[0])


def context():
    batch = sample_batch(k=0)
    ctx = {k: batch[k] for k in ('rgb', 'depth', 'robot_mask', 'robot_mask_valid')}
    ctx.update(ee_pose=torch.zeros(2, 2, 7), gripper=torch.zeros(2, 2))
    return ctx


def test_rollouts_take_the_code_tokens_from_the_predictor_and_start_again_at_a_slide():
    wm = coded_world_model(shift_predictor=True)
    tc = wm.tokenizer.cfg
    with torch.no_grad():
        wm.transformer.shift_predictor.proposal.bias[0] = 1.0    # every step: +1 px in x
    values = torch.tensor(tc.shift_values)
    for passes in (None, 2):
        session = wm.start(context(), n_samples=2, passes=passes, seed=1)
        res = session.step(torch.zeros(2, 6, 8))                     # 4 frames, then a slide (max_future_frames)
        codes = res.tokens[..., -2:] - tc.dynamics_codebook
        assert torch.equal(values[codes[..., 0]], torch.tensor([1.0, 2.0, 3.0, 4.0, 1.0, 2.0]).expand(2, 2, 6)), passes
        assert torch.equal(values[codes[..., 1]], torch.zeros(2, 2, 6))
        assert session.slides == 1
    # no object in the reference (the layer's logit far below 0): no step, whatever the predictor proposes
    with torch.no_grad():
        wm.tokenizer.dynamics_decoder.flow_object_layer[-1].bias.fill_(-20.0)
    res = wm.rollout(context(), torch.zeros(2, 3, 8), passes=2)
    assert torch.equal(values[res.tokens[..., -2:] - tc.dynamics_codebook], torch.zeros(2, 1, 3, 2))


def test_an_anchored_slide_keeps_the_arm_and_the_object_where_it_was_and_is_as_imagined():
    """slide 'anchored' sets back to the observed frame only the scene away from the arm (in the observed frame and
    the imagined one) and from the object (where it was observed and where it has moved to since)."""
    from rodyn_ros.model.rollout import ANCHOR_MARGIN, dilate

    wm = coded_world_model(shift_predictor=True)
    with torch.no_grad():
        wm.transformer.shift_predictor.proposal.bias[0] = 1.0    # every step: +1 px in x
    session = wm.start(context(), n_samples=1, passes=2, seed=1)
    session.step(torch.zeros(2, 3, 8))
    torch.testing.assert_close(session.shift_px[:, 0], torch.full((2,), 3.0))
    res = wm.tokenizer.cfg.resolution
    square = torch.zeros(2, res, res)
    square[:, 20:28, 20:28] = 1
    session.anchor_layer = session.window_layer = square      # an object the size of a puck (untrained: none)
    arm = torch.zeros(2, res, res)
    arm[:, :4, :4] = 1
    entry = {'depth': torch.ones(2, res, res), 'robot_mask': arm, 'robot_mask_valid': torch.ones(2, dtype=torch.bool)}
    changed = session._changed(entry)
    was = session.anchor_layer > 0.1
    now = sp.moved(session.anchor_layer, session.shift_px, res) > 0.1
    assert was.any() and not torch.equal(was, now)
    for region in (was, now, arm > 0.5, session.anchor['robot']):
        assert changed[dilate(region, ANCHOR_MARGIN)].all()
    assert not changed[~dilate(was | now | (arm > 0.5) | session.anchor['robot'], ANCHOR_MARGIN)].any()
    # a row without a robot mask (here or in the observed frame): where the arm is is not known, nothing is static
    entry['robot_mask_valid'] = torch.tensor([False, True])
    assert session._changed(entry)[0].all() and torch.equal(session._changed(entry)[1], changed[1])
    entry['robot_mask_valid'] = torch.ones(2, dtype=torch.bool)
    session.anchor['robot_valid'] = torch.tensor([True, False])
    assert session._changed(entry)[1].all() and torch.equal(session._changed(entry)[0], changed[0])


def test_the_predictor_needs_the_code_tokens_and_mask_guidance():
    with pytest.raises(ValueError, match='code_tokens 2'):
        WorldTransformer(TransformerConfig(width=32, depth=1, heads=2, shift_predictor=True))
    with pytest.raises(ValueError, match='mask_guidance'):
        TransformerConfig(shift_predictor=True, mask_guidance=False, dynamics_tokens=18, dynamics_vocab=93,
                          code_tokens=2, code_vocab=29)
    with pytest.raises(ValueError, match='shift_delta_std needs 8'):
        TransformerConfig(shift_predictor=True, dynamics_tokens=18, dynamics_vocab=93, code_tokens=2, code_vocab=29,
                          shift_delta_std=[1.0])


def test_export_refuses_a_code_temperature_the_predictor_would_ignore(tmp_path):
    from rodyn_ros.export import set_code_temperature
    from rodyn_ros.model import checkpoint as ckpt

    model = {'code_tokens': 2, 'shift_predictor': True}
    with pytest.raises(ckpt.CheckpointError, match='shift predictor'):
        set_code_temperature('world_model', {'model': model}, 1.0, tmp_path / 'wm')


def test_export_grafts_a_trained_predictor_onto_another_transformer_of_its_tokenizer(tmp_path):
    """The predictor never reads the transformer: `rodyn export --shift-predictor` moves it between world models of one
    tokenizer, bit for bit, and refuses one of another tokenizer or other action statistics."""
    from rodyn_ros.export import export
    from rodyn_ros.model import checkpoint as ckpt
    from rodyn_ros.model.checkpoint_kinds import load_world_model, save_world_model, world_model_config

    def save(wm, name, sha='tok'):
        cfg = world_model_config({}, wm.transformer.cfg, {'config': {'model': {}}, 'sha256': sha},
                                 {'rate_hz': 20.0, 'resolution': [64, 64], 'action_names': list('xyzabcdg'),
                                  'action_definition': 'test'})
        cfg['tokenizer'] = dataclasses.asdict(wm.tokenizer.cfg)
        return save_world_model(tmp_path / name, wm.tokenizer, wm.transformer, cfg)

    donor = coded_world_model(shift_predictor=True, shift_delta_std=[0.5] * A)
    with torch.no_grad():
        donor.transformer.shift_predictor.proposal.bias[0] = 1.0
    plain = coded_world_model()
    with torch.no_grad():   # another transformer: its weights must stay its own
        for p in plain.transformer.parameters():
            p.add_(0.01)
    plain.tokenizer.load_state_dict(donor.tokenizer.state_dict())
    save(donor, 'donor'), save(plain, 'plain')
    export(tmp_path / 'plain', tmp_path / 'grafted', shift_predictor=tmp_path / 'donor')
    got = load_world_model(tmp_path / 'grafted')
    assert got.transformer.cfg.shift_predictor and got.transformer.cfg.shift_delta_std == [0.5] * A
    own = ('shift_predictor.', 'shift_delta_std')
    want = {**plain.transformer.state_dict(),
            **{k: v for k, v in donor.transformer.state_dict().items() if k.startswith(own)}}
    have = got.transformer.state_dict()
    assert set(have) == set(want) and all(torch.equal(have[k], want[k]) for k in want)

    save(coded_world_model(), 'other_tok', sha='another')
    with pytest.raises(ckpt.CheckpointError, match='another tokenizer'):
        export(tmp_path / 'other_tok', tmp_path / 'x', shift_predictor=tmp_path / 'donor')
    save(coded_world_model(action_std=[2.0] * A), 'other_actions')
    with pytest.raises(ckpt.CheckpointError, match='action_std'):
        export(tmp_path / 'other_actions', tmp_path / 'x', shift_predictor=tmp_path / 'donor')
    with pytest.raises(ckpt.CheckpointError, match='no world model with a shift predictor'):
        export(tmp_path / 'plain', tmp_path / 'x', shift_predictor=tmp_path / 'plain')


def test_a_total_predictor_gives_each_frame_its_own_shift_from_the_reference():
    """shift_target 'total': the shift itself, not a sum of steps; the net also sees the reference frame's mask."""
    wm = coded_world_model(shift_predictor=True, shift_target='total')
    tc = wm.tokenizer.cfg
    assert wm.transformer.shift_predictor.stem.in_channels == 5
    with torch.no_grad():
        wm.transformer.shift_predictor.proposal.bias[1] = -3.0    # every frame: 3 px up from the reference
    values = torch.tensor(tc.shift_values)
    res = wm.start(context(), n_samples=2, passes=2).step(torch.zeros(2, 6, 8))
    codes = res.tokens[..., -2:] - tc.dynamics_codebook
    assert torch.equal(values[codes[..., 1]], torch.full((2, 2, 6), -3.0))
    assert torch.equal(values[codes[..., 0]], torch.zeros(2, 2, 6))
    layer = torch.zeros(1, 16, 16)
    layer[0, 4:8, 4:8] = 1
    net = sp.ShiftPredictor(A, 8, 'total')
    with pytest.raises(ValueError, match="reference frame's mask"):
        net(layer, layer, torch.zeros(1, 3 * A))
    pred, target = sp.training_predictions(net, layer, torch.zeros(1, 4, 16, 16), torch.zeros(1, 4, A),
                                           torch.zeros(1, A), torch.tensor([[[1.0, 0.0], [3.0, 0.0], [3.0, 1.0]]]),
                                           2, 64, torch.zeros(A), torch.ones(A), torch.ones(A))
    assert torch.equal(target, torch.tensor([[[1.0, 0.0], [3.0, 0.0], [3.0, 1.0]]])) and pred.abs().max() == 0
    with pytest.raises(ValueError, match='shift_target'):
        TransformerConfig(shift_target='velocity')
