"""Soak benchmark of the predictor node: 30 Hz 640x480 camera + 100 Hz arm + 10 Hz plans for minutes.

    .venv/bin/python bench/node_soak.py [--seconds 180] [--checkpoint models/default/world_model]

The predictor runs as its own process (as with `ros2 run`); this process publishes the inputs (a rendered
synthetic scene, see rodyn_ros/data/synthetic_bag.py) and listens to /rodyn/rollout_info. Reported:
end-to-end latency (receipt of a rollout's rollout_info here, with stream_frames after its last frame, minus
the capture stamp of the newest frame it used) p50 / p95, per step j the receipt of frame j after that stamp,
inference latency inside the node, rollouts per second, the predictor's resident memory over time
(growth after a warm-up minute), and the share of imagined frames (/rodyn/.../image) whose stamp is still in
the future when they arrive here (a prediction, not a replay). --compiled starts the predictor with
compiled_decode:=true (its warm-up is waited for before the clock starts), --decode-on-demand with
decode_on_demand:=true, --stream-frames on|off with stream_frames, --set NAME:=VALUE any other parameter.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rodyn_ros import conventions as C  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def rss_mb(pid: int) -> float:
    """Resident memory of `pid` and its child processes (the predictor's inference process)."""
    total = 0.0
    for q in [pid, *child_pids(pid)]:
        try:
            for line in Path(f'/proc/{q}/status').read_text().splitlines():
                if line.startswith('VmRSS:'):
                    total += int(line.split()[1]) / 1024
        except OSError:
            pass
    return total or float('nan')


def child_pids(pid: int) -> list[int]:
    kids = []
    for stat in Path('/proc').glob('[0-9]*/stat'):
        try:
            fields = stat.read_text().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:          # field 4 of /proc/PID/stat: the parent pid
            kids.append(int(stat.parent.name))
    return kids


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--seconds', type=float, default=180.0)
    p.add_argument('--checkpoint', default='')
    p.add_argument('--samples', type=int, default=1)
    p.add_argument('--compiled', action='store_true', help='predictor with compiled_decode:=true')
    p.add_argument('--decode-on-demand', action='store_true', help='predictor with decode_on_demand:=true')
    p.add_argument('--decode-passes', type=int, default=None,
                   help='predictor decode_passes (default: its own, -1 = auto; 0 = token by token)')
    p.add_argument('--torch-threads', type=int, default=None, help='predictor torch_threads (default: its own)')
    p.add_argument('--stream-frames', choices=('on', 'off'), default=None,
                   help='predictor stream_frames (default: its own, on)')
    p.add_argument('--set', action='append', default=[], metavar='NAME:=VALUE',
                   help='any other predictor parameter (repeatable)')
    args = p.parse_args()

    import rclpy
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, JointState
    from std_msgs.msg import Float32MultiArray, Header, String

    from msg_adapters import intrinsics_to_camera_info, make_header, numpy_to_image
    from rodyn_ros.data.synthetic_bag import Scene, SyntheticSpec, ee_state, intrinsics_for
    from rodyn_ros.nodes.player import plan_message

    domain = 150 + os.getpid() % 50
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'PYTHONPATH': str(REPO), 'PYTHONUNBUFFERED': '1'}
    cmd = [sys.executable, '-m', 'rodyn_ros.nodes.predictor', '--ros-args', '-p', 'trigger:=both', '-p',
           'rate_hz:=2.0', '-p', f'samples:={args.samples}']
    if args.checkpoint:
        cmd += ['-p', f'checkpoint:={args.checkpoint}']
    if args.compiled:
        cmd += ['-p', 'compiled_decode:=true']
    if args.decode_on_demand:
        cmd += ['-p', 'decode_on_demand:=true']
    if args.decode_passes is not None:
        cmd += ['-p', f'decode_passes:={args.decode_passes}']
    if args.torch_threads is not None:
        cmd += ['-p', f'torch_threads:={args.torch_threads}']
    if args.stream_frames is not None:
        cmd += ['-p', f'stream_frames:={"true" if args.stream_frames == "on" else "false"}']
    for kv in args.set:
        cmd += ['-p', kv]
    pred = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.Context()
    rclpy.init(args=[sys.argv[0]], context=ctx, domain_id=domain)   # not our argv: --set values are no remaps
    node = rclpy.create_node('soak_driver', context=ctx)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {'color': node.create_publisher(Image, C.COLOR_TOPIC, qos),
            'depth': node.create_publisher(Image, C.DEPTH_TOPIC, qos),
            'info': node.create_publisher(CameraInfo, C.CAMERA_INFO_TOPIC, qos),
            'pose': node.create_publisher(PoseStamped, C.EE_POSE_TOPIC, qos),
            'joints': node.create_publisher(JointState, C.JOINT_STATE_TOPIC, qos)}
    plan_pub = node.create_publisher(Float32MultiArray, C.ACTION_PLAN_TOPIC, 10)
    e2e, infer, received, age = [], [], [], []
    images = []   # per imagined frame received: (its stamp, the receipt time) in ns
    info_dt = [0.05]
    steps = {}    # stamp -> step j (from rollout_info; with samples 1 every stamp is one rollout's step)

    def on_image(msg):
        images.append((msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, time.time_ns()))

    def on_info(msg):
        info = json.loads(msg.data)
        steps.update({st: j for j, st in enumerate(info['stamps_ns'])})
        info_dt[:] = [info['frame_dt_s']]
        e2e.append((time.time_ns() - info['base_stamp_ns']) / 1e9)
        infer.append(info['latency_s'])
        age.append(info.get('context_age_s', float('nan')))
        received.append(time.monotonic())

    from diagnostic_msgs.msg import DiagnosticArray
    diag = {}

    def on_diag(msg):
        for st in msg.status:
            if st.name == 'rodyn_predictor':
                diag.clear()
                diag.update({kv.key: kv.value for kv in st.values})

    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    node.create_subscription(String, C.ROLLOUT_INFO_TOPIC, on_info, QoSProfile(depth=50,
                                                                                reliability=ReliabilityPolicy.RELIABLE))
    from rodyn_ros.serving.params import OUTPUT_PREFIX, output_topics
    node.create_subscription(Image, output_topics(OUTPUT_PREFIX)['image'], on_image,
                             QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    exe = SingleThreadedExecutor(context=ctx)
    exe.add_node(node)
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            exe.spin_once(timeout_sec=0.05)

    threading.Thread(target=spin, daemon=True).start()

    spec = SyntheticSpec()
    intr = intrinsics_for(spec)
    scene = Scene(intr, 0)
    frames = []
    for i in range(30):   # pre-render one second of frames (rendering is not what is measured)
        pos, _, grip = ee_state(np.array([i / 30]))
        frames.append(scene.render(pos[0], float(grip[0])))
    print(f'predictor pid {pred.pid}; publishing 30 Hz 640x480 rgb8 + 16UC1, 100 Hz pose/joints, 10 Hz plans '
          f'for {args.seconds:.0f} s', flush=True)
    time.sleep(60 if args.compiled else 5)   # node start (+ the compile warm-up)
    start = time.monotonic()
    memory = []
    k = 0
    next_state = next_cam = next_plan = next_mem = start
    while time.monotonic() - start < args.seconds and pred.poll() is None:
        now = time.monotonic()
        t = now - start
        stamp = time.time_ns()
        if now >= next_state:
            pos, quat, grip = ee_state(np.array([t]))
            hdr = make_header(Header, Time, stamp, 'base_link')
            msg = PoseStamped(header=hdr)
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in pos[0])
            msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w = (
                float(v) for v in quat[0])
            pubs['pose'].publish(msg)
            pubs['joints'].publish(JointState(header=hdr, name=['gripper'], position=[float(grip[0])]))
            next_state += 0.01
        if now >= next_cam:
            rgb, depth, _ = frames[k % 30]
            hdr = make_header(Header, Time, stamp, 'camera_color_optical_frame')
            pubs['color'].publish(numpy_to_image(rgb, 'rgb8', Image, hdr))
            pubs['depth'].publish(numpy_to_image(depth, '16UC1', Image, hdr))
            pubs['info'].publish(intrinsics_to_camera_info(intr, CameraInfo, hdr))
            k += 1
            next_cam += 1 / 30
        if now >= next_plan:
            fut = t + np.arange(1, 9) * 0.05
            pos, quat, grip = ee_state(fut)
            plan_pub.publish(plan_message(np.concatenate([pos, quat, grip[:, None]], 1)))
            next_plan += 0.1
        if now >= next_mem:
            memory.append((t, rss_mb(pred.pid)))
            next_mem += 10.0
        time.sleep(max(0.0, min(next_state, next_cam, next_plan) - time.monotonic()))
    elapsed = time.monotonic() - start
    stop.set()
    pred.send_signal(signal.SIGINT)
    out, _ = pred.communicate(timeout=30)
    node.destroy_node()
    ctx.try_shutdown()
    print(f'camera frames published: {k} in {elapsed:.0f} s ({k / elapsed:.1f} Hz); rollouts received: '
          f'{len(e2e)} ({len(e2e) / elapsed:.2f} per s)')
    if e2e:
        print(f'end-to-end latency: p50 {np.percentile(e2e, 50) * 1e3:.0f} ms, p95 {np.percentile(e2e, 95) * 1e3:.0f} '
              f'ms; inference in the node: p50 {np.percentile(infer, 50) * 1e3:.0f} ms, p95 '
              f'{np.percentile(infer, 95) * 1e3:.0f} ms; newest context frame\'s age when the worker started it: '
              f'p50 {np.percentile(age, 50) * 1e3:.0f} ms, p95 {np.percentile(age, 95) * 1e3:.0f} ms')
    if images:
        a = np.array([(st - rx) / 1e9 for st, rx in images])
        print(f'imagined frames received: {len(a)}; still in the future on receipt: {np.mean(a > 0) * 100:.1f}% '
              f'(stamp - receipt: p50 {np.median(a) * 1e3:+.0f} ms, max {a.max() * 1e3:+.0f} ms)')
        by_step: dict[int, list[float]] = {}
        for (st, _), ahead in zip(images, a):
            if st in steps:
                by_step.setdefault(steps[st], []).append(ahead)
        if by_step:   # arrival after the newest observed frame = (j + 1) * frame_dt - (stamp - receipt)
            dt = info_dt[0]   # the node's frame interval (rollout_info)
            cells = [f'{j + 1}: {((j + 1) * dt - np.median(v)) * 1e3:.0f} / {np.mean(np.array(v) > 0) * 100:.0f}%'
                     for j, v in sorted(by_step.items())]
            print('per step j: receipt after the newest observed frame p50 (ms) / share still in the future: '
                  + ', '.join(cells))
    warm = min(60.0, memory[-1][0] / 2) if memory else 0.0
    after = [m for t, m in memory if t >= warm]
    print('predictor RSS (MB, the node + its child processes) every 10 s: ' + ' '.join(f'{m:.0f}' for _, m in memory))
    if len(after) > 1:
        print(f'RSS growth after {warm:.0f} s of warm-up: {after[-1] - after[0]:+.1f} MB over '
              f'{memory[-1][0] - warm:.0f} s')
    drops = {k: v for k, v in diag.items() if any(w in k for w in ('dropped', 'sync', 'bad input', 'future'))}
    if drops:
        print('predictor /diagnostics at the end: ' + '; '.join(f'{k}: {v}' for k, v in drops.items()))
    print(f'predictor exit code {pred.returncode}' + (' (traceback in its log!)' if 'Traceback' in out else ''))


if __name__ == '__main__':
    main()
