"""The predictor node with the issue-13 speed options on: decode_on_demand (raw Images kept in the history, only the
frames a request uses decoded, in the worker) and compiled_decode (the compiled decode step, warmed up at start),
and decode_passes (parallel decoding of a frame's tokens). Reuses test_nodes' end-to-end checks with those
parameters added. Cost: ~1 min (the compile of the tiny model's decode step at node start is most of it)."""
from __future__ import annotations

import numpy as np
import pytest
import test_nodes as T
from numerics import assert_same_frames, torch_threads


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
    return T.write_tiny_checkpoints(tmp_path_factory.mktemp('models'))


def with_params(monkeypatch, *params: str) -> None:
    orig = T.predictor_args
    extra = [x for p in params for x in ('-p', p)]
    monkeypatch.setattr(T, 'predictor_args', lambda wm, mask, *more: orig(wm, mask, *extra, *more))


def test_published_values_equal_an_in_process_prediction_decoding_on_demand(tiny, monkeypatch):
    """Same values as the decode-every-frame node: the lazily decoded context is the same context."""
    with_params(monkeypatch, 'decode_on_demand:=true')
    T.test_published_values_equal_an_in_process_prediction(tiny, stream=True)


def test_reliable_camera_qos_receives_the_camera_and_publishes_the_same_values(tiny, monkeypatch):
    """camera_qos:=reliable: the colour / depth / camera_info subscriptions are reliable (this test's publishers
    are), so frames flow and the published values equal the in-process prediction."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    with_params(monkeypatch, 'camera_qos:=reliable')
    monkeypatch.setattr(T.Collector, 'publisher', lambda self, cls, topic: self.node.create_publisher(
        cls, topic, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)))
    T.test_published_values_equal_an_in_process_prediction(tiny, stream=True)


def test_reliable_camera_qos_warns_about_a_best_effort_camera(tiny):
    """A reliable subscription gets nothing from a best-effort publisher: the node's log says so (rclpy's
    incompatible-QoS warning names the topic and the policy) instead of silently never predicting."""
    from child_process import interrupt_after
    from sensor_msgs.msg import Image

    domain = T.next_domain()
    col = T.Collector(domain)
    pred = T.spawn(T.predictor_args(*tiny, '-p', 'camera_qos:=reliable', '-p', 'mask_source:=none'), domain)
    try:
        col.publisher(Image, '/camera/camera/color/image_raw')    # sensor-data QoS: best effort
        # until the node's log says so (discovery can take seconds on a loaded machine), then Ctrl-C
        out = interrupt_after(pred, 'incompatible QoS', 0.0)
        code = pred.returncode
    finally:
        if pred.poll() is None:
            T.stop(pred)
        col.close()
    assert code == 0 and 'Traceback' not in out, out[-3000:]
    assert 'incompatible QoS' in out and '/camera/camera/color/image_raw' in out, out[-3000:]


def test_auto_camera_qos_follows_the_publishers(tiny, monkeypatch):
    """camera_qos auto (the default): reliable subscriptions while every camera publisher is reliable (no frame
    lost in transport), best effort again as soon as a best-effort publisher joins (a reliable subscription
    would get nothing from it); /diagnostics and the log say which, and frames flow throughout."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    domain = T.next_domain()
    col = T.Collector(domain)
    pred = T.spawn(T.predictor_args(*tiny, '-p', 'mask_source:=none'), domain)
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    qos = lambda: col.diagnostics().get('camera QoS', '')  # noqa: E731
    try:
        assert col.wait(col.serving, 120), T.stop(pred)[1][-3000:]
        assert qos() == 'color best effort, depth best effort, camera_info best effort (auto)'
        pubs = [col.node.create_publisher(cls, topic, reliable) for cls, topic in (
            (Image, '/camera/camera/color/image_raw'), (Image, '/camera/camera/aligned_depth_to_color/image_raw'),
            (CameraInfo, T.CAMERA_INFO_IN))]
        assert col.wait(lambda: qos() == 'color reliable, depth reliable, camera_info reliable (auto)', 30), qos()
        col.publisher(Image, '/camera/camera/color/image_raw')    # a second colour publisher, best effort
        assert col.wait(lambda: qos().startswith('color best effort, depth reliable'), 30), qos()
        assert pubs
    finally:
        code, out = T.stop(pred)
        col.close()
    assert code == 0 and 'Traceback' not in out, out[-3000:]
    assert 'camera_qos auto: /camera/camera/color/image_raw has 1 publisher(s), all reliable: subscribing ' \
        'reliable' in out, out[-3000:]
    assert 'has 2 publisher(s), some best effort: subscribing best effort' in out, out[-3000:]
    assert 'incompatible QoS' not in out, out[-3000:]


def test_auto_camera_qos_publishes_the_same_values_from_a_reliable_camera(tiny, monkeypatch):
    """With reliable camera publishers, auto switches to reliable subscriptions and the node's frames still
    equal the in-process prediction."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    monkeypatch.setattr(T.Collector, 'publisher', lambda self, cls, topic: self.node.create_publisher(
        cls, topic, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)))
    T.test_published_values_equal_an_in_process_prediction(tiny, stream=True)


def test_bad_inputs_are_reported_decoding_on_demand(tiny, monkeypatch):
    with_params(monkeypatch, 'decode_on_demand:=true')
    T.test_bad_inputs_are_reported_and_never_crash(tiny)


def test_compiled_decode_warms_up_at_start_and_publishes(tiny):
    """compiled_decode:=true: the step compiles in start-up (the ready line says so), then rollouts flow."""
    import time

    domain = T.next_domain()
    col = T.Collector(domain)
    pred = T.spawn(T.predictor_args(*tiny, '-p', 'compiled_decode:=true', '-p', 'mask_source:=none'), domain)
    try:
        assert col.wait(col.serving, 180), T.stop(pred)[1][-3000:]
    finally:
        time.sleep(0.5)
        code, out = T.stop(pred)
        col.close()
    assert code == 0 and 'Traceback' not in out, out[-3000:]
    assert 'compiled decode step' in out, out[-3000:]


def test_decode_passes_publishes_what_a_parallel_core_predicts(tmp_path_factory, monkeypatch):
    """decode_passes:=2 on a checkpoint trained with parallel_decoding: the node's frames equal PredictorCore's
    with passes=2 on the same inputs (the parameter reaches the rollout)."""
    from rodyn_ros.serving import predictor_core

    par = T.write_tiny_checkpoints(tmp_path_factory.mktemp('parallel'), parallel_decoding=True)
    with_params(monkeypatch, 'decode_passes:=2')
    monkeypatch.setattr(predictor_core, 'PredictorCore', _with_passes(predictor_core.PredictorCore, 2))
    T.test_published_values_equal_an_in_process_prediction(par, stream=True)


def _with_passes(cls, passes):
    class WithPasses(cls):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **{**kwargs, 'passes': passes})
    return WithPasses


def test_decode_passes_needs_a_parallel_checkpoint(tiny):
    domain = T.next_domain()
    code, out = T.stop_after(T.spawn(T.predictor_args(*tiny, '-p', 'decode_passes:=4'), domain))
    assert code == 2 and 'Traceback' not in out, out[-3000:]
    assert 'decode_passes=4 needs a checkpoint trained with parallel_decoding' in out, out[-3000:]


def test_auto_decode_passes_follows_the_checkpoint():
    """decode_passes -1 (the default): 2 passes on a parallel-decoding checkpoint, token by token otherwise;
    0 forces token by token."""
    from rodyn_ros.serving import compat
    from rodyn_ros.serving.params import PredictorParams

    facts = lambda par: compat.ModelFacts('m', 64, 8, 2, {'rate_hz': 20.0}, par, 16)  # noqa: E731
    auto, off, four = (PredictorParams(decode_passes=v) for v in (-1, 0, 4))
    assert PredictorParams().decode_passes == -1
    assert compat.decode_passes(auto, facts(True)) == compat.AUTO_PASSES
    assert compat.decode_passes(auto, facts(False)) is None
    assert compat.decode_passes(off, facts(True)) is None
    assert compat.decode_passes(four, facts(True)) == 4


def test_published_values_equal_an_in_process_prediction_from_the_worker_thread(tiny, monkeypatch):
    """inference_process:=false: the rollout runs in the node's worker thread instead of its child process (the
    default, which test_nodes.py covers) and the published frames are the same."""
    with_params(monkeypatch, 'inference_process:=false')
    T.test_published_values_equal_an_in_process_prediction(tiny, stream=True)


def test_inference_process_serves_restarts_after_it_dies_and_reports_start_failures(tiny):
    """ProcessRunner: the same frames as LocalRunner for a seed (one call and streamed), a killed or hung child
    is reported by the call it breaks and replaced by the next call, a bad checkpoint is a start-up error, and
    close() leaves no process behind."""
    import os
    import signal

    from rodyn_ros.model.checkpoint_kinds import load_world_model
    from rodyn_ros.serving.inference_process import InferenceProcessError, ProcessRunner, RunnerSpec
    from rodyn_ros.serving.predictor_core import LocalRunner

    wm = str(tiny[0])
    rng = np.random.default_rng(0)
    ctx = {'rgb': rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8), 'depth': np.full((2, 64, 64), 0.9, np.float32),
           'robot_mask': np.zeros((2, 64, 64), np.float32), 'robot_mask_valid': np.ones(2, bool),
           'ee_pose': np.tile(np.array([0.4, 0, 0.3, 0, 0, 0, 1], np.float32), (2, 1)),
           'gripper': np.zeros(2, np.float32)}
    plan = np.tile(np.array([0.4, 0, 0.3, 0, 0, 0, 1, 0], np.float32), (3, 1))
    spec = RunnerSpec(wm, samples=2, top_k=10)
    with torch_threads(spec.torch_threads):        # the child's thread count: the same GEMM blocking as there
        want = LocalRunner(load_world_model(wm), samples=2, top_k=10).run(ctx, plan, seed=4)
    runner = ProcessRunner(spec)
    try:
        assert_same_frames(want, runner.run(ctx, plan, seed=4))   # tokens exactly, floats to numerics' tolerance
        steps = []
        streamed = runner.run(ctx, plan, seed=4, on_step=lambda j, *frames: steps.append((j, frames)))
        assert [j for j, _ in steps] == [0, 1, 2]
        assert np.array_equal(streamed[0], want[0]) and np.array_equal(steps[1][1][0], want[0][:, 1])
        first = runner.info['pid']
        send = runner.conn.send
        runner.conn.send = lambda m: (send(m), os.kill(first, signal.SIGKILL))   # dies during the rollout
        with pytest.raises(InferenceProcessError, match='exited'):
            runner.run(ctx, plan, seed=4)
        again = runner.run(ctx, plan, seed=4)          # a fresh child, the same frames
        assert runner.restarts == 1 and runner.info['pid'] != first and np.array_equal(again[0], want[0])
        second = runner.info['pid']
        os.kill(second, signal.SIGKILL)                 # dies between rollouts: the next one is served by a new one
        runner.proc.join(10.0)
        assert np.array_equal(runner.run(ctx, plan, seed=4)[0], want[0]) and runner.restarts == 2
        runner.rollout_timeout_s = 2.0
        os.kill(runner.info['pid'], signal.SIGSTOP)     # hung, not dead
        with pytest.raises(InferenceProcessError, match='sent nothing for 2 s'):
            runner.run(ctx, plan, seed=4)
        runner.rollout_timeout_s = 120.0                # a cold child on a loaded machine may take more than 2 s
        assert np.array_equal(runner.run(ctx, plan, seed=4)[0], want[0]) and runner.restarts == 3
        child = runner.proc
    finally:
        runner.close()
    assert not child.is_alive()
    with pytest.raises(InferenceProcessError, match='failed to start: CheckpointError'):
        ProcessRunner(RunnerSpec(str(tiny[1])))      # a mask net is not a world model


def test_inference_process_ends_quietly_when_the_node_stops_while_it_loads(tiny, capfd):
    """Ctrl-C before the first rollout (the node serves topics while the model loads): the node closes its
    pipe end while the child is still starting; the child's next message then has nowhere to go, and it
    exits 0 without a BrokenPipeError traceback in the node's log (its stderr is the node's)."""
    import multiprocessing as mp
    from dataclasses import asdict

    from rodyn_ros.serving.inference_process import RunnerSpec, _child_main

    ctx = mp.get_context('spawn')
    ours, theirs = ctx.Pipe(duplex=True)
    proc = ctx.Process(target=_child_main, args=(theirs,), name='rodyn-inference', daemon=True)
    proc.start()
    theirs.close()
    ours.send(('spec', asdict(RunnerSpec(str(tiny[0])))))   # read by the child after the pipe is closed
    ours.close()
    proc.join(120)
    assert proc.exitcode == 0, capfd.readouterr().err[-3000:]
    assert 'Traceback' not in capfd.readouterr().err
