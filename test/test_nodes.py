"""The predictor and player as real processes over Fast DDS (localhost, a domain id per test), observed by a
real rclpy subscriber: outputs, stamps, encodings, bad inputs, clean shutdown, start-up checks."""
from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from numerics import FLOAT_ATOL, FLOAT_RTOL, torch_threads
from sample_paths import SAMPLE_BAG, SAMPLE_DATASET
from tiny_models import write_tiny_checkpoints

REPO = Path(__file__).resolve().parents[1]
CAMERA_INFO_IN = '/camera/camera/color/camera_info'
_domain = [int(os.environ.get('ROS_DOMAIN_ID', '0')) % 50 + 100]


def next_domain() -> str:
    _domain[0] += 1
    return str(_domain[0])


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
    return write_tiny_checkpoints(tmp_path_factory.mktemp('models'))


def spawn(args: list[str], domain: str) -> subprocess.Popen:
    env = {**os.environ, 'ROS_DOMAIN_ID': domain, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'PYTHONPATH': str(REPO), 'OMP_NUM_THREADS': '1', 'PYTHONUNBUFFERED': '1'}
    return subprocess.Popen([sys.executable, '-m', *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def predictor_args(wm, mask, *extra: str) -> list[str]:
    return ['rodyn_ros.nodes.predictor', '--ros-args', '-p', f'checkpoint:={wm}', '-p', f'mask_checkpoint:={mask}',
            '-p', 'horizon:=4', '-p', 'samples:=2', '-p', 'rate_hz:=4.0', '-p', 'diagnostics_period_s:=0.5', *extra]


class Collector:
    """A real rclpy node in this process recording what the predictor publishes."""

    def __init__(self, domain: str):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import String

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=int(domain))
        self.node = rclpy.create_node('collector', context=self.ctx)
        self.msgs: dict[str, list] = defaultdict(list)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        for topic, cls in (('/rodyn/future_image', Image), ('/rodyn/future_depth', Image),
                           ('/rodyn/future_mask', Image), ('/rodyn/camera_info', CameraInfo),
                           ('/rodyn/rollout_info', String), ('/diagnostics', DiagnosticArray),
                           ('/rodyn/future_uncertainty', Image),
                           (CAMERA_INFO_IN, CameraInfo)):
            self.node.create_subscription(cls, topic, lambda m, t=topic: self.msgs[t].append(m), qos)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.running = True
        self.thread.start()

    def _spin(self):
        while self.running:
            self.executor.spin_once(timeout_sec=0.05)

    def publisher(self, cls, topic: str):
        from rclpy.qos import qos_profile_sensor_data
        return self.node.create_publisher(cls, topic, qos_profile_sensor_data)

    def wait(self, pred, timeout: float) -> bool:
        end = time.time() + timeout
        while time.time() < end:
            if pred():
                return True
            time.sleep(0.05)
        return False

    def diagnostics(self) -> dict[str, str]:
        for arr in reversed(self.msgs['/diagnostics']):
            for st in arr.status:
                if st.name == 'rodyn_predictor':
                    return {kv.key: kv.value for kv in st.values} | {'_level': int.from_bytes(st.level, 'little')
                                                                      if isinstance(st.level, bytes) else st.level,
                                                                      '_message': st.message}
        return {}

    def serving(self) -> bool:
        """The predictor has loaded its model and serves (its /diagnostics no longer say 'loading')."""
        d = self.diagnostics()
        return bool(d) and d.get('state') == 'active'

    def close(self):
        self.running = False
        self.thread.join(timeout=2)
        self.node.destroy_node()
        self.ctx.try_shutdown()


def stop(proc: subprocess.Popen) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out


def test_player_to_predictor_to_subscriber(tiny):
    """The sample bag (RealSense + A1 topics, 320x240 @ 40 Hz) through player and predictor: every rollout
    arrives as H frames per sample with the right encodings, size, stamps and camera_info."""
    domain = next_domain()
    col = Collector(domain)
    pred = spawn(predictor_args(*tiny), domain)
    player = None
    try:
        assert col.wait(lambda: bool(col.diagnostics()), 60), stop(pred)[1][-3000:]   # the predictor is up
        player = spawn(['rodyn_ros.nodes.player', str(SAMPLE_BAG), '--ros-args', '-p', 'loop:=true', '-p',
                        'start_delay_s:=0.5'], domain)
        # and until the 1.3 s bag has looped twice (53 camera_info per play): no stale warning at a restart
        ok = col.wait(lambda: len(col.msgs['/rodyn/rollout_info']) >= 2 and
                      len(col.msgs['/rodyn/future_image']) >= 16 and len(col.msgs[CAMERA_INFO_IN]) >= 3 * 53, 90)
        assert ok, stop(pred)[1][-3000:]
        stamp = lambda m: m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # noqa: E731

        def settled() -> bool:   # what the checks below read has arrived (instead of a fixed sleep)
            infos = [json.loads(m.data) for m in col.msgs['/rodyn/rollout_info']]
            at = {stamp(m) for m in col.msgs['/rodyn/camera_info']}
            return (sum(stamp(m) in infos[0]['stamps_ns'] for m in col.msgs['/rodyn/future_image']) >= 8
                    and all(col.msgs[t] for t in ('/rodyn/future_depth', '/rodyn/future_mask'))
                    and any(all(t in at for t in i['stamps_ns']) for i in infos)
                    and int(col.diagnostics().get('rollouts published', 0)) >= 2)
        assert col.wait(settled, 30), stop(pred)[1][-3000:]
        infos = [json.loads(m.data) for m in col.msgs['/rodyn/rollout_info']]
        first = infos[0]
        assert first['samples'] == 2 and first['horizon'] == 4 and first['frame_dt_s'] == pytest.approx(0.05)
        assert all(s - first['base_stamp_ns'] == round((j + 1) * 0.05e9) for j, s in enumerate(first['stamps_ns']))
        imgs = [m for m in col.msgs['/rodyn/future_image'] if stamp(m) in first['stamps_ns']]
        assert first['streamed'] and first['order'].startswith('step-major')   # stream_frames: true (default)
        assert [stamp(m) for m in imgs[:8]] == [s for s in first['stamps_ns'] for _ in range(2)]
        for topic, enc in (('/rodyn/future_image', 'rgb8'), ('/rodyn/future_depth', '32FC1'),
                           ('/rodyn/future_mask', 'mono8')):
            m = col.msgs[topic][0]
            assert (m.encoding, m.width, m.height, m.header.frame_id) == (enc, 64, 64, 'camera_color_optical_frame')
        d = col.msgs['/rodyn/future_depth'][0]
        depth = np.frombuffer(bytes(d.data), np.float32).reshape(64, 64)
        assert np.isfinite(depth).any()
        info = col.msgs['/rodyn/camera_info'][0]
        assert (info.width, info.height) == (64, 64) and info.k[0] > 0
        src = col.msgs[CAMERA_INFO_IN][0]               # 320x240: centre crop 240x240 at x0 = 40, then x 64/240
        assert (src.width, src.height) == (320, 240)
        s = 64 / 240
        np.testing.assert_allclose([info.k[0], info.k[4], info.k[2], info.k[5]],
                                   [src.k[0] * s, src.k[4] * s, (src.k[2] - 40 + 0.5) * s - 0.5,
                                    (src.k[5] + 0.5) * s - 0.5], rtol=1e-9)
        infos_at = [stamp(m) for m in col.msgs['/rodyn/camera_info']]
        # one per step, stamped like the frames (a rollout made before the first camera_info arrived has none)
        assert any(all(t in infos_at for t in i['stamps_ns']) for i in infos)
        diag = col.diagnostics()
        assert int(diag['rollouts published']) >= 2 and diag['inference latency p50 (s)'] != 'n/a'
        assert diag['camera_info'] == 'ok' and float(diag['rate color (Hz)']) > 0
    finally:
        code, out = stop(pred)     # before the player: the inputs stopping would be stale (and said so)
        if player is not None:
            stop(player)
        col.close()
    assert code == 0 and 'Traceback' not in out, out[-3000:]
    assert 'synchronized observation is' not in out, out[-3000:]      # issue 25: the loop restart is not stale


def test_bad_inputs_are_reported_and_never_crash(tiny):
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import Image, JointState

    from msg_adapters import make_header, numpy_to_image

    domain = next_domain()
    col = Collector(domain)
    pred = spawn(predictor_args(*tiny, '-p', 'mask_source:=none', '-p', 'max_obs_age_s:=0.5'), domain)
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header
    color = col.publisher(Image, '/camera/camera/color/image_raw')
    depth = col.publisher(Image, '/camera/camera/aligned_depth_to_color/image_raw')
    pose = col.publisher(PoseStamped, '/end_effector_pose')
    joints = col.publisher(JointState, '/joint_states_host')
    try:
        # the node is up (its /diagnostics arrive) and has discovered our publishers: on a loaded machine a
        # fixed sleep was not enough and every frame went out before the node subscribed
        assert col.wait(col.serving, 120), stop(pred)[1][-3000:]
        assert col.wait(lambda: all(p.get_subscription_count() > 0 for p in (color, depth, pose, joints)), 20)
        rng = np.random.default_rng(0)

        def frame(t_ns, size=(80, 60), enc='rgb8', nan_depth=False, with_pose=True):
            h = make_header(Header, Time, t_ns, 'camera_color_optical_frame')
            img = numpy_to_image(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8), 'rgb8', Image, h)
            img.encoding = enc
            d = np.zeros((size[1], size[0]), np.uint16) if nan_depth else np.full((size[1], size[0]), 900, np.uint16)
            color.publish(img)
            depth.publish(numpy_to_image(d, '16UC1', Image, h))
            if with_pose:
                p = PoseStamped(header=make_header(Header, Time, t_ns, 'base_link'))
                p.pose.orientation.w = 1.0
                pose.publish(p)
                joints.publish(JointState(header=make_header(Header, Time, t_ns, ''), name=['gripper'], position=[0.5]))

        # good frames, no camera_info, until one is served: a fixed stretch of frames was not enough where the
        # node matched our publishers late or started its first rollout late (a loaded machine)
        end = time.time() + 60
        while time.time() < end and int(col.diagnostics().get('rollouts published', 0)) < 1:
            frame(time.time_ns())
            time.sleep(0.05)
        now = time.time_ns()
        for k in range(3):                                      # unsupported encoding (best effort: not once)
            frame(now + k * 15_000_000, enc='yuv422')
            time.sleep(0.05)
        # size changes mid-stream, NaN depth: until counted (decode_on_demand counts it only when a request
        # uses such a frame), stamped now so they stay fresh however slow this loop runs
        end = time.time() + 20
        while time.time() < end and 'bad input: depth: all invalid' not in col.diagnostics():
            frame(time.time_ns(), size=(64, 48), nan_depth=True)
            time.sleep(0.05)
        for i in range(5):                                      # clock jumps back 10 s
            frame(now - 10 * 10**9 + i * 50_000_000, size=(64, 48))
            time.sleep(0.05)
        for _ in range(10):                                     # the pose stops: stale
            frame(time.time_ns(), size=(64, 48), with_pose=False)
            time.sleep(0.05)
        bad = {'bad input: color: bad message', 'bad input: color: size changed', 'bad input: depth: all invalid'}
        def reported() -> bool:
            d = col.diagnostics()
            return (bad <= set(d) and int(d.get('clock jumps', 0)) >= 1 and d['_message'] == 'inputs stale'
                    and any(k.startswith('sync dropped: no ee_pose') for k in d))

        ok = col.wait(reported, 20)
        diag = col.diagnostics()
        if not ok:
            print('DIAG', json.dumps(diag))
        assert ok, stop(pred)[1][-3000:]
        assert diag['camera_info'] == 'missing' and pred.poll() is None
        assert int(diag['rollouts published']) >= 1            # the good stretch was served
    finally:
        code, out = stop(pred)
        col.close()
    assert code == 0, out[-3000:]
    assert 'Traceback' not in out and 'unsupported encoding' in out


def test_startup_checks_fail_clearly(tiny, tmp_path):
    domain = next_domain()
    code, out = stop_after(spawn(predictor_args(*tiny, '-p', 'resolution:=128'), domain))
    assert code == 2 and 'predicts 64x64 frames but resolution=128' in out
    code, out = stop_after(spawn(predictor_args(tmp_path / 'nothing', tiny[1]), domain))
    assert code == 2 and 'cannot start' in out
    code, out = stop_after(spawn(predictor_args(*tiny, '-p', 'horizon:=9'), domain))
    assert code == 2 and 'horizon=9 is outside 1..8, the checkpoint max_future_frames' in out
    code, out = stop_after(spawn(predictor_args(*tiny, '-p', 'rate_hz:=0', '-p', 'horizn:=3'), domain))
    assert code == 2 and "unknown parameters: 'horizn' (did you mean 'horizon'?)" in out, out
    assert 'rate_hz=0.0 is out of range: expected 0.01 <= rate_hz' in out and 'Traceback' not in out
    # issue 11 item 5: a negative rate (once a node that never predicted) and a horizon beyond the range
    code, out = stop_after(spawn(predictor_args(*tiny, '-p', 'rate_hz:=-20', '-p', 'horizon:=1000'), domain))
    assert code == 2 and 'Traceback' not in out, out
    assert 'rate_hz=-20.0 is out of range: expected 0.01 <= rate_hz <= 100' in out, out
    assert 'horizon=1000 is out of range: expected 1 <= horizon <= 64' in out, out


def test_a_checkpoint_with_an_absurd_data_rate_is_refused_at_start(tmp_path):
    """data.rate_hz 1e-300 in the sidecar (the checksum covers only the tensors): exit 2 with the reason, not an
    OverflowError from the context spacing (1 / rate_hz seconds)."""
    wm, mask = write_tiny_checkpoints(tmp_path, rate_hz=1e-300)
    code, out = stop_after(spawn(predictor_args(wm, mask), next_domain()))
    assert code == 2 and 'Traceback' not in out, out
    assert 'cannot start' in out and 'data.rate_hz must be a finite number in [0.01, 1000], got 1e-300' in out, out


def stop_after(proc: subprocess.Popen, timeout: float = 60) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        return stop(proc)
    return proc.returncode, out


def test_player_publishes_a_dataset_episode_with_plans():
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float32MultiArray

    from rodyn_ros.data.clip_store import ClipStore

    domain = next_domain()
    col = Collector(domain)
    got = defaultdict(list)
    col.node.create_subscription(Image, '/camera/camera/color/image_raw', lambda m: got['img'].append(m), 1000)
    col.node.create_subscription(Image, '/camera/camera/aligned_depth_to_color/image_raw',
                                 lambda m: got['depth'].append(m), 1000)
    col.node.create_subscription(Float32MultiArray, '/rodyn/action_plan', lambda m: got['plan'].append(m), 1000)
    # wait_for_subscribers: playback starts once this collector is matched, however slow discovery is (CI)
    player = spawn(['rodyn_ros.nodes.player', str(SAMPLE_DATASET), '--episode', '0', '--rate', '4',
                    '--start-delay', '0.2', '--ros-args', '-p', 'wait_for_subscribers:=1'], domain)
    try:
        code, out = stop_after(player, 60)
        assert code == 0, out
        assert col.wait(lambda: len(got['img']) > 5 and len(got['plan']) > 5, 5)
        n = len(ClipStore(SAMPLE_DATASET).episode(0)['rgb'])
        assert col.wait(lambda: len(got['img']) == len(got['depth']) == len(got['plan']) == n, 5), \
            (n, len(got['img']), len(got['depth']), len(got['plan']))   # reliable + matched: none lost
        plan = got['plan'][0]
        assert [d.size for d in plan.layout.dim] == [8, 8]
        assert (got['img'][0].width, got['img'][0].encoding) == (64, 'rgb8')
    finally:
        col.close()


@pytest.mark.parametrize('stream', [True, False])
def test_published_values_equal_an_in_process_prediction(tiny, stream):
    """Known inputs (a fixed 64x64 image, 900 mm everywhere in 16UC1, a still arm): what the predictor publishes
    (rgb8, depth in metres, mask 0/255, camera_info) equals PredictorCore run here on the same inputs with the
    seed the rollout reports; so a scale on the way in (the context must hold 0.9 m) or out shows."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, Image, JointState
    from std_msgs.msg import Header

    from msg_adapters import Intrinsics, image_to_numpy, intrinsics_to_camera_info, make_header, numpy_to_image
    from rodyn_ros.model.checkpoint_kinds import load_world_model
    from rodyn_ros.serving.history import Observation
    from rodyn_ros.serving.masks import make_mask_source
    from rodyn_ros.serving.plan import hold_plan
    from rodyn_ros.serving.predictor_core import PredictorCore

    wm, mask_ckpt = tiny
    domain = next_domain()
    col = Collector(domain)
    pred = spawn(predictor_args(wm, mask_ckpt, '-p', 'trigger:=timer', '-p', 'seed:=5', '-p',
                                f'stream_frames:={str(stream).lower()}'), domain)
    rgb = np.random.default_rng(3).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    pose7, grip = np.array([0.4, -0.1, 0.3, 0.0, 0.0, 0.0, 1.0]), 0.02
    intr = Intrinsics(64, 64, 50.0, 51.0, 31.5, 30.5)
    pubs = {n: col.publisher(c, t) for n, c, t in (
        ('color', Image, '/camera/camera/color/image_raw'),
        ('depth', Image, '/camera/camera/aligned_depth_to_color/image_raw'), ('info', CameraInfo, CAMERA_INFO_IN),
        ('pose', PoseStamped, '/end_effector_pose'), ('joints', JointState, '/joint_states_host'))}
    stamp = lambda m: m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # noqa: E731

    def complete() -> dict | None:   # the first rollout, once all its frames are in (later ones may share stamps)
        if not col.msgs['/rodyn/rollout_info']:
            return None
        info = json.loads(col.msgs['/rodyn/rollout_info'][0].data)
        if all(sum(stamp(x) in info['stamps_ns'] for x in col.msgs[t]) >= 8 for t in
               ('/rodyn/future_image', '/rodyn/future_depth', '/rodyn/future_mask')) and sum(
                stamp(x) in info['stamps_ns'] for x in col.msgs['/rodyn/future_uncertainty']) >= 4:
            return info
        return None

    try:
        # from before the predictor is up until a rollout is complete, while it runs: evidence, not a count of
        # frames (two cold starts of torch on a loaded machine took more than the 120 s a count once allowed)
        deadline = time.monotonic() + 300
        ts = time.time_ns()
        while time.monotonic() < deadline and pred.poll() is None:
            if time.time_ns() - ts > 250_000_000:   # this loop fell behind: stamps near now again (stale ones
                ts = time.time_ns()                 # made the node refuse every observation), still 50 ms apart
            h = make_header(Header, Time, ts, 'camera_color_optical_frame')
            pubs['color'].publish(numpy_to_image(rgb, 'rgb8', Image, h))
            pubs['depth'].publish(numpy_to_image(np.full((64, 64), 900, np.uint16), '16UC1', Image, h))
            pubs['info'].publish(intrinsics_to_camera_info(intr, CameraInfo, h))
            base = make_header(Header, Time, ts, 'base_link')
            p = PoseStamped(header=base)
            p.pose.position.x, p.pose.position.y, p.pose.position.z = pose7[:3]
            p.pose.orientation.w = 1.0
            pubs['pose'].publish(p)
            pubs['joints'].publish(JointState(header=base, name=['gripper'], position=[grip]))
            if complete() is not None:
                break
            ts += 50_000_000
            time.sleep(max(0.0, (ts - time.time_ns()) / 1e9))   # 20 Hz
        col.wait(lambda: complete() is not None, 10)
        info = complete()
        assert info is not None, stop(pred)[1][-3000:]
    finally:
        code, out = stop(pred)
        col.close()
    assert code == 0 and 'Traceback' not in out, out[-3000:]

    def frames(topic):   # the first rollout's, in publication order
        return [image_to_numpy(m) for m in col.msgs[topic] if stamp(m) in info['stamps_ns']][:8]

    # the same prediction in this process: context of T0 identical frames holding 0.9 m, the held plan
    depth_m = np.full((64, 64), 900, np.float32) * np.float32(0.001)
    with torch_threads(1):                         # as the node (torch_threads: 1)
        model = load_world_model(wm)
        core = PredictorCore(model, make_mask_source('learned', mask_ckpt), horizon=4, samples=2, temperature=1.0,
                             top_k=100, seed=info['seed'])
        context = [Observation(j, rgb, depth_m, pose7, grip) for j in range(core.context_frames)]
        want = core.predict(context, hold_plan(pose7, grip, 4), on_step=(lambda _: None) if stream else None)
    n, hzn = 2, 4
    assert info['streamed'] is stream   # streamed frames come step-major (computed stepwise: the same tokens)
    img, depth, mask = (np.stack(frames(t)).reshape(hzn, n, 64, 64, *s).swapaxes(0, 1) if stream else
                        np.stack(frames(t)).reshape(n, hzn, 64, 64, *s) for t, s in (
        ('/rodyn/future_image', (3,)), ('/rodyn/future_depth', ()), ('/rodyn/future_mask', ())))
    assert np.array_equal(img, want.rgb)
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth, want.depth, rtol=FLOAT_RTOL, atol=FLOAT_ATOL, equal_nan=True)   # metres
    assert 0.05 < float(np.nanmedian(depth)) < 20.0, 'depth in metres'
    assert set(np.unique(mask)) <= {0, 255} and np.array_equal(mask, want.mask * 255)
    # the samples' disagreement: per step, the std of depth over the 2 samples, and its summary in rollout_info
    unc = {stamp(m): image_to_numpy(m) for m in col.msgs['/rodyn/future_uncertainty'] if stamp(m) in info['stamps_ns']}
    assert sorted(unc) == info['stamps_ns']
    for j, t in enumerate(info['stamps_ns']):   # of the published depths (those equal want's only to tolerance)
        np.testing.assert_allclose(unc[t], np.std(depth[:, j], 0), rtol=1e-5, atol=1e-6, equal_nan=True)
    assert len(info['disagreement']['depth_std_m']) == hzn == len(info['disagreement']['mask_split_fraction'])
    infos = [m for m in col.msgs['/rodyn/camera_info'] if stamp(m) in info['stamps_ns']][:hzn]
    assert sorted(stamp(m) for m in infos) == info['stamps_ns']          # one per step, stamped like the frames
    for m in infos:                                # the published resolution, intrinsics unchanged at 64x64
        assert (m.width, m.height) == (img.shape[3], img.shape[2]) == (64, 64)
        np.testing.assert_allclose([m.k[0], m.k[4], m.k[2], m.k[5]], [50.0, 51.0, 31.5, 30.5])


def test_parameters_are_declared_typed_with_descriptors():
    """In-process, no discovery: descriptors from the dataclass, values validated (int -> float), bad names
    and types rejected with the parameter's name."""
    import rclpy
    from rclpy.parameter import Parameter

    from rodyn_ros.nodes.params import declare_typed
    from rodyn_ros.serving.params import ParamError, PlayerParams

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(next_domain()))
    nodes = []
    try:
        def make(*overrides):
            node = rclpy.create_node('params_probe', context=ctx, automatically_declare_parameters_from_overrides=True,
                                     parameter_overrides=list(overrides))
            nodes.append(node)
            return node

        node = make(Parameter('rate', value=2), Parameter('loop', value=True))
        p = declare_typed(node, PlayerParams, 'player.yaml')
        assert p.rate == 2.0 and p.loop is True and p.plan_topic == '/rodyn/action_plan'
        assert node.get_parameter('rate').value == 2.0 and node.get_parameter('topics').value == ''
        d = node.describe_parameter('rate')
        assert d.read_only and 'playback speed' in d.description
        assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (0.01, 100.0)
        assert node.describe_parameter('plan_horizon').integer_range[0].to_value == 1000
        with pytest.raises(ParamError, match=r"unknown parameters: 'rat' \(did you mean 'rate'\?\)"):
            declare_typed(make(Parameter('rat', value=2.0)), PlayerParams, 'player.yaml')
        with pytest.raises(ParamError, match=r"loop: expected true or false .*got 'yes'"):
            declare_typed(make(Parameter('loop', value='yes')), PlayerParams, 'player.yaml')
    finally:
        for n in nodes:
            n.destroy_node()
        ctx.try_shutdown()


def test_absurd_values_and_future_stamps_are_rejected_counted_and_shown(tiny):
    """Issue 11, items 4 and 10: a pose of 1e300, a gripper of 1e300, a plan of 3e38, depth of 1e30 and colour
    frames stamped an hour ahead arrive among good inputs. They are rejected (depth pixels made invalid) and
    counted, /diagnostics goes WARN naming them, rollouts go on (none fails) and no output is stamped in the
    future."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import Image, JointState
    from std_msgs.msg import Float32MultiArray, Header, MultiArrayDimension

    from msg_adapters import make_header, numpy_to_image

    domain = next_domain()
    col = Collector(domain)
    pred = spawn(predictor_args(*tiny, '-p', 'mask_source:=none', '-p', 'health_window_s:=5.0'), domain)
    color = col.publisher(Image, '/camera/camera/color/image_raw')
    depth = col.publisher(Image, '/camera/camera/aligned_depth_to_color/image_raw')
    pose = col.publisher(PoseStamped, '/end_effector_pose')
    joints = col.publisher(JointState, '/joint_states_host')
    plans = col.node.create_publisher(Float32MultiArray, '/rodyn/action_plan', 10)
    rgb = np.random.default_rng(1).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    d = np.full((64, 64), 0.9, np.float32)
    d[20:30, 20:30] = 1e30

    def pose_msg(t_ns, x):
        p = PoseStamped(header=make_header(Header, Time, t_ns, 'base_link'))
        p.pose.position.x, p.pose.position.z, p.pose.orientation.w = x, 0.2, 1.0
        return p

    huge = Float32MultiArray(data=[3e38] * 32)
    huge.layout.dim = [MultiArrayDimension(size=4, stride=32), MultiArrayDimension(size=8, stride=8)]
    keys = {'bad input: ee_pose: out of range', 'bad input: joint_state: out of range', 'bad input: plan: out of range',
            'bad input: color: stamp in the future', 'bad input: depth: pixels outside [0, 20] m (made invalid)'}

    def reported() -> bool:
        dg = col.diagnostics()
        return (keys <= set(dg) and int(dg['rollouts published']) >= 2 and dg['_level'] == 1
                and dg['_message'].startswith('bad inputs in the last 5 s'))

    try:
        deadline = time.monotonic() + 300   # until reported, while the node runs (not a count of frames)
        for i in itertools.count():
            if (i % 20 == 0 and reported()) or time.monotonic() > deadline or pred.poll() is not None:
                break
            t = time.time_ns()
            h = make_header(Header, Time, t, 'camera_color_optical_frame')
            color.publish(numpy_to_image(rgb, 'rgb8', Image, h))
            depth.publish(numpy_to_image(d, '32FC1', Image, h))
            color.publish(numpy_to_image(rgb, 'rgb8', Image, make_header(Header, Time, t + 3600 * 10**9,
                                                                         'camera_color_optical_frame')))
            base = make_header(Header, Time, t, 'base_link')
            pose.publish(pose_msg(t, 1e300 if i % 4 == 3 else 0.3))      # the absurd one at the frame's stamp
            joints.publish(JointState(header=base, name=['gripper'], position=[1e300 if i % 4 == 3 else 0.01]))
            if i % 5 == 0:
                plans.publish(huge)
            time.sleep(0.05)
        ok = reported()
        diag = col.diagnostics()
        assert ok, (json.dumps(diag), stop(pred)[1][-3000:])
        assert diag['rollouts failed'] == '0' and diag['last rollout error'] == 'none'
        assert diag['inference process'].endswith(', 0 restart(s)'), diag   # inference_process: true
        assert pred.poll() is None
    finally:
        code, out = stop(pred)
        col.close()
    assert code == 0 and 'Traceback' not in out and 'rollout failed' not in out, out[-3000:]
    assert 'beyond the workspace bound of 10 m' in out and 'ahead of the node clock' in out
    late = time.time_ns() + 10**9
    infos = [json.loads(m.data) for m in col.msgs['/rodyn/rollout_info']]
    assert infos and all(max(i['stamps_ns']) < late for i in infos)


def test_ctrl_c_in_the_middle_of_a_streamed_rollout_is_a_clean_exit(tiny):
    """SIGINT the moment the first imagined frame of a rollout arrives, i.e. while the worker is still streaming
    the rest: rclpy shuts the context down at once, so the publishes that follow fail. That is shutdown, not a
    failed rollout: exit 0, no 'rollout failed', no traceback, nothing logged to a closed rosout. The window is
    narrow (between a context check and a publish): before the fix about 1 attempt in 6 failed here (CI stop 21
    saw it in another test), hence two attempts."""
    from sensor_msgs.msg import Image

    for attempt in range(2):
        domain = next_domain()
        col = Collector(domain)
        pred = spawn(predictor_args(*tiny, '-p', 'horizon:=8', '-p', 'mask_source:=none'), domain)
        sent = threading.Event()

        def interrupt(_msg, pred=pred, sent=sent):
            if not sent.is_set():
                sent.set()
                pred.send_signal(signal.SIGINT)
        col.node.create_subscription(Image, '/rodyn/future_depth', interrupt, 10)
        player = spawn(['rodyn_ros.nodes.player', str(SAMPLE_BAG), '--ros-args', '-p', 'loop:=true'], domain)
        try:
            assert col.wait(sent.is_set, 90), stop(pred)[1][-3000:]
            code, out = stop_after(pred, 30)   # the one SIGINT must be enough
        finally:
            stop(player)
            col.close()
        assert code == 0, out[-3000:]
        for bad in ('rollout failed', 'Traceback', 'context is invalid'):
            assert bad not in out, (attempt, out[-3000:])
