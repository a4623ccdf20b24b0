"""The node's logic without DDS: synchronizer, context history, plans."""
from __future__ import annotations

from types import SimpleNamespace as N

import numpy as np
import pytest

from msg_adapters import MessageFormatError
from rodyn_ros.serving.history import ContextHistory, Observation
from rodyn_ros.serving.plan import fit_horizon, hold_plan, plan_from_array, plan_from_pose_array
from rodyn_ros.serving.synchronizer import ApproximateSync, StreamSpec

MS = 1_000_000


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
