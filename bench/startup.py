"""Start-up of the predictor node: launch -> first imagined frame, and where the seconds go.

    .venv/bin/python bench/startup.py [--runs 3] [--load] [--set NAME:=VALUE ...]

Starts the predictor as the `predictor` executable does (`python -m rodyn_ros.nodes.launch_predictor`; default
parameters: the bundled checkpoint, the inference process) and the player with the sample bag in a loop at the
same moment, as `ros2 launch rodyn_ros predictor.launch.py player:=true` does, and listens here with a real
rclpy node. Per run, seconds after the launch: the output topic discoverable (what `ros2 topic echo
/rodyn/future_depth` without a type needs), the first /diagnostics, the node's log lines (node up and the spec
sent to the inference process, which was started before the node's imports; torch imported; model loaded;
ready; first imagined frame published) and the first /rodyn/future_depth message received here. --load keeps
one core busy (a spinning process) meanwhile. --module rodyn_ros.nodes.predictor measures an older checkout.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STEPS = (('node up, spec sent', 'starting the inference process'), ('torch imported', 'torch imported'),
         ('model loaded', 'world model loaded'), ('ready', 'ready in'),
         ('first frame published', 'first imagined frame published'))


def cpu_model() -> str:
    for line in Path('/proc/cpuinfo').read_text().splitlines():
        if line.startswith('model name'):
            return line.split(':', 1)[1].strip()
    return 'unknown'


def one_run(domain: int, extra: list[str], timeout_s: float, module: str) -> dict[str, float]:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'PYTHONPATH': str(REPO), 'PYTHONUNBUFFERED': '1'}
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node('startup_bench', context=ctx)
    got: dict[str, float] = {}
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    t0 = time.monotonic()
    node.create_subscription(Image, '/rodyn/future_depth', lambda _m: got.setdefault('first frame here',
                                                                                  time.monotonic() - t0), qos)
    node.create_subscription(DiagnosticArray, '/diagnostics', lambda _m: got.setdefault(
        'first diagnostics', time.monotonic() - t0), 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    t0 = time.monotonic()
    pred = subprocess.Popen([sys.executable, '-m', module, '--ros-args', *extra], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    player = subprocess.Popen([sys.executable, '-m', 'rodyn_ros.nodes.player', '--ros-args', '-p', 'loop:=true'],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lines: list[tuple[float, str]] = []

    def read() -> None:
        for line in iter(pred.stdout.readline, ''):
            lines.append((time.monotonic() - t0, line.rstrip()))
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        while time.monotonic() - t0 < timeout_s and 'first frame here' not in got:
            ex.spin_once(timeout_sec=0.02)
            if 'topic discoverable' not in got and node.get_publishers_info_by_topic('/rodyn/future_depth'):
                got['topic discoverable'] = time.monotonic() - t0
            if pred.poll() is not None:
                break
    finally:
        for proc in (player, pred):
            proc.terminate()
        for proc in (player, pred):
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
        reader.join(5)
        node.destroy_node()
        ctx.try_shutdown()
    for key, needle in STEPS:
        hit = next((t for t, line in lines if needle in line), None)
        if hit is not None:
            got[key] = hit
    if 'first frame here' not in got:
        print('\n'.join(line for _, line in lines[-30:]), file=sys.stderr)
    return got


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--runs', type=int, default=3)
    p.add_argument('--load', action='store_true', help='keep one core busy meanwhile')
    p.add_argument('--timeout', type=float, default=120.0)
    p.add_argument('--set', action='append', default=[], metavar='NAME:=VALUE', help='a predictor parameter')
    p.add_argument('--module', default='rodyn_ros.nodes.launch_predictor',
                   help="what starts the node (default: the `predictor` executable's module; an older checkout: "
                        "rodyn_ros.nodes.predictor)")
    args = p.parse_args()
    extra = [x for s in args.set for x in ('-p', s)]
    when = time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())
    print(f'cpu: {cpu_model()}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f}; '
          f'{"one core kept busy" if args.load else "no extra load"}; {when}')
    burner = subprocess.Popen([sys.executable, '-c', 'while True: pass']) if args.load else None
    runs = []
    try:
        for i in range(args.runs):
            r = one_run(170 + (os.getpid() + i) % 50, extra, args.timeout, args.module)
            runs.append(r)
            print(f'run {i + 1}: ' + ', '.join(f'{k} {v:.2f} s' for k, v in sorted(r.items(), key=lambda kv: kv[1])),
                  flush=True)
    finally:
        if burner is not None:
            burner.kill()
            burner.wait()
    keys = ['topic discoverable', 'first diagnostics', *[k for k, _ in STEPS], 'first frame here']
    print('median over runs: ' + ', '.join(
        f'{k} {statistics.median(r[k] for r in runs if k in r):.2f} s' for k in keys if any(k in r for r in runs)))
    missing = sum('first frame here' not in r for r in runs)
    if missing:
        print(f'{missing} run(s) saw no imagined frame within {args.timeout:g} s')
        sys.exit(1)


if __name__ == '__main__':
    sys.exit(main())
