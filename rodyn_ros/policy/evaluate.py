"""`rodyn eval-policy`: a trained policy closed loop in Meta-World (MetaWorldPixelEnv) on layouts disjoint
from its demonstrations; success = info['success'] at any step; the success rate with a Wilson 95% interval,
written to results.json and printed as a table.

Layouts: episode i of `--seed-base S` uses layout seed 2 (S x 100000 + i) + 1, the seed `rodyn sim --seed S`
gives its i-th validation episode (EpisodeSpec.seed). The demos of `rodyn sim --seed 1` have seeds
2 (100000 + i) (+1 for validation), so any S != 1 is disjoint from them; the layout seeds of the demos are
read from the DP3 store's episode uids when the checkpoint has them, and an overlap is refused.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ..data.point_cloud import Workspace, camera_pose_from_row, observation_cloud
from .checkpoint import load_policy
from .model import PointCloudPolicy

log = logging.getLogger(__name__)

Z95 = 1.959963984540054
SIM_DT_S = 0.0125      # Meta-World's control step (rodyn_ros.sim.scene.SIM_DT_S; not imported: no sim import here)


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (no continuity correction); (0, 1) for n = 0."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f'need 0 <= successes <= n, got {successes} of {n}')
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def layout_seeds(seed_base: int, episodes: int) -> list[int]:
    """Layout seeds of `rodyn sim --seed seed_base`'s validation episodes 0..episodes-1 (EpisodeSpec.seed)."""
    if seed_base < 0 or not 1 <= episodes < 100_000:
        raise ValueError(f'need seed_base >= 0 and 1 <= episodes < 100000, got {seed_base}, {episodes}')
    return [2 * (seed_base * 100_000 + i) + 1 for i in range(episodes)]


def demo_layout_seeds(observation: dict[str, Any]) -> set[int]:
    """Layout seeds of the sim episodes the policy was trained on (real or imagined from them), from the
    DP3 export's per-episode uids ('metaworld:TASK:SEED', 'imagined:metaworld:TASK:SEED:...')."""
    seeds = set()
    for ep in (observation.get('data_attrs') or {}).get('episodes', []) or []:
        m = re.search(r'metaworld:[^:]+:(\d+)', str(ep.get('uid', '')) if isinstance(ep, dict) else '')
        if m:
            seeds.add(int(m.group(1)))
    return seeds


# -- executing actions --------------------------------------------------------------------------------------
@dataclass
class Executor:
    """Turns one predicted action into the env's 4-D Meta-World delta action.

    4-D actions (export-dp3's default `mw_action`: the mean Meta-World action between two frames) are
    applied as they are, held for the frame. 8-D actions (the world model's absolute EE target: next pose +
    gripper) are tracked: xyz by a proportional step toward the target from the measured hand position,
    `gain * (target - hand) / (0.01 m * action_repeat)` clipped to [-1, 1] (Meta-World moves its mocap
    0.01 m per control step per unit action), orientation ignored (Meta-World's hand has none to command),
    gripper effort `gripper_gain * (0.7 - g) / 0.3` clipped (effort -1 holds the fingers open at g = 1.0,
    +1 closes them to 0.4; the gain keeps a grasp closed where the fingers stop on the object). The gains are
    those that replay the demos' recorded 8-D actions open loop to success (docs/imitation_experiment.md).
    """
    action_dim: int
    action_repeat: int = 4
    gain: float = 0.7
    gripper_gain: float = 3.0

    def __post_init__(self) -> None:
        if self.action_dim not in (4, 8):
            raise ValueError(f'the policy predicts {self.action_dim}-D actions; Meta-World takes the 4-D delta '
                             'action (mw_action) or the 8-D absolute EE action (x, y, z, quaternion, gripper)')

    def __call__(self, action: np.ndarray, ee_state: np.ndarray) -> np.ndarray:
        action = np.asarray(action, np.float64)
        if self.action_dim == 4:
            return np.clip(action, -1.0, 1.0).astype(np.float32)
        out = np.empty(4, np.float32)
        out[:3] = np.clip(self.gain * (action[:3] - ee_state[:3]) / (0.01 * self.action_repeat), -1.0, 1.0)
        out[3] = np.clip(self.gripper_gain * (0.7 - action[7]) / 0.3, -1.0, 1.0)
        return out


# -- observations -------------------------------------------------------------------------------------------
class Observer:
    """The policy's inputs from the env's observations: the EE state and, for point-cloud policies, the cloud
    of the frame (the DP3 export's recipe: workspace crop, farthest-point sampling to the trained N), for the
    newest `n_obs_steps` frames, the first frame repeated before the episode's start (the training windows'
    edge padding)."""

    def __init__(self, policy: PointCloudPolicy, observation: dict[str, Any]):
        cfg = policy.cfg
        attrs = observation.get('data_attrs') or {}
        ws = attrs.get('workspace')
        self.workspace = Workspace(ws['box_min'], ws['box_max']) if isinstance(ws, dict) else Workspace()
        self.n_points, self.n_obs = cfg.n_points, cfg.n_obs_steps
        self.points = cfg.use_point_cloud
        self.frames: list[tuple[np.ndarray, np.ndarray | None]] = []

    def reset(self) -> None:
        self.frames = []

    def add(self, obs: dict[str, np.ndarray], info: dict[str, Any], seed: Sequence[int]) -> None:
        cloud = None
        if self.points:
            pos, rot = camera_pose_from_row(info['camera_pose'])
            cloud = observation_cloud(obs['rgb'], obs['depth'], info['intrinsics'], pos, rot, self.workspace,
                                      self.n_points, np.random.default_rng(list(seed)))
        self.frames.append((np.asarray(obs['ee_state'], np.float32), cloud))

    def inputs(self, device) -> tuple[torch.Tensor, torch.Tensor | None]:
        if not self.frames:
            raise RuntimeError('no observation yet: add() the reset observation first')
        window = [self.frames[0]] * max(0, self.n_obs - len(self.frames)) + self.frames[-self.n_obs:]
        state = torch.from_numpy(np.stack([s for s, _ in window]))[None].to(device)
        cloud = torch.from_numpy(np.stack([c for _, c in window]))[None].to(device) if self.points else None
        return state, cloud


# -- the closed loop ----------------------------------------------------------------------------------------
def run_episode(env, policy: PointCloudPolicy, observer: Observer, executor: Executor, layout_seed: int,
                max_frames: int, device) -> dict[str, Any]:
    """One episode from layout `layout_seed`; stops at the first success (success at any step) or after
    `max_frames` env steps. The policy looks every n_action_steps frames."""
    obs, info = env.reset(seed=layout_seed)
    observer.reset()
    observer.add(obs, info, (layout_seed, 0))
    gen = torch.Generator().manual_seed(layout_seed)
    t, success_at, inferences = 0, None, 0
    while t < max_frames and success_at is None:
        state, cloud = observer.inputs(device)
        chunk = policy.act(state, cloud, generator=gen)[0].cpu().numpy()
        inferences += 1
        for a in chunk:
            obs, _, _, truncated, info = env.step(executor(a, obs['ee_state']))
            t += 1
            observer.add(obs, info, (layout_seed, t))
            if info['success']:
                success_at = t
                break
            if t >= max_frames or truncated:
                break
    return {'layout_seed': layout_seed, 'success': success_at is not None, 'success_frame': success_at,
            'frames': t, 'inferences': inferences}


def evaluate(checkpoint: str | Path, task: str, episodes: int = 50, seed_base: int = 1000, max_frames: int = 100,
             out: str | Path | None = None, progress: bool = True, device: str = 'cpu',
             executor_gain: float = 0.7, gripper_gain: float = 3.0) -> dict[str, Any]:
    """Closed-loop success of a policy checkpoint on `episodes` layouts of `task`; writes out/results.json."""
    from ..sim.gym_env import MetaWorldPixelEnv  # the sim extra only here

    policy, meta = load_policy(checkpoint, device)
    observation = meta['config'].get('observation', {})
    attrs = observation.get('data_attrs') or {}
    seeds = layout_seeds(seed_base, episodes)
    overlap = sorted(set(seeds) & demo_layout_seeds(observation))
    if overlap:
        raise ValueError(f'layout seeds {overlap[:5]} of --seed-base {seed_base} are demo layouts of this policy; '
                         'choose another --seed-base')
    trained_tasks = sorted({ep.get('task') for ep in attrs.get('episodes', []) if isinstance(ep, dict)} - {None})
    if trained_tasks and task not in trained_tasks:
        log.warning('evaluating on %s; the policy was trained on %s', task, trained_tasks)
    rate = float(attrs.get('rate_hz') or 20.0)
    repeat = round(1.0 / (rate * SIM_DT_S))
    res = attrs.get('resolution') or [64, 64]
    if max_frames * repeat > 500:
        raise ValueError(f'max_frames x {repeat} control steps per frame must be <= 500 (Meta-World), got '
                         f'{max_frames}')
    executor = Executor(policy.cfg.action_dim, repeat, executor_gain, gripper_gain)
    observer = Observer(policy, observation)
    env = MetaWorldPixelEnv(task, resolution=int(res[0]), action_repeat=repeat, horizon=max_frames, seed=seeds[0])
    rows = []
    t0 = time.perf_counter()
    try:
        bar = tqdm(seeds, desc=f'eval {task}', unit='ep', disable=not progress)
        for s in bar:
            rows.append(run_episode(env, policy, observer, executor, s, max_frames, device))
            bar.set_postfix(success=f'{sum(r["success"] for r in rows)}/{len(rows)}')
        bar.close()
    finally:
        env.close()
    k = sum(r['success'] for r in rows)
    lo, hi = wilson_interval(k, len(rows))
    result = {
        'checkpoint': str(checkpoint), 'task': task, 'episodes': len(rows), 'successes': k,
        'success_rate': k / len(rows), 'wilson95': [lo, hi], 'seed_base': seed_base, 'layout_seeds': seeds,
        'max_frames': max_frames, 'control_steps_per_frame': repeat,
        'action_space': 'mw_action (4-D Meta-World delta)' if policy.cfg.action_dim == 4
                        else 'absolute EE target (8-D), tracked by the executor',
        'executor': {'gain': executor_gain, 'gripper_gain': gripper_gain} if policy.cfg.action_dim == 8 else None,
        'policy': {'head': policy.cfg.head, 'use_point_cloud': policy.cfg.use_point_cloud,
                   'steps': meta.get('extra', {}).get('steps'), 'sources': observation.get('sources')},
        'seconds': time.perf_counter() - t0, 'per_episode': rows,
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / 'results.json').write_text(json.dumps(result, indent=2))
    return result


def format_table(results: Sequence[dict[str, Any]], label: str = 'policy') -> str:
    lines = [f'| {label} | task | success | rate | Wilson 95% |', '| --- | --- | --- | --- | --- |']
    for r in results:
        lo, hi = r['wilson95']
        lines.append(f'| {r.get("label", Path(r["checkpoint"]).name)} | {r["task"]} | {r["successes"]}/{r["episodes"]} '
                     f'| {r["success_rate"]:.2f} | [{lo:.2f}, {hi:.2f}] |')
    return '\n'.join(lines)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn eval-policy', description=__doc__.split('\n')[0])
    p.add_argument('--checkpoint', required=True, help='policy checkpoint prefix (rodyn train-policy --out)')
    p.add_argument('--task', required=True, help='Meta-World task, e.g. push')
    p.add_argument('--episodes', type=int, default=50, help='layouts evaluated (one episode each)')
    p.add_argument('--seed-base', type=int, default=1000,
                   help='layout seeds 2 (S x 100000 + i) + 1; any S other than the demos\' rodyn sim --seed')
    p.add_argument('--max-frames', type=int, default=100, help='env steps (frames) per episode at most')
    p.add_argument('--out', help='folder for results.json')
    p.add_argument('--device', default='cpu')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    from ..sim.scene import SimUnavailable

    try:
        result = evaluate(args.checkpoint, args.task, args.episodes, args.seed_base, args.max_frames, args.out,
                          progress=not args.no_progress, device=args.device)
    except (ValueError, SimUnavailable) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    print(format_table([result]))
    if args.out:
        print(f'results: {Path(args.out) / "results.json"}')
    return 0
