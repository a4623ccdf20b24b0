"""`rodyn eval-ranking`: do imagined returns rank real behaviour? Scripted-policy episodes with action noise
in the real simulator, the same actions replayed in the world-model env from the same first frames, Spearman
rho between imagined and real returns (and real success) per task, on layouts the model never saw.

An episode: layout seed s (held out: never a seed of the model's training store), Meta-World's scripted policy
with Gaussian noise of std sigma added to its 4-D action (clipped to [-1, 1]), closed loop in the real
`MetaWorldPixelEnv` for `horizon` frames. Its first T0 frames are the world model's context; the imagined
episode steps the recorded actions from frame T0 - 1 on, either the real 8-D absolute actions (`absolute`:
the EE states the real hand reached) or the 4-D deltas through the env's delta adapter (`delta`: what an agent
acting in imagination does). Both returns sum the same transitions: reward[t], t = T0 - 1 .. horizon - 1.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..config import ConfigError, load_config, to_dict
from ..model.checkpoint import CheckpointError

ACTION_MODES = ('absolute', 'delta')


@dataclass
class RankingConfig:
    checkpoint: str = 'models/default/world_model'
    tasks: list[str] = field(default_factory=lambda: ['push', 'pick-place', 'hammer', 'drawer-open'])
    sigmas: list[float] = field(default_factory=lambda: [0.0, 0.1, 0.3, 0.6, 1.0])
    layouts: int = 2
    layout_base_seed: int = 7
    train_sim_seed: int = 1
    train_episodes: int = 50
    train_val_episodes: int = 5
    horizon: int = 30
    action_modes: list[str] = field(default_factory=lambda: ['absolute', 'delta'])
    position_gain: float = 1.0
    samples: int = 1
    temperature: float = 1.0
    top_k: int | None = 100
    batch: int = 40
    seed: int = 0
    device: str = 'cpu'

    def __post_init__(self) -> None:
        if not self.tasks or not self.sigmas or self.layouts < 1:
            raise ConfigError('need at least one task, one sigma and one layout')
        if any(s < 0 for s in self.sigmas):
            raise ConfigError(f'sigmas must be >= 0, got {self.sigmas}')
        bad = [m for m in self.action_modes if m not in ACTION_MODES]
        if bad or not self.action_modes:
            raise ConfigError(f'action_modes must be a non-empty subset of {ACTION_MODES}, got {self.action_modes}')
        if self.horizon < 3 or self.samples < 1 or self.batch < 1:
            raise ConfigError(f'need horizon >= 3, samples >= 1, batch >= 1; got {self.horizon}, {self.samples}, '
                              f'{self.batch}')


# -- statistics ---------------------------------------------------------------------------------------------------
def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties given the mean of the ranks they span."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind='mergesort')
    ranks = np.empty(len(x), np.float64)
    sx = x[order]
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and sx[j + 1] == sx[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rho (Pearson r of average ranks, as scipy.stats.spearmanr); NaN when either side is constant
    or there are fewer than 3 pairs."""
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f'spearman needs two equal-length sequences, got {a.shape} and {b.shape}')
    if len(a) < 3 or np.all(a == a[0]) or np.all(b == b[0]):
        return float('nan')
    ra, rb = average_ranks(a), average_ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / np.sqrt((ra * ra).sum() * (rb * rb).sum()))


# -- held-out layouts ---------------------------------------------------------------------------------------------
def training_layout_seeds(sim_seed: int, episodes: int, val_episodes: int) -> set[int]:
    """Layout seeds of `rodyn sim --seed sim_seed --episodes E --val-episodes V` (both splits)."""
    from ..sim.record import EpisodeSpec
    return ({EpisodeSpec('', i, 'train').seed(sim_seed) for i in range(episodes)}
            | {EpisodeSpec('', i, 'val').seed(sim_seed) for i in range(val_episodes)})


def held_out_seeds(cfg: RankingConfig) -> list[int]:
    """`layouts` validation-style seeds of base `layout_base_seed`, refused if any is a training layout."""
    from ..sim.record import EpisodeSpec
    seeds = [EpisodeSpec('', i, 'val').seed(cfg.layout_base_seed) for i in range(cfg.layouts)]
    seen = training_layout_seeds(cfg.train_sim_seed, cfg.train_episodes, cfg.train_val_episodes)
    clash = sorted(set(seeds) & seen)
    if clash:
        raise ConfigError(f'layout seeds {clash} are layouts of the training store (rodyn sim --seed '
                          f'{cfg.train_sim_seed}): choose another layout_base_seed')
    return seeds


# -- episodes -----------------------------------------------------------------------------------------------------
@dataclass
class RealEpisode:
    task: str
    layout_seed: int
    sigma: float
    context: dict[str, np.ndarray]   # the first T0 frames, world-model context layout
    actions_4d: np.ndarray           # (horizon, 4) applied
    actions_8d: np.ndarray           # (horizon, 8) absolute equivalents
    rewards: np.ndarray              # (horizon,)
    success: np.ndarray              # (horizon,) bool


def record_real(env, policy, layout_seed: int, sigma: float, context_frames: int, noise_seed: int) -> RealEpisode:
    """One noisy scripted-policy episode of `env.horizon` frames in a real `MetaWorldPixelEnv` (see the module
    docstring); `policy` is the task's scripted policy (`rodyn_ros.sim.scene.make_policy`)."""
    from ..sim.gym_env import context_from_observations

    rng = np.random.default_rng(noise_seed)
    obs, info = env.reset(seed=layout_seed)
    frames = [obs]
    a4, a8, rew, succ = [], [], [], []
    for _ in range(env.horizon):
        a = np.clip(policy.get_action(info['state']) + sigma * rng.standard_normal(4), -1.0, 1.0)
        obs, r, _, _, info = env.step(a.astype(np.float32))
        if len(frames) < context_frames:
            frames.append(obs)
        a4.append(info['mw_action'])
        a8.append(info['action_8d'])
        rew.append(r)
        succ.append(info['success'])
    return RealEpisode(env.task, layout_seed, sigma, context_from_observations(frames[:context_frames]),
                       np.stack(a4), np.stack(a8), np.asarray(rew, np.float64), np.asarray(succ, bool))


def imagine_returns(model, episodes: list[RealEpisode], mode: str, cfg: RankingConfig, seed: int) -> np.ndarray:
    """(len(episodes),) imagined return of each episode's recorded actions (mean over `samples`)."""
    from ..envs.world_model_env import WorldModelVectorEnv, delta_to_absolute, frame_stride

    t0 = model.context_frames
    steps = cfg.horizon - (t0 - 1)
    rows = [e for e in episodes for _ in range(cfg.samples)]
    out = np.zeros(len(rows))
    stride = frame_stride(model.data_info.get('rate_hz'))
    for start in range(0, len(rows), cfg.batch):
        chunk = rows[start:start + cfg.batch]
        venv = WorldModelVectorEnv(model, num_envs=len(chunk), horizon=steps, temperature=cfg.temperature,
                                   top_k=cfg.top_k, autoreset_mode='Disabled')
        context = {k: np.stack([e.context[k] for e in chunk]) for k in chunk[0].context}
        venv.reset(seed=seed + start, options={'context': context})
        total = np.zeros(len(chunk))
        for h in range(steps):
            t = t0 - 1 + h
            if mode == 'absolute':
                act = np.stack([e.actions_8d[t] for e in chunk])
            else:
                act = delta_to_absolute(np.stack([e.actions_4d[t] for e in chunk]), venv.ee_state, stride,
                                        position_gain=cfg.position_gain)
            _, r, _, _, _ = venv.step(act)
            total += r
        venv.close()
        out[start:start + len(chunk)] = total
    return out.reshape(len(episodes), cfg.samples).mean(1)


def summarise(episodes: list[RealEpisode], imagined: dict[str, np.ndarray], t0: int) -> list[dict[str, Any]]:
    """Per task (and 'all'), per action mode: rho(imagined, real return), rho(imagined, real success)."""
    real = np.array([e.rewards[t0 - 1:].sum() for e in episodes])
    solved = np.array([float(e.success.any()) for e in episodes])
    tasks = np.array([e.task for e in episodes])
    rows = []
    for mode, imag in imagined.items():
        for task in [*dict.fromkeys(tasks.tolist()), 'all']:
            sel = np.ones(len(episodes), bool) if task == 'all' else tasks == task
            rows.append({'task': task, 'mode': mode, 'n': int(sel.sum()),
                         'rho_return': spearman(imag[sel], real[sel]),
                         'rho_success': spearman(imag[sel], solved[sel]),
                         'real_success_rate': float(solved[sel].mean()), 'real_return': float(real[sel].mean()),
                         'imagined_return': float(imag[sel].mean()),
                         'return_mae': float(np.abs(imag[sel] - real[sel]).mean())})
    return rows


def evaluate_ranking(cfg: RankingConfig, model=None, progress: bool = True) -> dict[str, Any]:
    """The whole check: real episodes, imagined replays, Spearman rho per task; returns the report."""
    from ..envs.world_model_env import frame_stride
    from ..model.checkpoint_kinds import load_world_model
    from ..paths import checkpoint_path
    from ..sim.gym_env import MetaWorldPixelEnv
    from ..sim.scene import canonical_task, make_policy, scripted_tasks

    unknown = [t for t in cfg.tasks if canonical_task(t) not in scripted_tasks()]
    if unknown:   # before the model loads and any episode runs
        raise ConfigError(f'unknown task(s) {unknown}; tasks with a scripted policy: {", ".join(scripted_tasks())}')
    model = model if model is not None else load_world_model(checkpoint_path(cfg.checkpoint), cfg.device)
    if model.transformer.reward is None:
        raise CheckpointError(f'{cfg.checkpoint} has no reward head: imagined returns need one')
    t0 = model.context_frames
    if cfg.horizon <= t0:
        raise ConfigError(f'horizon {cfg.horizon} must exceed the model context of {t0} frames')
    repeat = frame_stride(model.data_info.get('rate_hz'))
    seeds = held_out_seeds(cfg)
    specs = [(task, s, sigma) for task in cfg.tasks for s in seeds for sigma in cfg.sigmas]
    t_start = time.perf_counter()
    episodes: list[RealEpisode] = []
    bar = tqdm(total=len(specs), desc='real episodes', unit='ep', disable=not progress)
    for task in cfg.tasks:
        env = MetaWorldPixelEnv(task, resolution=model.tokenizer.cfg.resolution, action_repeat=repeat,
                                horizon=cfg.horizon)
        policy = make_policy(task)
        try:
            for s in seeds:
                for sigma in cfg.sigmas:
                    episodes.append(record_real(env, policy, s, sigma, t0, cfg.seed * 1_000_003 + len(episodes)))
                    bar.update()
        finally:
            env.close()
    bar.close()
    t_real = time.perf_counter() - t_start
    imagined = {}
    for mode in tqdm(cfg.action_modes, desc='imagined replays', unit='mode', disable=not progress):
        imagined[mode] = imagine_returns(model, episodes, mode, cfg, cfg.seed)
    t_imag = time.perf_counter() - t_start - t_real
    rows = summarise(episodes, imagined, t0)
    per_episode = [{'task': e.task, 'layout_seed': e.layout_seed, 'sigma': e.sigma,
                    'real_return': float(e.rewards[t0 - 1:].sum()), 'real_success': bool(e.success.any()),
                    **{f'imagined_return_{m}': float(imagined[m][i]) for m in imagined}}
                   for i, e in enumerate(episodes)]
    return {'config': to_dict(cfg), 'layout_seeds': seeds, 'context_frames': t0, 'action_repeat': repeat,
            'scored_transitions': cfg.horizon - (t0 - 1), 'rows': rows, 'episodes': per_episode,
            'seconds': {'real': round(t_real, 1), 'imagined': round(t_imag, 1)}}


def markdown(report: dict[str, Any]) -> str:
    def f(x: float) -> str:
        return 'n/a' if x != x else f'{x:.3f}'
    lines = ['| task | actions | n | rho(imagined, real return) | rho(imagined return, real success) | '
             'real success | real return | imagined return | return MAE |', '|' + ' --- |' * 9]
    for r in report['rows']:
        lines.append(f"| {r['task']} | {r['mode']} | {r['n']} | {f(r['rho_return'])} | {f(r['rho_success'])} | "
                     f"{r['real_success_rate']:.2f} | {r['real_return']:.1f} | {r['imagined_return']:.1f} | "
                     f"{r['return_mae']:.1f} |")
    return '\n'.join(lines)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn eval-ranking', description=__doc__.split('\n')[0])
    p.add_argument('--config', help='YAML (config/ranking.yaml holds the defaults, every key commented)')
    p.add_argument('--checkpoint', help='world-model checkpoint prefix (overrides the config)')
    p.add_argument('--tasks', nargs='+', help='overrides the config')
    p.add_argument('--layouts', type=int, help='held-out layouts per task (overrides the config)')
    p.add_argument('--horizon', type=int, help='real frames per episode (overrides the config)')
    p.add_argument('--device', help='overrides the config')
    p.add_argument('--out', help='folder for results.json and ranking.md')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    over = {k: v for k, v in (('checkpoint', args.checkpoint), ('tasks', args.tasks), ('layouts', args.layouts),
                              ('horizon', args.horizon), ('device', args.device)) if v is not None}
    try:
        cfg = load_config(RankingConfig, args.config, over)
        report = evaluate_ranking(cfg, progress=not args.no_progress)
    except (ConfigError, CheckpointError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    table = markdown(report)
    print(table)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / 'results.json').write_text(json.dumps(report, indent=2))
        (out / 'ranking.md').write_text(table + '\n')
    return 0
