"""`rodyn mbrl`: an MBPO-style loop with the world model as a learned simulator, and a real-only baseline.

A DrQ-v2-style agent acts in the real `MetaWorldPixelEnv`; every `imagination.every` real frames it branches
`imagination.rollouts` imagined rollouts of `imagination.horizon` steps from real replay states (the T0 real
frames up to the state are the world model's context) with its current noisy policy through the world-model env
(4-D delta adapter, the reward head's rewards); each update's batch takes `imagination.ratio` of its transitions
from the imagined replay. The world model is optionally fine-tuned on windows of the real replay. The success
rate of the deterministic policy on fixed held-out layouts is measured every `eval.every` frames, for this run
and for the same agent trained on real transitions only (same seeds): curves.csv, learning_curve.png,
summary.json. See docs/mbrl.md.
"""
from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ..config import ConfigError, load_config, to_dict
from ..model.checkpoint import CheckpointError
from .drqv2 import DrQConfig, DrQV2Agent
from .replay import Episode, EpisodeReplay, append_frame, frame_obs, mixed_batch, pixel_channels, stack_pixels

log = logging.getLogger(__name__)

CSV_FIELDS = ['run', 'task', 'seed', 'frames', 'success_rate', 'mean_return', 'updates', 'imagined_transitions',
              'finetune_steps', 'wall_s']


@dataclass
class ImaginationConfig:
    enabled: bool = True
    start_frames: int = 4000
    every: int = 200
    rollouts: int = 32
    horizon: int = 10
    ratio: float = 0.5
    capacity: int = 100_000
    temperature: float = 1.0
    top_k: int | None = 100
    position_gain: float = 1.0


@dataclass
class FinetuneConfig:
    enabled: bool = False
    start_frames: int = 4000
    every: int = 10
    steps: int = 1
    batch: int = 8
    future_frames: int = 4
    lr: float = 1e-5
    reward_weight: float = 1.0


@dataclass
class EvalConfig:
    every: int = 10_000
    episodes: int = 10
    layout_base_seed: int = 13


@dataclass
class MBRLConfig:
    task: str = 'drawer-open'
    checkpoint: str = 'models/default/world_model'
    seed: int = 0
    train_layout_seed: int = 1_000_000
    total_frames: int = 100_000
    episode_horizon: int = 100
    action_repeat: int = 4
    seed_frames: int = 4000
    frame_stack: int = 3
    use_depth: bool = True
    replay_capacity: int = 1_000_000
    nstep: int = 3
    batch_size: int = 256
    update_every: int = 2
    agent: DrQConfig = field(default_factory=DrQConfig)
    imagination: ImaginationConfig = field(default_factory=ImaginationConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    baseline: bool = True
    device: str = 'cpu'
    threads: int = 0
    out: str = 'out/mbrl'

    def __post_init__(self) -> None:
        im = self.imagination
        if self.total_frames < 1 or self.episode_horizon < 2 or self.batch_size < 1 or self.update_every < 1:
            raise ConfigError('need total_frames >= 1, episode_horizon >= 2, batch_size >= 1, update_every >= 1')
        if not 0.0 <= im.ratio <= 1.0:
            raise ConfigError(f'imagination.ratio must be in [0, 1], got {im.ratio}')
        if im.enabled and (im.rollouts < 1 or im.horizon < 1 or im.every < 1):
            raise ConfigError('imagination needs rollouts >= 1, horizon >= 1, every >= 1')
        if self.eval.every < 1 or self.eval.episodes < 1:
            raise ConfigError('eval needs every >= 1 and episodes >= 1')
        if self.finetune.enabled and (self.finetune.every < 1 or self.finetune.batch < 1):
            raise ConfigError('finetune needs every >= 1 and batch >= 1')


def eval_seeds(cfg: MBRLConfig) -> list[int]:
    """The fixed evaluation layouts: rodyn sim's validation-style seeds of base eval.layout_base_seed."""
    from ..sim.record import EpisodeSpec
    return [EpisodeSpec('', i, 'val').seed(cfg.eval.layout_base_seed) for i in range(cfg.eval.episodes)]


# -- evaluation ---------------------------------------------------------------------------------------------------
def evaluate(agent: DrQV2Agent, env, seeds: list[int], cfg: MBRLConfig, step: int) -> tuple[float, float]:
    """(success rate, mean return) of the deterministic policy, one episode per layout seed; success = Meta-World's
    success at any frame."""
    solved, returns = [], []
    for s in seeds:
        obs, _ = env.reset(seed=s)
        ep = Episode()
        append_frame(ep, obs)
        total, ok = 0.0, False
        for t in range(env.horizon):
            a = agent.act(stack_pixels(ep, t, cfg.frame_stack, cfg.use_depth)[None], ep.state[t][None], step,
                          eval_mode=True)[0]
            obs, r, term, trunc, info = env.step(a)
            append_frame(ep, obs)
            total += r
            ok |= bool(info['success'])
            if term or trunc:
                break
        solved.append(ok)
        returns.append(total)
    return float(np.mean(solved)), float(np.mean(returns))


# -- imagination --------------------------------------------------------------------------------------------------
class Imagination:
    """Branched imagined rollouts through the world-model env (batched: one env of `rollouts` episodes)."""

    def __init__(self, model, cfg: MBRLConfig):
        from ..envs.world_model_env import MetaWorldDeltaVectorAction, WorldModelVectorEnv
        im = cfg.imagination
        self.model, self.cfg = model, cfg
        self.t0 = model.context_frames
        venv = WorldModelVectorEnv(model, num_envs=im.rollouts, horizon=im.horizon, temperature=im.temperature,
                                   top_k=im.top_k, autoreset_mode='Disabled')
        self.venv = MetaWorldDeltaVectorAction(venv, stride=cfg.action_repeat, position_gain=im.position_gain)
        self.reward_available = venv.reward_available

    def rollout(self, agent: DrQV2Agent, real: EpisodeReplay, imagined: EpisodeReplay, step: int,
                rng: np.random.Generator) -> int:
        """One round: branch, imagine, store; returns the imagined transitions added."""
        im, cfg = self.cfg.imagination, self.cfg
        points = real.branch_points(im.rollouts, self.t0, rng)
        obs, _ = self.venv.reset(seed=int(rng.integers(0, 2 ** 31 - 1)),
                                 options={'context': real.context(points, self.t0)})
        frames = [real.stack_prefix(e, t) + [frame_obs(real.episodes[e], t)] for e, t in points]
        first = [len(f) - 1 for f in frames]
        eps = []
        for f in frames:
            ep = Episode()
            for o in f:
                append_frame(ep, o)
            eps.append(ep)
        actions = [[np.zeros(4, np.float32)] * n for n in first]
        rewards = [[0.0] * n for n in first]
        self.model.eval()
        for _ in range(im.horizon):
            pix = np.stack([stack_pixels(ep, len(ep) - 1, cfg.frame_stack, cfg.use_depth) for ep in eps])
            state = np.stack([ep.state[-1] for ep in eps])
            a = agent.act(pix, state, step, eval_mode=False)
            obs, r, _, _, _ = self.venv.step(a)
            for i, ep in enumerate(eps):
                o = {k: v[i] for k, v in obs.items()}
                append_frame(ep, o)
                frames[i].append(o)
                actions[i].append(a[i])
                rewards[i].append(float(r[i]))
        for i in range(len(eps)):
            imagined.add_episode(frames[i], np.stack(actions[i]), np.asarray(rewards[i]), first_sample=first[i])
        return im.rollouts * im.horizon


class _Windows:
    """Real-replay windows in the shape `encode_windows` reads (a ClipDataset's keys, lengths and items)."""

    def __init__(self, items: list[dict[str, np.ndarray]], context_frames: int):
        self.items, self.context_frames = items, context_frames
        self.window = len(items[0]['rgb'])
        self.keys = list(items[0])

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return self.items[i]


class Finetuner:
    """World-model fine-tuning on the real replay: the transformer's token cross-entropy (+ reward MSE) on
    windows of T0 + future_frames real frames, the tokenizer frozen (as `rodyn train-ar`)."""

    def __init__(self, model, cfg: FinetuneConfig, device):
        self.model, self.cfg, self.device = model, cfg, device
        self.opt = torch.optim.AdamW(model.transformer.parameters(), lr=cfg.lr, weight_decay=0.0)
        self.steps, self.last_loss = 0, None

    def step(self, real: EpisodeReplay, rng: np.random.Generator) -> float:
        from ..model.token_windows import batch_from, encode_windows
        t0 = self.model.context_frames
        items = real.windows(self.cfg.batch, t0 + self.cfg.future_frames, rng)
        tr = self.model.transformer
        arrays = encode_windows(self.model.tokenizer, _Windows(items, t0), tr.cfg.mask_size, len(items), self.device,
                                False, 'finetune')
        b = batch_from(arrays, np.arange(len(items)), self.device)
        tr.train()
        res = tr(b['ctx_ids'], b['dyn_ids'], b['actions'], b['masks'], b.get('rewards'))
        loss = res['ce'] + (self.cfg.reward_weight * res['reward'] if 'reward' in res else 0.0)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(tr.parameters(), 1.0)
        self.opt.step()
        self.model.eval()
        self.steps += 1
        self.last_loss = float(loss.detach())
        return self.last_loss


# -- one run ------------------------------------------------------------------------------------------------------
def train_agent(cfg: MBRLConfig, run: str, model=None, progress: bool = True, on_eval=None,
                resolution: int = 64) -> dict[str, Any]:
    """One training run ('mbrl': with imagination when cfg.imagination.enabled; 'real_only': without) at
    `resolution` (the world model's); returns the eval rows and counters. `on_eval(row)` is called after every
    evaluation."""
    from ..sim.gym_env import MetaWorldPixelEnv

    use_imagination = run == 'mbrl' and cfg.imagination.enabled
    if (use_imagination or (run == 'mbrl' and cfg.finetune.enabled)) and model is None:
        raise ValueError('the mbrl run needs a world model')
    device = torch.device(cfg.device)
    rng = np.random.default_rng(cfg.seed)
    res = int(model.tokenizer.cfg.resolution) if model is not None else resolution
    env = MetaWorldPixelEnv(cfg.task, resolution=res, action_repeat=cfg.action_repeat, horizon=cfg.episode_horizon)
    eval_env = MetaWorldPixelEnv(cfg.task, resolution=res, action_repeat=cfg.action_repeat,
                                 horizon=cfg.episode_horizon)
    seeds = eval_seeds(cfg)
    gamma = cfg.agent.gamma
    real = EpisodeReplay(cfg.replay_capacity, cfg.frame_stack, cfg.nstep, gamma, cfg.use_depth)
    imagined = (EpisodeReplay(cfg.imagination.capacity, cfg.frame_stack, cfg.nstep, gamma, cfg.use_depth)
                if use_imagination else None)
    agent = DrQV2Agent(pixel_channels(cfg.frame_stack, cfg.use_depth), res, 8, 4, cfg.agent, cfg.seed, device)
    imag = Imagination(model, cfg) if use_imagination else None
    tuner = Finetuner(model, cfg.finetune, device) if run == 'mbrl' and cfg.finetune.enabled else None
    rows: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    timing = {'real_env': 0.0, 'updates': 0.0, 'imagination': 0.0, 'finetune': 0.0, 'eval': 0.0}
    imagined_n, last_update = 0, {}

    def do_eval(frame: int) -> None:
        t = time.perf_counter()
        rate, ret = evaluate(agent, eval_env, seeds, cfg, frame)
        timing['eval'] += time.perf_counter() - t
        row = {'run': run, 'task': cfg.task, 'seed': cfg.seed, 'frames': frame, 'success_rate': rate,
               'mean_return': round(ret, 3), 'updates': agent.updates, 'imagined_transitions': imagined_n,
               'finetune_steps': tuner.steps if tuner else 0, 'wall_s': round(time.perf_counter() - t_start, 1)}
        rows.append(row)
        if on_eval is not None:
            on_eval(row)

    try:
        obs, _ = env.reset(seed=cfg.train_layout_seed + cfg.seed)   # then the next layouts of its stream
        real.start_episode(obs)
        do_eval(0)
        bar = tqdm(total=cfg.total_frames, desc=f'{run} {cfg.task}', unit='frame', disable=not progress)
        for frame in range(1, cfg.total_frames + 1):
            t = time.perf_counter()
            ep = real.episodes[-1]
            if frame <= cfg.seed_frames:
                a = rng.uniform(-1.0, 1.0, 4).astype(np.float32)
            else:
                o = real.observation(ep, len(ep) - 1)
                a = agent.act(o['pixels'][None], o['state'][None], frame, eval_mode=False)[0]
            obs, r, term, trunc, _ = env.step(a)
            real.add(a, r, obs)
            if term or trunc:
                obs, _ = env.reset()
                real.start_episode(obs)
            timing['real_env'] += time.perf_counter() - t
            if imag is not None and frame >= cfg.imagination.start_frames and frame % cfg.imagination.every == 0:
                t = time.perf_counter()
                imagined_n += imag.rollout(agent, real, imagined, frame, rng)
                timing['imagination'] += time.perf_counter() - t
            if tuner is not None and frame >= cfg.finetune.start_frames and frame % cfg.finetune.every == 0:
                t = time.perf_counter()
                for _ in range(cfg.finetune.steps):
                    tuner.step(real, rng)
                timing['finetune'] += time.perf_counter() - t
            if frame > cfg.seed_frames and frame % cfg.update_every == 0 and len(real) > 0:
                t = time.perf_counter()
                ratio = cfg.imagination.ratio if imagined is not None else 0.0
                last_update = agent.update(mixed_batch(real, imagined, cfg.batch_size, ratio, rng), frame)
                timing['updates'] += time.perf_counter() - t
            if frame % cfg.eval.every == 0 or frame == cfg.total_frames:
                do_eval(frame)
                bar.set_postfix(success=f'{rows[-1]["success_rate"]:.2f}')
            bar.update()
        bar.close()
    finally:
        env.close()
        eval_env.close()
    return {'rows': rows, 'updates': agent.updates, 'imagined_transitions': imagined_n,
            'finetune_steps': tuner.steps if tuner else 0, 'real_frames': cfg.total_frames,
            'seconds': {k: round(v, 1) for k, v in timing.items()} | {
                'total': round(time.perf_counter() - t_start, 1)},
            'last_update': last_update, 'last_finetune_loss': tuner.last_loss if tuner else None,
            'reward_available': imag.reward_available if imag else None, 'resolution': res,
            'reward_mean': {'real': replay_reward_mean(real),
                            'imagined': replay_reward_mean(imagined) if imagined is not None else None}}


def replay_reward_mean(replay: EpisodeReplay) -> float | None:
    """Mean per-frame reward over the sampleable transitions of a replay (None when empty)."""
    r = [x for ep in replay.episodes for x in ep.reward[ep.first_sample:]]
    return round(float(np.mean(r)), 3) if r else None


# -- learning curve -----------------------------------------------------------------------------------------------
def plot_curves(rows: list[dict[str, Any]], path: str | Path, title: str = '') -> Path:
    """A PNG of success rate vs real frames, one line per run."""
    from ..viz import line_chart, save_png

    runs = list(dict.fromkeys(r['run'] for r in rows))
    series = {run: [(r['frames'], r['success_rate']) for r in rows if r['run'] == run] for run in runs}
    return save_png(path, line_chart(series, title or 'eval success rate', 'real frames', y_range=(0.0, 1.0)))


def run_mbrl(cfg: MBRLConfig, progress: bool = True) -> dict[str, Any]:
    """The MBRL run and (with cfg.baseline) the real-only baseline; writes curves.csv, learning_curve.png and
    summary.json under cfg.out and returns the summary."""
    from ..envs.world_model_env import frame_stride
    from ..model.checkpoint_kinds import load_world_model
    from ..paths import checkpoint_path
    from ..sim.scene import canonical_task, scripted_tasks

    if canonical_task(cfg.task) not in scripted_tasks():   # before any output, model or episode
        raise ConfigError(f'unknown task {cfg.task!r}; tasks with a scripted policy: {", ".join(scripted_tasks())}')
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    needs_model = cfg.imagination.enabled or cfg.finetune.enabled
    model = load_world_model(checkpoint_path(cfg.checkpoint), cfg.device) if needs_model else None
    if model is not None:
        stride = frame_stride(model.data_info.get('rate_hz'))
        if stride != cfg.action_repeat:
            raise ConfigError(f'action_repeat {cfg.action_repeat} must equal the world model\'s frame stride '
                              f'{stride} (its rate_hz {model.data_info.get("rate_hz")})')
        if model.transformer.reward is None:
            log.warning('%s has no reward head: imagined rewards are all 0.0', cfg.checkpoint)
    csv_path = out / 'curves.csv'
    with csv_path.open('w', newline='') as f:
        csv.DictWriter(f, CSV_FIELDS).writeheader()

    def append(row: dict[str, Any]) -> None:
        with csv_path.open('a', newline='') as f:
            csv.DictWriter(f, CSV_FIELDS).writerow(row)

    res = int(model.tokenizer.cfg.resolution) if model is not None else 64
    runs = {'mbrl': train_agent(cfg, 'mbrl', model, progress, append, res)}
    if cfg.baseline:
        runs['real_only'] = train_agent(replace(cfg, imagination=replace(cfg.imagination, enabled=False)),
                                        'real_only', None, progress, append, res)
    rows = [r for v in runs.values() for r in v['rows']]
    plot_curves(rows, out / 'learning_curve.png', f'{cfg.task}: eval success rate ({cfg.eval.episodes} layouts)')
    summary = {'config': to_dict(cfg), 'eval_layout_seeds': eval_seeds(cfg),
               'runs': {k: {kk: vv for kk, vv in v.items() if kk != 'rows'} | {'final': v['rows'][-1]}
                        for k, v in runs.items()}}
    (out / 'summary.json').write_text(json.dumps(summary, indent=2))
    return summary


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn mbrl', description=__doc__.split('\n')[0])
    p.add_argument('--config', required=True, help='YAML: config/mbrl_cpu.yaml (this CPU), config/mbrl_gpu.yaml')
    p.add_argument('--out', help='output folder (overrides the config)')
    p.add_argument('--task', help='Meta-World task (overrides the config)')
    p.add_argument('--seed', type=int, help='agent seed (overrides the config)')
    p.add_argument('--checkpoint', help='world-model checkpoint prefix (overrides the config)')
    p.add_argument('--device', help='torch device (overrides the config)')
    p.add_argument('--no-baseline', action='store_true', help='skip the real-only baseline run')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    over = {k: v for k, v in (('out', args.out), ('task', args.task), ('seed', args.seed),
                              ('checkpoint', args.checkpoint), ('device', args.device)) if v is not None}
    if args.no_baseline:
        over['baseline'] = False
    try:
        cfg = load_config(MBRLConfig, args.config, over)
        summary = run_mbrl(cfg, progress=not args.no_progress)
    except (ConfigError, CheckpointError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    for name, r in summary['runs'].items():
        f = r['final']
        print(f'{name}: success {f["success_rate"]:.2f} (mean return {f["mean_return"]:.1f}) after {f["frames"]} '
              f'real frames, {r["updates"]} updates, {r["imagined_transitions"]} imagined transitions, '
              f'{r["seconds"]["total"]:.0f} s')
    print(f'wrote {Path(summary["config"]["out"]) / "curves.csv"} and learning_curve.png')
    return 0
