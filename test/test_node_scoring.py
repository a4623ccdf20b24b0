"""Plan scoring in the predictor over real DDS: K candidate plans on /rodyn/candidate_plans ([K, H, 8]) are
answered on /rodyn/plan_scores ([K, 2]: predicted return and its spread over samples) with the request id
echoed, equal to an in-process WorldModel.score of the same context and seed; bad requests (NaN, wrong shape,
K beyond max_candidates) are refused with a counted reason; a flood is coalesced, never queued."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from numerics import torch_threads
from test_nodes import Collector, next_domain, predictor_args, spawn, stop
from tiny_models import write_tiny_checkpoints

K, H = 5, 4
REPO = Path(__file__).resolve().parents[1]


def publishing(frame) -> tuple[threading.Event, threading.Thread]:
    """Fresh frames (and poses) in the background while the example client runs, so the node has a context
    and the client an EE pose; set the event to stop them."""
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            frame(time.time_ns())
            time.sleep(0.05)
    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    return stop, thread


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
    return write_tiny_checkpoints(tmp_path_factory.mktemp('models'))


def candidates(k: int, h: int, label: str, nan: bool = False):
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    rng = np.random.default_rng(k)
    plans = np.zeros((k, h, 8), np.float32)
    plans[:, :, :3] = 0.1 * rng.standard_normal((k, 1, 3)) * np.arange(1, h + 1)[None, :, None] / h
    plans[:, :, 6] = 1.0
    plans[:, :, 7] = 0.5
    if nan:
        plans[0, 0, 0] = np.nan
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=k, stride=h * 8 * k),
                      MultiArrayDimension(label='frames', size=h, stride=h * 8),
                      MultiArrayDimension(label='action', size=8, stride=8)]
    msg.data = plans.ravel().tolist()
    return msg, plans


def test_candidate_plans_are_scored_refused_and_coalesced(tiny):
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, JointState
    from std_msgs.msg import Float32MultiArray, Header

    from msg_adapters import make_header, numpy_to_image

    domain = next_domain()
    col = Collector(domain)
    scores = []
    col.node.create_subscription(Float32MultiArray, '/rodyn/plan_scores', scores.append,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    # trigger plan and no plan topic: every rollout_info is an answer to candidates; no inference process, so
    # the in-process reference below sees the same model and thread count
    pred = spawn(predictor_args(*tiny, '-p', 'mask_source:=none', '-p', 'trigger:=plan', '-p', 'max_candidates:=8',
                                '-p', 'inference_process:=false', '-p', 'torch_threads:=1',
                                '-p', 'max_obs_age_s:=5.0'), domain)
    color = col.publisher(Image, '/camera/camera/color/image_raw')
    depth = col.publisher(Image, '/camera/camera/aligned_depth_to_color/image_raw')
    pose = col.publisher(PoseStamped, '/end_effector_pose')
    joints = col.publisher(JointState, '/joint_states_host')
    cands = col.node.create_publisher(Float32MultiArray, '/rodyn/candidate_plans', 100)
    rng = np.random.default_rng(0)
    frames = []

    def frame(t_ns: int) -> None:
        h = make_header(Header, Time, t_ns, 'camera_color_optical_frame')
        rgb = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
        frames.append((t_ns, rgb))
        color.publish(numpy_to_image(rgb, 'rgb8', Image, h))
        depth.publish(numpy_to_image(np.full((64, 64), 900, np.uint16), '16UC1', Image, h))
        p = PoseStamped(header=make_header(Header, Time, t_ns, 'base_link'))
        p.pose.orientation.w = 1.0
        pose.publish(p)
        joints.publish(JointState(header=make_header(Header, Time, t_ns, ''), name=['gripper'], position=[0.5]))

    def answers() -> list[dict]:
        return [i for i in (json.loads(m.data) for m in col.msgs['/rodyn/rollout_info']) if i['kind'] == 'plan_scores']

    try:
        assert col.wait(col.serving, 120), stop(pred)[1][-3000:]
        assert col.wait(lambda: all(p.get_subscription_count() > 0 for p in (color, depth, pose, joints, cands)), 20)
        t0 = time.time_ns()
        for i in range(6):                       # a still history: the context is these frames, however late
            frame(t0 + i * 50_000_000)
            time.sleep(0.05)
        time.sleep(0.5)
        msg, plans = candidates(K, H, 'req-1')
        end = time.time() + 60
        while time.time() < end and not answers():
            cands.publish(msg)
            col.wait(lambda: bool(answers()), 2)
        got = answers()
        assert got, stop(pred)[1][-3000:]
        a = got[0]
        assert a['request'] == 'req-1' and a['candidates'] == K and a['horizon'] == H and a['samples'] == 2
        arr = next(s for s in scores if s.layout.dim[0].label == 'req-1')
        assert [d.size for d in arr.layout.dim] == [K, 2]
        table = np.asarray(arr.data, np.float32).reshape(K, 2)
        np.testing.assert_allclose(table[:, 0], a['returns'], atol=1e-4)
        assert a['best'] == int(np.argmax(table[:, 0])) and (table[:, 1] >= 0).all()
        # the same numbers in process: WorldModel.score on the context the node used, with its seed
        from rodyn_ros.model.checkpoint_kinds import load_world_model
        from rodyn_ros.serving.predictor_core import LocalRunner

        model = load_world_model(str(tiny[0]), 'cpu')
        base = a['base_stamp_ns']
        by_stamp = dict(frames)
        ctx_stamps = [base - 50_000_000, base]           # T0 = 2 at the model's 20 Hz
        ctx = {'rgb': np.stack([by_stamp[s] for s in ctx_stamps]), 'depth': np.full((2, 64, 64), 0.9, np.float32),
               'ee_pose': np.tile(np.array([0, 0, 0, 0, 0, 0, 1], np.float32), (2, 1)),
               'gripper': np.full(2, 0.5, np.float32), 'robot_mask': np.zeros((2, 64, 64), np.uint8),
               'robot_mask_valid': np.zeros(2, bool)}
        with torch_threads(1):                           # the node's thread count: the same float sums
            ref = LocalRunner(model, samples=2, temperature=1.0, top_k=100).score(ctx, plans, a['seed']).sum(-1)
        np.testing.assert_allclose(table[:, 0], ref.mean(1), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(table[:, 1], ref.std(1), rtol=1e-3, atol=1e-4)
        # refusals, each counted under its reason
        for bad, _ in (candidates(2, H, 'nan', nan=True), candidates(9, H, 'many'), candidates(2, 9, 'long')):
            cands.publish(bad)
        wrong = Float32MultiArray(data=[0.0] * 16)       # no layout
        cands.publish(wrong)
        keys = {'bad input: candidate_plans: non-finite values', 'bad input: candidate_plans: too many candidates',
                'bad input: candidate_plans: horizon out of range', 'bad input: candidate_plans: wrong shape'}
        assert col.wait(lambda: keys <= set(col.diagnostics()), 20), col.diagnostics()
        # a flood: 100 requests at once are coalesced into a few answers, never queued
        before = len(answers())
        for i in range(100):
            cands.publish(candidates(K, H, f'flood-{i}')[0])
        time.sleep(1.0)
        for _ in range(4):
            frame(time.time_ns())
        col.wait(lambda: any(x['request'] == 'flood-99' for x in answers()), 30)
        served = len(answers()) - before
        assert 1 <= served < 50, served
        assert any(x['request'] == 'flood-99' for x in answers())        # the newest one wins
        # the documented example client, as a user runs it against the live node
        stop_frames, thread = publishing(frame)
        try:
            client = subprocess.run([sys.executable, str(REPO / 'examples' / 'score_plans.py'), '--k', '4',
                                     '--horizon', '4', '--timeout', '60'], env={**os.environ, 'ROS_DOMAIN_ID': domain},
                                    capture_output=True, text=True, timeout=120)
        finally:
            stop_frames.set()
            thread.join()
        assert client.returncode == 0, (client.stdout, client.stderr)
        assert client.stdout.count('predicted return') == 4 and 'best: plan' in client.stdout
        d = col.diagnostics()
        coalesced = int(d.get('dropped: candidate plans coalesced (a newer request replaced them)', 0))
        assert coalesced >= 1 and served + coalesced <= 100, d    # the rest: beyond the subscription's depth 10
        assert pred.poll() is None
    finally:
        code, out = stop(pred)
        col.close()
    assert code == 0, out[-3000:]
    assert 'Traceback' not in out
