"""The player against hostile sources (issue 11, item 7): real bags written with rosbags holding a message
that does not deserialize, and paths that are not bags. Runs the player as a real process."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from child_process import interrupt_after, restore_sigint
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

REPO = Path(__file__).resolve().parents[1]
POSE, JOINTS = '/end_effector_pose', '/joint_states_host'


def write_bag(path: Path, n: int = 30, bad_pose: tuple[int, ...] = (), storage: str = 'mcap') -> Path:
    """n poses + joint states at 100 Hz; the poses at `bad_pose` are raw bytes that are not CDR."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    plugin = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}[storage]
    t0 = 1_700_000_000 * 10**9
    with Writer(path, version=9, storage_plugin=plugin) as w:
        cp = w.add_connection(POSE, 'geometry_msgs/msg/PoseStamped', typestore=ts)
        cj = w.add_connection(JOINTS, 'sensor_msgs/msg/JointState', typestore=ts)
        for i in range(n):
            t = t0 + i * 10_000_000
            hdr = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=t // 10**9, nanosec=t % 10**9),
                                           frame_id='base_link')
            pose = T['geometry_msgs/msg/Pose'](position=T['geometry_msgs/msg/Point'](x=0.3 + 0.001 * i, y=0.0, z=0.2),
                                               orientation=T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0,
                                                                                             w=1.0))
            raw = (b'\x07\x07garbage, not CDR' if i in bad_pose else
                   ts.serialize_cdr(T['geometry_msgs/msg/PoseStamped'](header=hdr, pose=pose),
                                    'geometry_msgs/msg/PoseStamped'))
            w.write(cp, t, raw)
            js = T['sensor_msgs/msg/JointState'](header=hdr, name=['gripper'], position=np.array([0.01]),
                                                 velocity=np.array([], float), effort=np.array([], float))
            w.write(cj, t + 1000, ts.serialize_cdr(js, 'sensor_msgs/msg/JointState'))
    return path


_domain = [int(os.environ.get('ROS_DOMAIN_ID', '0')) % 50 + 170]


def play(source: Path, *params: str, timeout: float = 60) -> tuple[int, str]:
    _domain[0] += 1
    env = {**os.environ, 'ROS_DOMAIN_ID': str(_domain[0]), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'PYTHONPATH': str(REPO), 'OMP_NUM_THREADS': '1', 'PYTHONUNBUFFERED': '1'}
    r = subprocess.run([sys.executable, '-m', 'rodyn_ros.nodes.player', str(source), '--ros-args', '-p',
                        'start_delay_s:=0.0', '-p', 'rate:=20.0', *params], env=env, capture_output=True, text=True,
                       timeout=timeout)
    return r.returncode, r.stdout + r.stderr


def test_player_survives_a_message_that_does_not_deserialize(tmp_path):
    """One pose is not CDR (`Invalid or unsupported CDR encapsulation` in the plan pre-scan): the player skips
    it for plans, still replays every message as recorded, and exits 0."""
    bag = write_bag(tmp_path / 'bad_cdr', bad_pose=(5,))
    code, out = play(bag)
    assert code == 0 and 'Traceback' not in out, out[-3000:]
    assert 'done: 60 messages published' in out, out[-3000:]


def test_player_exits_2_without_traceback_on_paths_that_are_not_bags(tmp_path):
    text = tmp_path / 'notes.txt'
    text.write_text('not a bag\n')
    garbage = tmp_path / 'garbage.mcap'
    garbage.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    folder = tmp_path / 'empty_folder'
    folder.mkdir()
    bad_meta = tmp_path / 'bad_meta'
    bad_meta.mkdir()
    (bad_meta / 'metadata.yaml').write_bytes(b'\xff\xfe\x00\x81garbage')
    not_a_store = tmp_path / 'clips.zarr'
    not_a_store.mkdir()
    for path in (text, garbage, folder, bad_meta, not_a_store):
        code, out = play(path)
        assert code == 2 and 'Traceback' not in out, (path.name, out[-3000:])
        assert f'player: cannot play {path}' in out, (path.name, out[-3000:])
    code, out = play(tmp_path / 'missing')
    assert code == 2 and 'does not exist' in out


def test_player_waits_for_subscribers_before_the_first_message(tmp_path):
    """wait_for_subscribers:=1 and nobody listening: the wait is logged with the topic it waits on, nothing is
    played (no 'playing', no 'done') however long it waits, and Ctrl-C still ends it with status 0."""
    bag = write_bag(tmp_path / 'ok')
    _domain[0] += 1
    env = {**os.environ, 'ROS_DOMAIN_ID': str(_domain[0]), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'PYTHONPATH': str(REPO), 'PYTHONUNBUFFERED': '1'}
    proc = subprocess.Popen([sys.executable, '-m', 'rodyn_ros.nodes.player', str(bag), '--ros-args', '-p',
                             'start_delay_s:=0.0', '-p', 'rate:=20.0', '-p', 'wait_for_subscribers:=1'], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=restore_sigint)
    out = interrupt_after(proc, 'waiting for 1 subscriber(s)', 3.0)   # then still waiting, nothing played
    assert proc.returncode == 0, out
    assert 'waiting for 1 subscriber(s) on /rodyn/action_plan' in out, out
    assert 'playing' not in out and 'done:' not in out, out


def test_player_exits_2_on_an_episode_the_store_does_not_have():
    from sample_paths import SAMPLE_DATASET

    code, out = play(SAMPLE_DATASET, '-p', 'episode:=999')
    assert code == 2 and 'episode 999 does not exist' in out and 'Traceback' not in out, out[-3000:]


def test_a_looping_player_restarts_without_its_start_delay(tmp_path):
    """Issue 25 item 4: start_delay_s applies before the first play only. A 3 s delay at every restart of a
    short bag once left the predictor's newest observation stale at each loop of the sample bag."""
    import threading
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sample_paths import SAMPLE_BAG
    from sensor_msgs.msg import Image

    _domain[0] += 1
    env = {**os.environ, 'ROS_DOMAIN_ID': str(_domain[0]), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'PYTHONPATH': str(REPO), 'PYTHONUNBUFFERED': '1'}
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=_domain[0])
    node = rclpy.create_node('loop_probe', context=ctx)
    arrivals: list[float] = []
    node.create_subscription(Image, '/camera/camera/color/image_raw', lambda _m: arrivals.append(time.monotonic()),
                             qos_profile_sensor_data)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    stop = threading.Event()

    def spin_until_stopped() -> None:
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.05)
    spin = threading.Thread(target=spin_until_stopped, daemon=True)
    spin.start()
    proc = subprocess.Popen([sys.executable, '-m', 'rodyn_ros.nodes.player', str(SAMPLE_BAG), '--ros-args', '-p',
                             'loop:=true', '-p', 'start_delay_s:=3.0'], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, preexec_fn=restore_sigint)
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end and len(arrivals) < 3 * 53 + 5:    # 53 colour frames per 1.3 s play
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(0.1)
    finally:
        proc.send_signal(2)
        proc.communicate(timeout=30)
        stop.set()
        spin.join(timeout=5)
        node.destroy_node()
        ctx.try_shutdown()
    assert len(arrivals) >= 3 * 53, len(arrivals)
    gaps = np.diff(arrivals)
    assert gaps.max() < 1.5, f'a pause of {gaps.max():.2f} s between colour frames (loop restart)'


def test_latched_topics_reach_a_late_subscriber_and_uninstalled_types_are_skipped(tmp_path):
    """A robot's recording: /robot_description recorded from a latched (transient local) publisher, /tf of
    tf2_msgs (not installed with the PyPI wheels). The player offers the first transient local, so a subscriber
    that starts after it was published still gets it, and skips the second with one warning instead of failing."""
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    from rodyn_ros.sim.sim_bag import LATCHED_QOS

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    bag = tmp_path / 'robot'
    t0 = 1_700_000_000 * 10**9
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cd = w.add_connection('/robot_description', 'std_msgs/msg/String', typestore=ts,
                              offered_qos_profiles=LATCHED_QOS)
        ctf = w.add_connection('/tf', 'tf2_msgs/msg/TFMessage', typestore=ts)
        cj = w.add_connection(JOINTS, 'sensor_msgs/msg/JointState', typestore=ts)
        w.write(cd, t0, ts.serialize_cdr(T['std_msgs/msg/String'](data='<robot name="r"/>'), 'std_msgs/msg/String'))
        for i in range(40):
            t = t0 + (i + 1) * 50_000_000
            hdr = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=t // 10**9, nanosec=t % 10**9),
                                           frame_id='base_link')
            w.write(ctf, t, ts.serialize_cdr(T['tf2_msgs/msg/TFMessage'](transforms=[]), 'tf2_msgs/msg/TFMessage'))
            js = T['sensor_msgs/msg/JointState'](header=hdr, name=['gripper'], position=np.array([0.01]),
                                                 velocity=np.array([], float), effort=np.array([], float))
            w.write(cj, t + 1000, ts.serialize_cdr(js, 'sensor_msgs/msg/JointState'))
    _domain[0] += 1
    domain = _domain[0]
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'PYTHONPATH': str(REPO), 'OMP_NUM_THREADS': '1', 'PYTHONUNBUFFERED': '1'}
    player = subprocess.Popen([sys.executable, '-m', 'rodyn_ros.nodes.player', str(bag), '--ros-args', '-p',
                               'start_delay_s:=0.0', '-p', 'rate:=0.2', '-p', 'plan_horizon:=0'], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        time.sleep(2.0)                       # the description went out before this subscriber existed
        node = rclpy.create_node('late', context=ctx)
        got = []
        node.create_subscription(String, '/robot_description', got.append,
                                 QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        end = time.time() + 20
        while not got and time.time() < end:
            executor.spin_once(timeout_sec=0.1)
        assert got and got[0].data == '<robot name="r"/>'
        executor.shutdown()
        node.destroy_node()
    finally:
        ctx.try_shutdown()
        out = player.communicate(timeout=60)[0] if player.wait(timeout=60) is not None else ''
    assert player.returncode == 0 and 'Traceback' not in out, out[-3000:]
    try:
        import tf2_msgs  # noqa: F401
    except ImportError:
        assert '/tf: message type tf2_msgs/msg/TFMessage is not installed here: not played' in out, out[-3000:]
