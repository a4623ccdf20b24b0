"""`make demo`: the product end to end on the embedded sample.

1. bag2dataset converts the sample Meta-World bag (RealSense + A1 topics) into clips (the data path);
2. `player` replays the bag on the real topics with plans from the recorded future, and `predictor` (the
   default checkpoint, learned mask extractor) publishes imagined futures, both as separate processes over DDS;
3. a subscriber here collects the imagined streams and the real camera frames they depict, then writes
   `rollouts.png` / `rollout.gif` (real future | imagined, RGB | depth | mask) and prints latency and quality
   (PSNR, SSIM, depth AbsRel against the real future, and the copy-last-frame baseline on the same frames).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from . import conventions as C
from .paths import model_path

REPO = Path(__file__).resolve().parents[1]
SAMPLE_BAG = REPO / 'samples' / 'metaworld_push_bag'


def _spawn(args: list[str], env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-m', *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


class Collector:
    """Records the predictor's outputs and the real camera frames (decoded like the node decodes them)."""

    def __init__(self, domain: int, size: tuple[int, int]):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image
        from std_msgs.msg import String

        from msg_adapters import image_to_numpy, stamp_to_ns

        from .data.decode import decode_color, decode_depth

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('rodyn_demo_collector', context=self.ctx)
        self.real: dict[int, dict] = defaultdict(dict)
        self.imagined: dict[str, dict[int, list]] = defaultdict(lambda: defaultdict(list))
        self.infos: list[dict] = []
        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(String, C.ROLLOUT_INFO_TOPIC, lambda m: self.infos.append(json.loads(m.data)),
                                      qos)
        for key in ('image', 'depth', 'mask'):
            self.node.create_subscription(
                Image, C.FUTURE_TOPICS[key],
                lambda m, k=key: self.imagined[k][stamp_to_ns(m.header.stamp)].append(image_to_numpy(m)), qos)
        self.node.create_subscription(
            Image, C.COLOR_TOPIC,
            lambda m: self.real[stamp_to_ns(m.header.stamp)].update(rgb=decode_color(m, size)[0]), qos)
        self.node.create_subscription(
            Image, C.DEPTH_TOPIC,
            lambda m: self.real[stamp_to_ns(m.header.stamp)].update(depth=decode_depth(m, size)[0]), qos)
        self.exe = SingleThreadedExecutor(context=self.ctx)
        self.exe.add_node(self.node)
        self.running = True
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while self.running:
            self.exe.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self.running = False
        self.thread.join(timeout=2)
        self.node.destroy_node()
        self.ctx.try_shutdown()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog='rodyn-demo', description=__doc__.split('\n')[0])
    p.add_argument('--out', default='out/demo', help='output folder (replaced)')
    p.add_argument('--checkpoint', help='world-model checkpoint (default: the bundled one)')
    p.add_argument('--loops', type=int, default=3, help='times the sample bag is played')
    p.add_argument('--rate', type=float, default=0.25,
                   help='playback speed: the 1.3 s sample is short, slower playback gives more rollouts per pass')
    args = p.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    try:
        ckpt = args.checkpoint or str(model_path('default/world_model'))
        mask_ckpt = str(model_path('default/mask_net'))
    except FileNotFoundError as exc:
        print(f'demo: {exc}\nTrain one with the commands in docs/guide.md ("Default checkpoint").', file=sys.stderr)
        return 2

    from .config import load_config
    from .data.bag2dataset import Bag2DatasetConfig, convert
    from .eval import metrics
    from .paths import config_path

    print('[1/3] bag2dataset on the sample bag (320x240 @ 40 Hz RealSense + A1 topics) -> 64x64 clips @ 20 Hz')
    cfg = load_config(Bag2DatasetConfig, config_path('bag2dataset.yaml'), {'rate_hz': 20.0, 'workers': 1})
    t = time.perf_counter()
    (report,) = convert([SAMPLE_BAG], out / 'clips.zarr', cfg, progress=False)
    print(report.summary())
    print(f'      converted in {time.perf_counter() - t:.2f} s')

    print(f'[2/3] player -> predictor ({ckpt}) over DDS, {args.loops} pass(es) of the bag at {args.rate}x')
    domain = 100 + os.getpid() % 100
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'PYTHONUNBUFFERED': '1', 'PYTHONPATH': str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', '')}
    col = Collector(domain, (64, 64))
    pred = _spawn(['rodyn_ros.nodes.predictor', '--ros-args', '-p', f'checkpoint:={ckpt}', '-p',
                   f'mask_checkpoint:={mask_ckpt}', '-p', 'horizon:=8', '-p', 'samples:=1', '-p', 'trigger:=plan',
                   '-p', 'temperature:=0.0', '-p', 'max_obs_age_s:=10.0', '-p', 'max_request_age_s:=10.0'], env)
    try:
        time.sleep(4.0)
        if pred.poll() is not None:
            print(_stop(pred), file=sys.stderr)
            return 1
        for _ in range(args.loops):
            player = _spawn(['rodyn_ros.nodes.player', str(SAMPLE_BAG), '--start-delay', '1.0', '--rate',
                             str(args.rate)], env)
            player.communicate(timeout=120)
        time.sleep(3.0)
    finally:
        pred_log = _stop(pred)
        col.close()
    (out / 'predictor.log').write_text(pred_log)
    if not col.infos:
        print('demo: the predictor published no rollout; its log:\n' + pred_log[-3000:], file=sys.stderr)
        return 1

    print('[3/3] imagined vs real future frames')
    scores = defaultdict(list)
    rows = []
    from .viz import crop_upscaled, frame_tile, grid, save_png, work_area_box

    gif = []
    for info in col.infos:
        stamps = info['stamps_ns']
        base = info['base_stamp_ns']
        if not all(s in col.real and 'depth' in col.real[s] for s in stamps) or base not in col.real:
            continue
        if not all(len(col.imagined['image'].get(s, [])) for s in stamps):
            continue
        real_rgb = np.stack([col.real[s]['rgb'] for s in stamps])
        real_depth = np.stack([col.real[s]['depth'] for s in stamps])
        fake_rgb = np.stack([col.imagined['image'][s][-1] for s in stamps])
        fake_depth = np.stack([col.imagined['depth'][s][-1] for s in stamps])
        fake_mask = np.stack([col.imagined['mask'][s][-1] for s in stamps])
        last = np.repeat(col.real[base]['rgb'][None], len(stamps), 0)
        tr, tf, tl = torch.from_numpy(real_rgb), torch.from_numpy(fake_rgb), torch.from_numpy(last)
        scores['psnr'].append(float(metrics.psnr(tf, tr).mean()))
        scores['ssim'].append(float(metrics.ssim(tf, tr).mean()))
        scores['absrel'].append(float(np.nanmean(metrics.depth_errors(torch.from_numpy(fake_depth),
                                                                      torch.from_numpy(real_depth))['absrel'])))
        scores['copy_last_psnr'].append(float(metrics.psnr(tl, tr).mean()))
        scores['latency'].append(info['latency_s'])
        if len(rows) < 8:
            vals = real_depth[np.isfinite(real_depth)]
            rng = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
            # the same work-area box (around the imagined tool) for both rows, 2x: the objects are a few pixels
            box = work_area_box(fake_mask, real_rgb.shape[1] // 2)
            zoom = real_rgb.shape[1]
            rows.append(np.concatenate([frame_tile(real_rgb[j], real_depth[j], None, rng) for j in (0, 3, 7)]
                                       + [crop_upscaled(real_rgb[j], box, zoom) for j in (0, 3, 7)], 1))
            rows.append(np.concatenate([frame_tile(fake_rgb[j], fake_depth[j], fake_mask[j], rng) for j in (0, 3, 7)]
                                       + [crop_upscaled(fake_rgb[j], box, zoom) for j in (0, 3, 7)], 1))
            gif.append([np.concatenate([real_rgb[j], fake_rgb[j]], 0) for j in range(len(stamps))])
    lat = np.array([i['latency_s'] for i in col.infos])
    print(f'      {len(col.infos)} rollouts published; {len(scores["psnr"])} fully matched to real future frames')
    print(f'      rollout latency (8 frames, 64x64, batch 1, in the node): p50 {np.percentile(lat, 50) * 1e3:.0f} ms, '
          f'p95 {np.percentile(lat, 95) * 1e3:.0f} ms')
    if scores['psnr']:
        print(f'      imagined vs real: PSNR {np.mean(scores["psnr"]):.2f} dB, SSIM {np.mean(scores["ssim"]):.3f}, '
              f'depth AbsRel {np.nanmean(scores["absrel"]):.3f}; copy-last-frame PSNR '
              f'{np.mean(scores["copy_last_psnr"]):.2f} dB on the same frames')
        png = save_png(out / 'rollouts.png', grid(rows), scale=2)
        from PIL import Image

        frames = [Image.fromarray(np.concatenate([g[t] for g in gif[:4]], 1)).resize((128 * min(4, len(gif)), 256),
                                                                                     Image.NEAREST)
                  for t in range(len(gif[0]))]
        frames[0].save(out / 'rollout.gif', save_all=True, append_images=frames[1:], duration=250, loop=0)
        print(f'      {png} (pairs of rows: real future | imagined; frames +1, +4, +8, then the work area '
              f'around the tool at 2x; the bag has no real mask) and {out / "rollout.gif"}')
    (out / 'demo.json').write_text(json.dumps({k: float(np.nanmean(v)) for k, v in scores.items()}, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
