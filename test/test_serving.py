"""The node's logic without DDS: synchronizer, context history, plans, parameters, checkpoint checks, request
gating and diagnostics."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace as N

import numpy as np
import pytest
from numerics import FLOAT_ATOL, FLOAT_RTOL, assert_same_frames

from msg_adapters import MessageFormatError
from rodyn_ros.serving.history import ContextHistory, Observation
from rodyn_ros.serving.plan import fit_horizon, hold_plan, plan_from_array, plan_from_pose_array
from rodyn_ros.serving.synchronizer import ApproximateSync, StreamSpec

MS = 1_000_000
REPO = Path(__file__).resolve().parents[1]


def make_sync(**kw):
    return ApproximateSync([StreamSpec('depth', 0.02), StreamSpec('ee_pose', 0.05),
                            StreamSpec('mask', 0.02, required=False)], max_wait_s=0.2, **kw)


def test_sync_matches_nearest_and_waits_for_late_partners():
    s = make_sync()
    assert s.add('color', 1000 * MS, 'c0') == []            # nothing else yet: waits
    assert s.add('ee_pose', 990 * MS, 'p_early') == []      # within tolerance but older: a closer one may come
    assert s.add('depth', 1003 * MS, 'd0') == []
    frames = s.add('ee_pose', 1004 * MS, 'p0')              # newer than the frame: complete
    assert [f.values['color'] for f in frames] == ['c0']
    assert frames[0].values['depth'] == 'd0' and frames[0].values['ee_pose'] == 'p0'
    assert 'mask' not in frames[0].values                   # optional, never published: not waited for
    s.add('mask', 1050 * MS, 'm')                           # once it publishes, frames wait for it
    assert s.add('color', 1100 * MS, 'c1') == [] and s.add('depth', 1100 * MS, 'd') == []
    assert s.add('ee_pose', 1100 * MS, 'p') == []
    assert [f.values.get('mask') for f in s.add('mask', 1101 * MS, 'm1')] == ['m1']


def test_sync_picks_the_nearest_partner_even_when_an_earlier_one_is_nearer():
    """For each stream the predictor synchronizes (its default tolerances, a mask topic included): three
    partners within the tolerance, 15 ms before, 3 ms before and 10 ms after the colour frame. The one 3 ms
    before is the nearest: neither the first within the tolerance (-15) nor the last (+10, the newest, whose
    arrival completes the frame); the other streams have an exact partner. Each stream arrives in stamp order."""
    from rodyn_ros.serving.params import PredictorParams
    from rodyn_ros.serving.synchronizer import predictor_streams

    p = PredictorParams()
    specs = predictor_streams(p.sync_tolerance_s, p.state_tolerance_s, mask_topic=True)
    names = [sp.name for sp in specs]
    assert names == ['depth', 'ee_pose', 'gripper', 'mask']
    assert all(sp.tolerance_s >= 0.015 for sp in specs)         # all three candidates are within it
    t = 1000 * MS
    offsets = {'first': -15, 'nearest': -3, 'last': 10}
    for name in names:
        s = ApproximateSync(specs, max_wait_s=p.sync_max_wait_s, jump_s=p.clock_jump_s)
        out = []
        for other in names:                          # each has published (an optional mask is then waited for)
            out += s.add(other, t - 500 * MS, 'old')
        out += s.add('color', t, 'c')
        for other in names:
            if other != name:
                out += s.add(other, t, f'{other}@0')
        for which in ('first', 'nearest', 'last'):
            out += s.add(name, t + offsets[which] * MS, which)
        out += s.add('color', t + 200 * MS, 'c_next')            # message time moves on: no more waiting
        assert [f.values['color'] for f in out][:1] == ['c'], name
        got = out[0].values
        assert got[name] == 'nearest', (name, got[name])
        assert all(got[o] == f'{o}@0' for o in names if o != name), got


def test_sync_drops_frames_without_partners_and_counts_why():
    s = make_sync()
    s.add('ee_pose', 900 * MS, 'p')
    for i in range(5):
        s.add('color', (1000 + 100 * i) * MS, f'c{i}')
        s.add('ee_pose', (1000 + 100 * i) * MS, 'p')
    s.add('ee_pose', 2000 * MS, 'p')
    assert s.dropped['no depth within 20 ms'] >= 3
    assert len(s.pending) <= s.pending.maxlen


def test_sync_recovers_after_the_clock_jumps_back():
    s = make_sync(jump_s=0.5)
    s.add('color', 10_000 * MS, 'old')
    s.add('depth', 10_000 * MS, 'd')
    s.add('ee_pose', 10_000 * MS, 'p')
    s.add('color', 1_000 * MS, 'new')                        # 9 s back
    assert s.clock_jumps == 1
    s.add('depth', 1_000 * MS, 'd2')
    out = s.add('ee_pose', 1_000 * MS, 'p2')
    assert [f.values['color'] for f in out] == ['new']


def obs(t_ms):
    return Observation(t_ms * MS, np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32), np.zeros(7), 0.0)


def test_history_context_at_the_model_rate_and_clock_jumps():
    h = ContextHistory(keep_s=2.0, jump_s=0.5)
    for t in range(0, 1000, 33):                              # 30 Hz camera
        h.add(obs(t))
    ctx = h.context(3, 0.1)                                   # three frames 100 ms apart
    assert [o.stamp // MS for o in ctx] == [792, 891, 990]
    assert h.context(30, 0.1) is None                         # not enough history yet
    assert h.add(obs(-5000)) is False and h.clock_jumps == 1 and len(h.obs) == 1


def test_plans_from_messages():
    arr = N(data=list(range(16)), layout=N(dim=[N(size=2), N(size=8)]))
    np.testing.assert_array_equal(plan_from_array(arr), np.arange(16, dtype=np.float32).reshape(2, 8))
    flat = N(data=[0.0] * 24, layout=N(dim=[]))
    assert plan_from_array(flat).shape == (3, 8)
    with pytest.raises(MessageFormatError, match=r'expected \[H, 8\]'):
        plan_from_array(N(data=[0.0] * 14, layout=N(dim=[N(size=2), N(size=7)])))
    with pytest.raises(MessageFormatError, match='non-finite'):
        plan_from_array(N(data=[float('nan')] * 8, layout=N(dim=[])))
    pose = N(position=N(x=1.0, y=2.0, z=3.0), orientation=N(x=0.0, y=0.0, z=0.0, w=1.0))
    pa = plan_from_pose_array(N(poses=[pose, pose]), gripper=0.7)
    np.testing.assert_allclose(pa[0], [1, 2, 3, 0, 0, 0, 1, 0.7])
    with pytest.raises(MessageFormatError, match='empty'):
        plan_from_pose_array(N(poses=[]), 0.0)
    held = hold_plan(np.arange(7.0), 0.5, 4)
    assert held.shape == (4, 8) and (held == held[0]).all()
    assert fit_horizon(held[:2], 5).shape == (5, 8) and fit_horizon(held, 2).shape == (2, 8)


# -- parameters ---------------------------------------------------------------------------------------------
def test_params_defaults_equal_the_yaml_and_every_key_is_documented():
    from rodyn_ros import conventions as C
    from rodyn_ros.config import load_yaml
    from rodyn_ros.serving.params import PlayerParams, PredictorParams, from_ros_yaml, specs

    for cls, name in ((PredictorParams, 'predictor.yaml'), (PlayerParams, 'player.yaml')):
        path = REPO / 'config' / name
        block = load_yaml(path)['/**']['ros__parameters']
        assert list(block) == [s.name for s in specs(cls)], name          # every field, in the same order
        assert from_ros_yaml(cls, load_yaml(path)) == cls(), name         # same values
        lines = {ln.split(':')[0].strip(): ln for ln in path.read_text().splitlines() if ln.startswith('    ')}
        undocumented = [k for k in block if '#' not in lines.get(k, '')]
        assert not undocumented, (name, undocumented)
        assert all(s.description for s in specs(cls))
    p = PredictorParams()
    assert (p.color_topic, p.depth_topic, p.plan_topic) == (C.COLOR_TOPIC, C.DEPTH_TOPIC, C.ACTION_PLAN_TOPIC)
    assert (PlayerParams().plan_topic, PlayerParams().ee_pose_topic) == (C.ACTION_PLAN_TOPIC, C.EE_POSE_TOPIC)


def test_params_validation_errors_say_what_is_wrong():
    from rodyn_ros.serving.params import ParamError, PlayerParams, PredictorParams, output_topics, validate

    p = validate(PredictorParams, {'rate_hz': 4, 'horizon': 3})            # an integer is fine for a float
    assert p.rate_hz == 4.0 and isinstance(p.rate_hz, float) and p.horizon == 3
    cases = [({'rate_hz': 0.0}, r'rate_hz=0.0 is out of range: expected 0.01 <= rate_hz <= 100'),
             ({'rate_hz': -20.0}, r'rate_hz=-20.0 is out of range'),
             ({'horizon': 0}, r'horizon=0 is out of range: expected 1 <= horizon'),
             ({'horizon': 'abc'}, r"horizon: expected an integer .*got 'abc' \(str\)"),
             ({'horizon': True}, r'horizon: expected an integer'),
             ({'resolution': 64.0}, r'resolution: expected an integer .*got 64.0 \(float\)'),
             ({'trigger': 'always'}, r"trigger='always': expected one of \['timer', 'plan', 'both'\]"),
             ({'mask_source': 'magic'}, r"expected one of \['topic', 'learned', 'kinematic', 'none'\]"),
             ({'horizn': 3}, r"unknown parameters: 'horizn' \(did you mean 'horizon'\?\)"),
             ({'color_topic': 5}, r'color_topic: expected a string')]
    for values, match in cases:
        with pytest.raises(ParamError, match=match):
            validate(PredictorParams, values)
    with pytest.raises(ParamError, match=r"unknown parameters: 'x'.*; parameter horizon=0 .*; parameter trigger="):
        validate(PredictorParams, {'x': 1, 'horizon': 0, 'trigger': 'y'})      # every problem at once
    with pytest.raises(ParamError, match='loop: expected true or false'):
        validate(PlayerParams, {'loop': 'yes'})
    assert validate(PlayerParams, {'topics': '/a, /b /c'}).topic_list == ['/a', '/b', '/c']
    assert output_topics('/rodyn')['depth'] == '/rodyn/future_depth'
    assert output_topics('/robot1/rodyn/')['camera_info'] == '/robot1/rodyn/camera_info'


# -- checkpoint compatibility -------------------------------------------------------------------------------
def facts(**kw):
    from rodyn_ros.serving.compat import ModelFacts
    from rodyn_ros.serving.params import ACTION_SPACES

    base = dict(name='ck', resolution=64, max_future_frames=8, context_frames=2,
                data_info={'rate_hz': 20.0, 'resolution': [64, 64], 'action_names': ACTION_SPACES['ee_pose_gripper']})
    return ModelFacts(**{**base, **kw})


def test_checkpoint_compatibility_checks():
    from rodyn_ros.serving.compat import IncompatibleCheckpoint, check, frame_dt_s
    from rodyn_ros.serving.params import PredictorParams

    p = PredictorParams()
    check(p, facts())
    assert frame_dt_s(facts()) == pytest.approx(0.05)
    check(PredictorParams(horizon=1), facts())
    cases = [(PredictorParams(resolution=128), facts(), 'predicts 64x64 frames but resolution=128'),
             (PredictorParams(horizon=9), facts(), r'horizon=9 is outside 1..8, the checkpoint max_future_frames'),
             (p, facts(data_info={'rate_hz': 0}), r'rate_hz is 0, expected a number > 0'),
             (p, facts(data_info={'rate_hz': -20.0}), r'rate_hz is -20.0'),
             (p, facts(data_info={}), r'rate_hz is None'),
             (p, facts(data_info={'rate_hz': 20.0, 'action_names': ['a', 'b']}), r"trained on actions \['a', 'b'\]"),
             (p, facts(data_info={'rate_hz': 20.0, 'resolution': [32, 32]}), r'trained on \[32, 32\] frames')]
    for params, f, match in cases:
        with pytest.raises(IncompatibleCheckpoint, match=match):
            check(params, f)


def test_model_facts_of_a_real_checkpoint(tmp_path):
    from tiny_models import write_tiny_checkpoints

    from rodyn_ros.model.checkpoint_kinds import load_world_model
    from rodyn_ros.serving.compat import ModelFacts

    wm, _ = write_tiny_checkpoints(tmp_path, rate_hz=15.0, max_future=6)
    f = ModelFacts.of(load_world_model(wm), str(wm))
    assert (f.resolution, f.max_future_frames, f.context_frames, f.data_info['rate_hz']) == (64, 6, 2, 15.0)


# -- request gating -----------------------------------------------------------------------------------------
def gate(**kw):
    from rodyn_ros.serving.gating import RequestGate

    base = dict(context_frames=2, frame_dt_s=0.1, horizon=4, max_obs_age_s=1.0, max_plan_age_s=2.0,
                max_request_age_s=1.0, no_plan='hold')
    return RequestGate(**{**base, **kw})


def pose_obs(t_ms, x=0.3):
    return Observation(t_ms * MS, np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32),
                       np.array([x, 0, 0, 0, 0, 0, 1.0]), 0.25, frame_id='cam')


def test_gating_staleness_history_plans_and_request_age():
    from rodyn_ros.serving import gating as G

    h = ContextHistory(keep_s=2.0)
    g = gate()
    assert g.request(1000 * MS, h, None, 'timer') == G.Skip(G.NO_OBSERVATION)
    h.add(pose_obs(1000))
    assert g.request(1000 * MS, h, None, 'timer') == G.Skip(G.NO_HISTORY)   # one frame, two needed
    h.add(pose_obs(1100))
    stale = g.request(2200 * MS, h, None, 'timer')                           # newest is 1.1 s old
    assert stale.reason == G.STALE and '1.10 s old' in stale.detail
    req = g.request(1500 * MS, h, None, 'timer')                              # no plan: hold
    assert isinstance(req, G.Request) and [o.stamp // MS for o in req.context] == [1000, 1100]
    assert req.plan.shape == (4, 8) and np.allclose(req.plan, [0.3, 0, 0, 0, 0, 0, 1, 0.25])
    assert (req.created_ns, req.frame_id, req.reason) == (1500 * MS, 'cam', 'timer')
    plan = G.TimedPlan(np.arange(16, dtype=np.float32).reshape(2, 8), received_ns=1000 * MS)
    req = g.request(1500 * MS, h, plan, 'plan')                               # fresh plan, extended to H
    assert np.array_equal(req.plan[:2], plan.plan) and np.array_equal(req.plan[3], plan.plan[1])
    old = gate(max_obs_age_s=5.0).request(3100 * MS, h, plan, 'plan')
    assert np.allclose(old.plan, [0.3, 0, 0, 0, 0, 0, 1, 0.25])               # plan 2.1 s old: ignored, hold
    assert gate(no_plan='skip').request(1500 * MS, h, None, 'timer') == G.Skip(G.NO_PLAN)
    assert g.still_fresh(req, 2500 * MS) and not g.still_fresh(req, 2501 * MS)


# -- diagnostics --------------------------------------------------------------------------------------------
def test_diagnostics_values_level_and_message():
    from rodyn_ros.serving.diagnostics import HealthInputs, Level, assemble
    from rodyn_ros.serving.stats import Latency, RateMeter

    rate = RateMeter(window_s=5.0)
    for t in range(10):
        rate.tick(100.0 + t * 0.1)
    lat, mlat = Latency(), Latency()

    def health(**kw):
        base = dict(now_ns=10_000 * MS, latest_stamp_ns=9_800 * MS, max_obs_age_s=1.0, rates={'color': rate},
                    latency=lat, mask_latency=mlat, rollouts=3, has_camera_info=True)
        return assemble(HealthInputs(**{**base, **kw}), now_mono=101.0)

    h = health()
    assert (h.level, h.message) == (Level.OK, 'predicting')
    assert h.values['rate color (Hz)'] == '2.0' and h.values['observation age (s)'] == '0.200'
    assert h.values['inference latency p50 (s)'] == 'n/a' and h.values['mask extraction p50 (s)'] == 'n/a'
    assert h.values['rollouts published'] == '3' and h.values['camera_info'] == 'ok'
    lat.add(0.2), lat.add(0.4), mlat.add(0.01)
    h = health(dropped={'stale observations': 2, 'not enough history': 1}, sync_dropped={'no depth within 20 ms': 4},
               bad={'color: bad message': 1}, clock_jumps=2)
    assert h.values['inference latency p50 (s)'] == '0.300' and h.values['mask extraction p50 (s)'] == '0.0100'
    assert h.values['requests dropped'] == '3' and h.values['dropped: stale observations'] == '2'
    assert h.values['sync dropped: no depth within 20 ms'] == '4' and h.values['bad input: color: bad message'] == '1'
    assert h.values['clock jumps'] == '2'
    h = health(latest_stamp_ns=None)
    assert (h.level, h.message, h.values['observation age (s)']) == (Level.ERROR, 'no synchronized input yet', 'none')
    assert (health(latest_stamp_ns=8_000 * MS).level, health(latest_stamp_ns=8_000 * MS).message) == (
        Level.WARN, 'inputs stale')
    h = health(has_camera_info=False, camera_info_topic='/r/camera_info')
    assert (h.level, h.message, h.values['camera_info']) == (Level.WARN, 'camera_info missing: /r/camera_info not '
                                                             'published', 'missing')
    assert int(Level.OK) == 0 and int(Level.WARN) == 1 and int(Level.ERROR) == 2   # DiagnosticStatus values


# -- input limits (issue 11, items 4 and 10) ----------------------------------------------------------------
def pose_msg(x=0.3, y=0.0, z=0.2, q=(0.0, 0.0, 0.0, 1.0)):
    return N(pose=N(position=N(x=x, y=y, z=z), orientation=N(x=q[0], y=q[1], z=q[2], w=q[3])))


def test_limits_reject_absurd_poses_and_normalize_near_unit_quaternions():
    from rodyn_ros.serving.limits import InputLimits, OutOfRange, check_gripper, check_pose

    lim = InputLimits()
    np.testing.assert_allclose(check_pose(pose_msg(), lim), [0.3, 0, 0.2, 0, 0, 0, 1])
    for bad in (pose_msg(x=1e300), pose_msg(z=-10.5), pose_msg(y=3e38)):
        with pytest.raises(OutOfRange, match=r'beyond the workspace bound of 10 m per axis \(max_position_m\)'):
            check_pose(bad, lim)
    assert check_pose(pose_msg(x=9.99), lim)[0] == pytest.approx(9.99)
    near = check_pose(pose_msg(q=(0.0, 0.0, 0.0, 1.005)), lim)                  # within quat_norm_tol: normalized
    assert np.linalg.norm(near[3:]) == pytest.approx(1.0, abs=1e-12)
    for q in ((0.0, 0.0, 0.0, 0.0), (1e300, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.05)):
        with pytest.raises(OutOfRange, match='norm'):
            check_pose(pose_msg(q=q), lim)
    with pytest.raises(MessageFormatError, match='non-finite'):
        check_pose(pose_msg(x=float('inf')), lim)
    assert check_gripper(999.0, lim) == 999.0
    for g in (1e300, -1001.0, float('nan')):
        with pytest.raises(OutOfRange, match='max_abs_gripper'):
            check_gripper(g, lim)
    custom = InputLimits(max_position_m=1.0)
    with pytest.raises(OutOfRange, match='bound of 1 m'):
        check_pose(pose_msg(x=1.5), custom)


def test_limits_reject_absurd_plans_and_normalize_their_quaternions():
    from rodyn_ros.serving.limits import InputLimits, OutOfRange, check_plan

    lim = InputLimits()
    good = hold_plan(np.array([0.3, 0, 0.2, 0, 0, 0, 1.002]), 0.5, 4)
    out = check_plan(good, lim)
    assert out.dtype == np.float32 and np.allclose(np.linalg.norm(out[:, 3:7], axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(out[:, :3], good[:, :3])
    np.testing.assert_allclose(out[:, 7], 0.5)
    huge = plan_from_array(N(data=[3e38] * 16, layout=N(dim=[N(size=2), N(size=8)])))   # finite in float32
    with pytest.raises(OutOfRange, match='plan position'):
        check_plan(huge, lim)
    bad_q = good.copy()
    bad_q[2, 3:7] = 3e38
    with pytest.raises(OutOfRange, match='plan orientation'):
        check_plan(bad_q, lim)
    bad_q[2, 3:7] = 0.0
    with pytest.raises(OutOfRange, match='not a unit quaternion'):
        check_plan(bad_q, lim)
    bad_g = good.copy()
    bad_g[1, 7] = 2000.0
    with pytest.raises(OutOfRange, match='plan gripper'):
        check_plan(bad_g, lim)


def test_limits_depth_outside_the_range_becomes_invalid():
    from rodyn_ros.serving.limits import InputLimits, clean_depth

    d = np.array([[0.0, 0.5, 19.9, 20.0], [20.01, 1e30, -0.1, np.nan], [np.inf, -np.inf, 3.0, 1.0]], np.float32)
    out, n = clean_depth(d, InputLimits())
    assert n == 5
    expect_nan = np.array([[0, 0, 0, 0], [1, 1, 1, 1], [1, 1, 0, 0]], bool)
    assert np.array_equal(np.isnan(out), expect_nan)
    assert np.array_equal(out[~expect_nan], d[~expect_nan])
    same, n = clean_depth(np.full((2, 2), 0.9, np.float32), InputLimits())
    assert n == 0 and (same == np.float32(0.9)).all()


def test_limits_future_stamps():
    from rodyn_ros.serving.limits import InputLimits, too_far_ahead

    lim, now = InputLimits(max_future_stamp_s=1.0), 1_000_000 * MS
    assert not too_far_ahead(now + 1000 * MS, now, lim) and too_far_ahead(now + 1001 * MS, now, lim)
    assert too_far_ahead(now + 3600 * 1000 * MS, now, lim) and not too_far_ahead(now - 3600 * 1000 * MS, now, lim)
    assert not too_far_ahead(now, 0, lim)                     # clock not running yet (sim time): no check


def test_event_window_counts_recent_events_only():
    from rodyn_ros.serving.stats import EventWindow

    w = EventWindow(window_s=10.0)
    w.add('a', 100.0), w.add('a', 105.0), w.add('b', 109.0)
    assert w.counts(now=109.5) == {'a': 2, 'b': 1}
    assert w.counts(now=112.0) == {'a': 1, 'b': 1} and w.counts(now=200.0) == {}


def test_diagnostics_warn_on_recent_bad_inputs_and_error_on_failing_rollouts():
    from rodyn_ros.serving.diagnostics import HealthInputs, Level, RolloutHealth, assemble
    from rodyn_ros.serving.stats import Latency

    def health(**kw):
        base = dict(now_ns=10_000 * MS, latest_stamp_ns=9_800 * MS, max_obs_age_s=1.0, rates={}, latency=Latency(),
                    mask_latency=Latency(), rollouts=3, has_camera_info=True)
        return assemble(HealthInputs(**{**base, **kw}), now_mono=101.0)

    h = health(bad={'ee_pose: out of range': 40}, recent_bad={})          # long ago: OK again
    assert (h.level, h.message) == (Level.OK, 'predicting') and h.values['rollouts failed'] == '0'
    h = health(bad={'ee_pose: out of range': 40, 'plan: out of range': 2},
               recent_bad={'ee_pose: out of range': 7, 'plan: out of range': 1}, window_s=10.0)
    assert h.level == Level.WARN
    assert h.message == 'bad inputs in the last 10 s: ee_pose: out of range x7, plan: out of range x1'
    assert h.values['bad inputs in the last 10 s'] == '8' and h.values['bad input: ee_pose: out of range'] == '40'
    f = RolloutHealth()
    f.fail(RuntimeError('probability tensor contains either `inf`, `nan` or element < 0'))
    f.fail(RuntimeError('probability tensor contains either `inf`, `nan` or element < 0'))
    h = health(failures=f, error_after_failures=3)
    assert h.level == Level.OK and h.values['rollouts failed in a row'] == '2'    # two in a row: not yet
    f.fail(RuntimeError('probability tensor contains either `inf`, `nan` or element < 0'))
    h = health(failures=f, error_after_failures=3, recent_bad={'x': 1})
    assert h.level == Level.ERROR and h.message.startswith('rollouts failing: the last 3 failed: RuntimeError: '
                                                           'probability tensor')
    assert h.values['rollouts failed'] == '3' and 'probability tensor' in h.values['last rollout error']
    f.ok()                                                                   # a published rollout: healthy again
    h = health(failures=f)
    assert h.level == Level.OK and h.values['rollouts failed'] == '3' and h.values['rollouts failed in a row'] == '0'
    stale = health(latest_stamp_ns=8_000 * MS, recent_bad={'x': 1})
    assert stale.message == 'inputs stale'                                   # staleness first


def test_published_depth_is_nan_exactly_where_the_validity_logit_says_invalid(tmp_path):
    """Issue 11: the tokenizer's validity logit (> 0, i.e. probability > 0.5, and depth > 0) decides which
    imagined depth pixels are valid. Through the real tiny model, PredictorCore and the 32FC1 message, the
    published depth is NaN exactly there: forced validity logits in a known pattern come out unchanged."""
    import torch
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header
    from tiny_models import write_tiny_checkpoints

    from msg_adapters import image_to_numpy, numpy_to_image
    from rodyn_ros.model.checkpoint_kinds import load_world_model
    from rodyn_ros.serving.masks import make_mask_source
    from rodyn_ros.serving.predictor_core import PredictorCore

    wm, _ = write_tiny_checkpoints(tmp_path)
    model = load_world_model(wm)
    tok = model.tokenizer
    real_decode = tok.decode_dynamics
    seen = []

    def decode(z_q, memory, outputs=None, shift=None, known_masks=None):   # the real decoder, then validity
        out = real_decode(z_q, memory, outputs=outputs, shift=shift, known_masks=known_masks)   # logits of a pattern
        d = out['depth'].clone()
        h, w = d.shape[-2:]
        yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing='ij')
        logit = torch.where((yy // 8 + xx // 8) % 2 == 0, 2.0, -2.0)
        logit[0, :5] = torch.tensor([0.0, 1e-3, -1e-3, 0.5, -0.5])   # 0 is invalid (threshold: logit > 0)
        d[:, :, 1] = logit
        d[:, :, 0] = 1.0                # standardized depth 1 -> 1.2 + 0.3 = 1.5 m: positive everywhere
        seen.append(logit)
        return {**out, 'depth': d}

    tok.decode_dynamics = decode
    core = PredictorCore(model, make_mask_source('none'), horizon=3, samples=2, seed=1)
    rng = np.random.default_rng(0)
    context = [Observation(j, rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                           np.where(rng.random((64, 64)) < 0.31, np.nan, 0.9).astype(np.float32),
                           np.array([0.3, 0, 0.2, 0, 0, 0, 1.0]), 0.01) for j in range(core.context_frames)]
    pred = core.predict(context, hold_plan(context[-1].ee_pose, 0.01, 3))
    invalid = (seen[0] <= 0).numpy()
    assert 0.3 < invalid.mean() < 0.7
    for s in range(2):
        for j in range(3):
            msg = numpy_to_image(pred.depth[s, j], '32FC1', Image, Header(frame_id='cam'))
            back = image_to_numpy(msg)
            assert back.dtype == np.float32 and np.array_equal(np.isnan(back), invalid), (s, j)
            np.testing.assert_allclose(back[~invalid], 1.5, rtol=1e-6)


def test_streamed_prediction_equals_one_call_and_hands_over_each_step(tmp_path):
    """stream_frames (issue 13): PredictorCore.predict(..., on_step=) runs the real tiny model one action at a
    time and hands every step's frames over in order; the frames, rewards and seed equal the one-call rollout's,
    so streaming changes when frames arrive, not what they show."""
    from tiny_models import write_tiny_checkpoints

    from rodyn_ros.model.checkpoint_kinds import load_world_model
    from rodyn_ros.serving.masks import make_mask_source
    from rodyn_ros.serving.plan import hold_plan
    from rodyn_ros.serving.predictor_core import PredictorCore

    wm, _ = write_tiny_checkpoints(tmp_path)
    model = load_world_model(wm)
    rng = np.random.default_rng(4)
    obs = [Observation(j, rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                       np.full((64, 64), 0.8, np.float32), np.array([0.3, 0.05 * j, 0.2, 0, 0, 0, 1.0]), 0.01)
           for j in range(model.context_frames)]
    plan = hold_plan(obs[-1].ee_pose, 0.01, 3)
    plan[:, 1] += np.arange(1, 4) * 0.02             # a moving plan: every step differs

    def core():
        return PredictorCore(model, make_mask_source('none'), horizon=3, samples=2, seed=7)

    whole = core().predict(obs, plan)
    steps = []
    streamed = core().predict(obs, plan, on_step=steps.append)
    assert [s.step for s in steps] == [0, 1, 2] and [s.stamp for s in steps] == whole.stamps
    assert all(a.latency_s <= b.latency_s for a, b in zip(steps, steps[1:]))
    assert steps[-1].latency_s <= streamed.latency_s
    for j, s in enumerate(steps):
        assert s.rgb.shape == (2, 64, 64, 3) and s.rgb.dtype == np.uint8 and s.mask.dtype == np.uint8
        # the same tokens: images and masks equal; depth to numerics' tolerance (without mask guidance the one
        # call decodes a window's frames in one batch, the stream one frame at a time: other GEMM shapes)
        assert np.array_equal(s.rgb, whole.rgb[:, j]) and np.array_equal(s.mask, whole.mask[:, j])
        np.testing.assert_allclose(s.depth, whole.depth[:, j], rtol=FLOAT_RTOL, atol=FLOAT_ATOL, equal_nan=True)
    assert_same_frames(*((r.rgb, r.depth, r.mask, r.reward) for r in (whole, streamed)))
    assert streamed.seed == whole.seed == 7


def test_stale_detail_names_the_streams_that_stopped_or_the_stamps_that_do_not_meet():
    """Issue 25 item 4: the stale warning says which stream is missing or late, that all stopped, or that
    everything arrives but the synchronizer finds no partners."""
    from rodyn_ros.serving.gating import stale_detail

    head = 'newest synchronized observation is 1.40 s old: no rollout'
    some = stale_detail(head, {'color': 0.02, 'depth': 0.03, 'ee_pose': 3.1, 'joint_state': None}, 1.0, {})
    assert some == (head + ': missing or late: ee_pose (last message 3.1 s ago), joint_state (never received)')
    every = stale_detail(head, {'color': 2.0, 'depth': 2.0}, 1.0, {})
    assert 'no input arrives (every stream stopped: color (last message 2.0 s ago)' in every
    sync = stale_detail(head, {'color': 0.02, 'joint_state': 0.01}, 1.0, {'no gripper within 50 ms': 7})
    assert sync.endswith('stamps do not match: frames dropped (no joint_state within 50 ms x7)'), sync
    assert 'stamped 1 s or more behind the node clock' in stale_detail(head, {'color': 0.02}, 1.0, {})


def test_too_small_frames_and_health_while_not_serving_and_under_a_plan_flood():
    from rodyn_ros.serving.diagnostics import HealthInputs, Level, assemble, state_health
    from rodyn_ros.serving.limits import too_small
    from rodyn_ros.serving.stats import Latency, RateMeter

    assert too_small((1, 1), 32) and too_small((640, 20), 32) and not too_small((80, 60), 32)
    loading = state_health('loading', 'inference process 12: loading the world model m', 3.2, {'color': RateMeter()})
    assert (loading.level, loading.message) == (Level.WARN, 'loading: inference process 12: loading the world model m')
    assert loading.values['state'] == 'loading' and loading.values['waiting for'].startswith('inference process')
    inactive = state_health('inactive', 'configured: model loaded, not serving', 9.0, {})
    assert inactive.level == Level.WARN and inactive.message.startswith('inactive: ')
    flood = assemble(HealthInputs(now_ns=10_000 * MS, latest_stamp_ns=9_900 * MS, max_obs_age_s=1.0, rates={},
                                  latency=Latency(), mask_latency=Latency(), rollouts=3, has_camera_info=True,
                                  overload='plan flood: 980 Hz on /rodyn/action_plan'))
    assert (flood.level, flood.message) == (Level.WARN, 'plan flood: 980 Hz on /rodyn/action_plan')
