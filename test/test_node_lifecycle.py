"""The predictor as a ROS user meets it (issue 25): topics and a 'loading' /diagnostics before the model is
loaded (the README's `ros2 topic echo` without a type), the managed (lifecycle) node driven through its real
lifecycle_msgs services, a plan flood coalesced and reported, frames too small or with a mismatched
camera_info refused. Real processes over DDS, with test_nodes' helpers."""
from __future__ import annotations

import importlib
import os
import re
import signal
import threading
import time

import numpy as np
import pytest
import test_nodes as T

FUTURE_DEPTH = '/rodyn/future_depth'


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
    return T.write_tiny_checkpoints(tmp_path_factory.mktemp('models'))


class Lines:
    """The output of a spawned node, read line by line while it runs."""

    def __init__(self, proc):
        self.lines: list[str] = []
        self.thread = threading.Thread(target=lambda: self.lines.extend(iter(proc.stdout.readline, '')),
                                       daemon=True)
        self.thread.start()

    def find(self, pattern: str) -> re.Match | None:
        for line in list(self.lines):
            m = re.search(pattern, line)
            if m:
                return m
        return None

    @property
    def text(self) -> str:
        return ''.join(self.lines)


def stop(proc, lines: Lines) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=30)
    except Exception:  # noqa: BLE001
        proc.kill()
        proc.wait()
    lines.thread.join(timeout=5)
    return proc.returncode, lines.text


def echo_without_type(col: T.Collector, topic: str, got: list) -> bool:
    """What `ros2 topic echo TOPIC` does without a type: look the type up in the graph (it gives up when the
    topic has no publisher yet), import it, subscribe. False when the type cannot be determined."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    types = dict(col.node.get_topic_names_and_types()).get(topic)
    pubs = col.node.get_publishers_info_by_topic(topic)
    if not types or not pubs:
        return False
    pkg, _, name = types[0].split('/')
    cls = getattr(importlib.import_module(f'{pkg}.msg'), name)
    col.node.create_subscription(cls, topic, got.append, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    return True


def test_topics_and_loading_diagnostics_exist_before_the_model_is_loaded(tiny):
    """The inference process is held stopped (SIGSTOP) while it loads: the node already publishes
    /rodyn/future_depth (its type is discoverable, so an untyped echo subscribes) and /diagnostics says
    'loading' at WARN with what it waits for. Let go, the same subscription receives imagined frames."""
    domain = T.next_domain()
    col = T.Collector(domain)
    pred = T.spawn(T.predictor_args(*tiny, '-p', 'mask_source:=none'), domain)
    lines = Lines(pred)
    player = None
    child = None
    got: list = []
    try:
        assert col.wait(lambda: lines.find(r'starting the inference process \(pid (\d+)') is not None, 120), \
            lines.text[-3000:]
        child = int(lines.find(r'starting the inference process \(pid (\d+)').group(1))
        os.kill(child, signal.SIGSTOP)
        assert col.wait(lambda: echo_without_type(col, FUTURE_DEPTH, got), 60), 'no publisher of ' + FUTURE_DEPTH
        assert col.wait(lambda: col.diagnostics().get('state') == 'loading', 30), col.diagnostics()
        diag = col.diagnostics()
        assert diag['_level'] == 1 and diag['_message'].startswith('loading: '), diag
        assert 'inference process' in diag['waiting for'], diag
        player = T.spawn(['rodyn_ros.nodes.player', str(T.SAMPLE_BAG), '--ros-args', '-p', 'loop:=true'], domain)
        os.kill(child, signal.SIGCONT)
        child = None
        assert col.wait(lambda: len(got) >= 4, 120), lines.text[-3000:]
        assert col.wait(col.serving, 10), col.diagnostics()
        assert got[0].encoding == '32FC1' and (got[0].width, got[0].height) == (64, 64)
    finally:
        if child is not None:
            os.kill(child, signal.SIGCONT)
        code, out = stop(pred, lines)
        if player is not None:
            T.stop(player)
        col.close()
    assert code == 0 and 'Traceback' not in out, out[-3000:]
    for step in ('starting the inference process', 'torch imported', 'world model loaded', 'ready in',
                 'first imagined frame published'):
        assert step in out, (step, out[-3000:])


def _call(col: T.Collector, client, request, lines: Lines, timeout: float = 120.0):
    assert client.wait_for_service(timeout_sec=60), client.srv_name
    future = client.call_async(request)
    assert col.wait(future.done, timeout), f'{client.srv_name}: no response in {timeout:g} s\n{lines.text[-3000:]}'
    return future.result()


def test_lifecycle_node_through_the_lifecycle_services(tiny):
    """lifecycle:=true, driven like `ros2 lifecycle set`: unconfigured (no outputs) -> configure (the model
    loads: outputs exist, nothing served) -> activate (frames) -> deactivate (no more frames, the inference
    process stays) -> activate (frames again, nothing reloaded) -> cleanup (the inference process exits) ->
    shutdown (finalized), then a clean Ctrl-C."""
    from lifecycle_msgs.msg import State, Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    from sensor_msgs.msg import Image

    domain = T.next_domain()
    col = T.Collector(domain)
    frames: list = []
    col.node.create_subscription(Image, FUTURE_DEPTH, frames.append, 100)
    pred = T.spawn(T.predictor_args(*tiny, '-p', 'lifecycle:=true', '-p', 'mask_source:=none'), domain)
    lines = Lines(pred)
    player = T.spawn(['rodyn_ros.nodes.player', str(T.SAMPLE_BAG), '--ros-args', '-p', 'loop:=true'], domain)
    get = col.node.create_client(GetState, '/rodyn_predictor/get_state')
    change = col.node.create_client(ChangeState, '/rodyn_predictor/change_state')

    def state() -> int:
        return _call(col, get, GetState.Request(), lines).current_state.id

    def transition(tid: int) -> None:
        assert _call(col, change, ChangeState.Request(transition=Transition(id=tid)), lines).success, lines.text[-3000:]

    def child_pid() -> int:
        return int(lines.find(r'starting the inference process \(pid (\d+)').group(1))

    try:
        assert state() == State.PRIMARY_STATE_UNCONFIGURED
        assert col.wait(lambda: col.diagnostics().get('state') == 'unconfigured', 30), col.diagnostics()
        assert not col.node.get_publishers_info_by_topic(FUTURE_DEPTH)
        transition(Transition.TRANSITION_CONFIGURE)
        assert state() == State.PRIMARY_STATE_INACTIVE
        assert col.wait(lambda: bool(col.node.get_publishers_info_by_topic(FUTURE_DEPTH)), 30)
        assert col.wait(lambda: col.diagnostics().get('state') == 'inactive', 30), col.diagnostics()
        assert not frames
        pid = child_pid()

        transition(Transition.TRANSITION_ACTIVATE)
        assert state() == State.PRIMARY_STATE_ACTIVE
        assert col.wait(lambda: len(frames) >= 4, 120), lines.text[-3000:]
        assert col.wait(col.serving, 30), col.diagnostics()

        transition(Transition.TRANSITION_DEACTIVATE)
        assert state() == State.PRIMARY_STATE_INACTIVE
        time.sleep(1.0)                     # frames already in flight when it was deactivated
        n = len(frames)
        assert col.wait(lambda: col.diagnostics().get('state') == 'inactive', 30), col.diagnostics()
        time.sleep(2.0)
        assert len(frames) == n, 'frames published while inactive'
        os.kill(pid, 0)                     # the model stayed loaded: its process is alive

        transition(Transition.TRANSITION_ACTIVATE)
        assert col.wait(lambda: len(frames) >= n + 4, 120), lines.text[-3000:]
        assert lines.text.count('world model loaded') == 1

        transition(Transition.TRANSITION_DEACTIVATE)
        transition(Transition.TRANSITION_CLEANUP)
        assert state() == State.PRIMARY_STATE_UNCONFIGURED

        def gone() -> bool:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return True
            return open(f'/proc/{pid}/stat').read().split(') ', 1)[1].startswith('Z')   # exited, not reaped
        assert col.wait(gone, 30), 'the inference process outlived cleanup'
        assert col.wait(lambda: not col.node.get_publishers_info_by_topic(FUTURE_DEPTH), 30)

        transition(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert state() == State.PRIMARY_STATE_FINALIZED
    finally:
        code, out = stop(pred, lines)
        T.stop(player)
        col.close()
    assert code == 0 and 'Traceback' not in out, out[-3000:]


def _publish_inputs(col: T.Collector, until, size=(64, 64), info_size=None, seconds: float = 120.0):
    """20 Hz colour + 16UC1 depth + camera_info + pose + gripper stamped now, until `until()` or timeout."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, Image, JointState
    from std_msgs.msg import Header

    from msg_adapters import Intrinsics, intrinsics_to_camera_info, make_header, numpy_to_image

    pubs = getattr(col, 'input_pubs', None)
    if pubs is None:
        pubs = col.input_pubs = {n: col.publisher(c, t) for n, c, t in (
            ('color', Image, '/camera/camera/color/image_raw'),
            ('depth', Image, '/camera/camera/aligned_depth_to_color/image_raw'),
            ('info', CameraInfo, T.CAMERA_INFO_IN), ('pose', PoseStamped, '/end_effector_pose'),
            ('joints', JointState, '/joint_states_host'))}
    w, h = size
    iw, ih = info_size or size
    rgb = np.random.default_rng(3).integers(0, 256, (h, w, 3), dtype=np.uint8)
    intr = Intrinsics(iw, ih, 50.0, 50.0, iw / 2 - 0.5, ih / 2 - 0.5)
    end = time.time() + seconds
    while time.time() < end and not until():
        t = time.time_ns()
        hdr = make_header(Header, Time, t, 'camera_color_optical_frame')
        pubs['color'].publish(numpy_to_image(rgb, 'rgb8', Image, hdr))
        pubs['depth'].publish(numpy_to_image(np.full((h, w), 900, np.uint16), '16UC1', Image, hdr))
        pubs['info'].publish(intrinsics_to_camera_info(intr, CameraInfo, hdr))
        base = make_header(Header, Time, t, 'base_link')
        p = PoseStamped(header=base)
        p.pose.position.x, p.pose.position.z, p.pose.orientation.w = 0.4, 0.3, 1.0
        pubs['pose'].publish(p)
        pubs['joints'].publish(JointState(header=base, name=['gripper'], position=[0.02]))
        time.sleep(0.05)
    return until()


def test_a_plan_flood_is_coalesced_and_reported(tiny):
    """Plans at several hundred Hz (max_plan_rate_hz 100): rollouts go on (the newest plan wins, no
    per-plan request is built) and /diagnostics is WARN 'plan flood' with the rate, not OK 'predicting'."""
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    domain = T.next_domain()
    col = T.Collector(domain)
    pred = T.spawn(T.predictor_args(*tiny, '-p', 'mask_source:=none', '-p', 'trigger:=plan'), domain)
    lines = Lines(pred)
    plans = col.node.create_publisher(Float32MultiArray, '/rodyn/action_plan', 10)
    plan = Float32MultiArray(data=[0.4, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0, 0.02] * 4)
    plan.layout.dim = [MultiArrayDimension(size=4, stride=32), MultiArrayDimension(size=8, stride=8)]
    flooding = threading.Event()

    def flood() -> None:
        while flooding.is_set():
            plans.publish(plan)
            time.sleep(0.001)
    thread = threading.Thread(target=flood, daemon=True)
    try:
        assert col.wait(col.serving, 120), lines.text[-3000:]
        flooding.set()
        thread.start()
        start = len(col.msgs['/rodyn/rollout_info'])

        def reported() -> bool:
            d = col.diagnostics()
            return (d.get('_level') == 1 and d.get('_message', '').startswith('plan flood: ')
                    and len(col.msgs['/rodyn/rollout_info']) >= start + 5)
        ok = _publish_inputs(col, reported)
        diag = col.diagnostics()
        assert ok, (diag, lines.text[-3000:])
        hz = float(re.match(r'plan flood: (\d+) Hz', diag['_message']).group(1))
        assert hz > 100, diag
        assert int(diag['dropped: coalesced (a newer request replaced it)']) > 0, diag
    finally:
        flooding.clear()
        code, out = stop(pred, lines)
        col.close()
    assert code == 0 and 'Traceback' not in out, out[-3000:]


def test_frames_smaller_than_the_model_input_and_a_mismatched_camera_info_are_refused(tiny):
    """1x1 colour + depth (+ a 1x1 camera_info; min_frame_size 32): refused and counted, no rollout,
    /diagnostics not OK. Then
    80x60 frames with a 640x480 camera_info: the frames are served, the camera_info refused (counted,
    'camera_info missing')."""
    domain = T.next_domain()
    col = T.Collector(domain)
    pred = T.spawn(T.predictor_args(*tiny, '-p', 'mask_source:=none'), domain)
    lines = Lines(pred)
    small = {'bad input: color: too small', 'bad input: depth: too small', 'bad input: camera_info: too small'}
    try:
        assert col.wait(col.serving, 120), lines.text[-3000:]
        assert _publish_inputs(col, lambda: small <= set(col.diagnostics()), size=(1, 1), seconds=60), \
            col.diagnostics()
        diag = col.diagnostics()
        assert diag['rollouts published'] == '0' and diag['_level'] != 0, diag
        assert not col.msgs['/rodyn/rollout_info']

        def served_without_info() -> bool:
            d = col.diagnostics()
            return ('bad input: camera_info: does not match the image' in d and int(d['rollouts published']) >= 1
                    and d['camera_info'] == 'missing')
        assert _publish_inputs(col, served_without_info, size=(80, 60), info_size=(640, 480)), col.diagnostics()
        assert not col.msgs['/rodyn/camera_info']     # no intrinsics published from a mismatched camera_info
    finally:
        code, out = stop(pred, lines)
        col.close()
    assert code == 0 and 'Traceback' not in out, out[-3000:]
    assert 'color frame of 1x1 is too small for the model input 64x64' in out, out[-3000:]
    assert 'camera_info is 640x480 but the colour frames are 80x60: refused' in out, out[-3000:]
