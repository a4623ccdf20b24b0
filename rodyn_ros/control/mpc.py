"""`rodyn mpc`: closed-loop model-predictive control in Meta-World with the world model as the only model.

Every `replan` frames the CEM planner (cem.py) proposes 4-D delta-action sequences of `horizon` frames, a
model scores them by their predicted return, and the first `replan` actions of the best are executed in the
real `MetaWorldPixelEnv`. The variants share the planner and its budget and differ only in the model:

- `oracle`: the real simulator (its physics state saved, each candidate stepped from it, Meta-World's
  rewards summed, the state restored): what the planner reaches with a perfect model;
- `world_model`: `WorldModel.score` from the newest T0 observed frames (the real context the robot sees), the
  reward head summed over the imagined frames; the 4-D candidates become the model's 8-D absolute actions by
  integrating them (`deltas_to_targets`);
- `random`: a uniform random sequence, no model (the floor).

Layouts: episode i of a task uses layout seed 2 (seed_base x 100000 + i) + 1, the layout `rodyn sim --seed
seed_base` gives its i-th validation episode: disjoint from the default checkpoint's training layouts (seed 1)
and from the imitation experiment's evaluation (seed_base 1000). Success: Meta-World's `success` at any frame
within `max_frames`. One CSV row per (variant, task, layout), appended as each episode ends: a rerun skips the
rows it has (a folder made with other settings is refused). Then results.json, table.md (Wilson 95% intervals)
and success.png.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ConfigError, load_config, to_dict
from ..paths import config_path, model_path
from ..train.engine import parse_overrides
from .cem import CEM, CEMConfig, random_plan

VARIANTS = ('oracle', 'world_model', 'random')
STEP_M = 0.01          # Meta-World moves its mocap 0.01 m per control step per unit action
FREE_KEYS = ('agreement_layouts',)   # may change between runs in one folder (a diagnostic, not the episodes)
FIELDS = ('variant', 'task', 'layout_seed', 'success', 'frames', 'real_return', 'plan_seconds')


@dataclass
class MPCRunConfig:
    tasks: list[str] = field(default_factory=lambda: ['push', 'drawer-open'])
    variants: list[str] = field(default_factory=lambda: list(VARIANTS))
    layouts: int = 20
    seed_base: int = 2000
    max_frames: int = 40
    replan: int = 2
    planner: CEMConfig = field(default_factory=CEMConfig)
    world_model: str | None = None
    samples: int = 1
    temperature: float = 1.0
    top_k: int | None = 100
    seed: int = 0
    agreement_layouts: int = 5

    def __post_init__(self) -> None:
        bad = sorted(set(self.variants) - set(VARIANTS))
        if bad:
            raise ValueError(f'variants {bad} unknown; choose from {list(VARIANTS)}')
        h = self.planner.horizon
        if not (1 <= self.layouts <= 100_000 and 1 <= self.max_frames <= 125 and 1 <= self.replan <= h):
            raise ValueError('need 1 <= layouts <= 100000, 1 <= max_frames <= 125 (500 control steps) and '
                             f'1 <= replan <= planner.horizon, got {self.layouts}, {self.max_frames}, {self.replan}')
        if self.seed_base == 1:
            raise ValueError('seed_base 1 gives the default checkpoint\'s training layouts: choose another')
        if self.samples < 1:
            raise ValueError(f'samples must be >= 1, got {self.samples}')


def layout_seed(seed_base: int, i: int) -> int:
    return 2 * (seed_base * 100_000 + i) + 1


def deltas_to_targets(state: np.ndarray, plans: np.ndarray, action_repeat: int = 4) -> np.ndarray:
    """(8,) current EE state and (K, H, 4) delta plans -> (K, H, 8) absolute actions (the world model's action:
    the EE pose + gripper of each future frame): positions integrated from the mocap's motion (0.01 m per control
    step per unit action, `action_repeat` steps a frame; the hand follows with a lag), orientation held, the
    gripper at the opening an effort holds (`policy.evaluate.Executor`'s model: effort -1 -> 1.0 open, +1 -> 0.4).
    """
    p = np.clip(np.asarray(plans, np.float64), -1, 1)
    k, h = p.shape[:2]
    out = np.empty((k, h, 8), np.float32)
    out[..., :3] = state[:3] + np.cumsum(p[..., :3] * STEP_M * action_repeat, axis=1)
    out[..., 3:7] = state[3:7]
    out[..., 7] = 0.7 - 0.3 * p[..., 3]
    return out


class SimulatorModel:
    """The oracle: candidates stepped in the real simulator from a saved physics state, which is restored."""

    def __init__(self, env):
        import mujoco

        self.env, self.mj = env, mujoco

    def _snapshot(self) -> dict[str, Any]:
        mw = self.env.env
        d = mw.data
        return {'qpos': d.qpos.copy(), 'qvel': d.qvel.copy(), 'act': d.act.copy(), 'mocap_pos': d.mocap_pos.copy(),
                'mocap_quat': d.mocap_quat.copy(), 'qacc_warmstart': d.qacc_warmstart.copy(), 'time': d.time,
                'path': mw.curr_path_length, 'prev': np.copy(getattr(mw, '_prev_obs', None)),
                'stable': np.copy(getattr(mw, '_last_stable_obs', None))}

    def _restore(self, s: dict[str, Any]) -> None:
        mw = self.env.env
        d = mw.data
        for k in ('qpos', 'qvel', 'act', 'mocap_pos', 'mocap_quat', 'qacc_warmstart'):
            getattr(d, k)[:] = s[k]
        d.time = s['time']
        mw.curr_path_length = s['path']
        if s['prev'].shape:
            mw._prev_obs = s['prev'].copy()
        if s['stable'].shape:
            mw._last_stable_obs = s['stable'].copy()
        self.mj.mj_forward(mw.model, d)

    def __call__(self, plans: np.ndarray) -> np.ndarray:
        mw, repeat = self.env.env, self.env.action_repeat
        snap = self._snapshot()
        returns = np.zeros(len(plans))
        try:
            for k, plan in enumerate(plans):
                self._restore(snap)
                for a in plan:
                    for _ in range(repeat):
                        if mw.curr_path_length >= mw.max_path_length - 1:
                            break          # Meta-World refuses steps past its episode length
                        returns[k] += float(mw.step(np.clip(a, -1, 1).astype(np.float32))[1])
        finally:
            self._restore(snap)
        return returns


class WorldModelScorer:
    """The world model: the newest T0 observed frames as the context, each candidate's imagined return."""

    def __init__(self, model, cfg: MPCRunConfig):
        self.model, self.cfg = model, cfg
        self.context: dict[str, np.ndarray] | None = None
        self.state: np.ndarray | None = None
        self.calls = 0

    def observe(self, observations: list[dict[str, np.ndarray]], state: np.ndarray) -> None:
        from ..sim.gym_env import context_from_observations
        t0 = self.model.context_frames
        frames = ([observations[0]] * max(0, t0 - len(observations)) + observations)[-t0:]   # the first repeated
        self.context, self.state = context_from_observations(frames), np.asarray(state, np.float32)

    def __call__(self, plans: np.ndarray) -> np.ndarray:
        import torch

        ctx = {k: torch.from_numpy(np.asarray(v))[None] for k, v in self.context.items()}
        targets = torch.from_numpy(deltas_to_targets(self.state, plans))
        r = self.model.score(ctx, targets, n_samples=self.cfg.samples, temperature=self.cfg.temperature,
                             top_k=self.cfg.top_k, seed=self.cfg.seed + self.calls)
        self.calls += 1
        return r.reward[0].reshape(len(plans), self.cfg.samples, -1).sum(-1).mean(1).double().numpy()


def run_episode(variant: str, task: str, seed: int, cfg: MPCRunConfig, model=None) -> dict[str, Any]:
    from ..sim.gym_env import MetaWorldPixelEnv

    env = MetaWorldPixelEnv(task, horizon=cfg.max_frames, seed=seed)
    rng = np.random.default_rng([cfg.seed, seed, VARIANTS.index(variant)])
    planner = CEM(cfg.planner, rng)
    scorer = SimulatorModel(env) if variant == 'oracle' else WorldModelScorer(model, cfg) if variant == 'world_model' \
        else None
    plan_s, total, frames, success = 0.0, 0.0, 0, False
    try:
        obs, info = env.reset(seed=seed)
        history = [obs]
        while frames < cfg.max_frames and not success:
            t = time.perf_counter()
            if scorer is None:
                plan = random_plan(cfg.planner, rng)
            else:
                if isinstance(scorer, WorldModelScorer):
                    scorer.observe(history, env.ee_state)
                plan, _ = planner.plan(scorer)
            plan_s += time.perf_counter() - t
            for a in plan[:cfg.replan]:
                obs, r, _, truncated, info = env.step(a)
                history = [*history[-7:], obs]
                total += float(r)
                frames += 1
                success = success or bool(info['success'])
                if success or truncated:
                    break
            planner.shift(cfg.replan)
    finally:
        env.close()
    return {'variant': variant, 'task': task, 'layout_seed': seed, 'success': int(success), 'frames': frames,
            'real_return': round(total, 4), 'plan_seconds': round(plan_s, 3)}


def _read_rows(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    with open(path, newline='') as fh:
        return [{**r, 'layout_seed': int(r['layout_seed']), 'success': int(r['success']), 'frames': int(r['frames']),
                 'real_return': float(r['real_return']), 'plan_seconds': float(r['plan_seconds'])}
                for r in csv.DictReader(fh)]


def summarize(rows: list[dict[str, Any]], cfg: MPCRunConfig) -> dict[str, Any]:
    from ..policy.evaluate import wilson_interval

    out: dict[str, Any] = {}
    for task in cfg.tasks:
        for variant in cfg.variants:
            sel = [r for r in rows if r['task'] == task and r['variant'] == variant]
            n, s = len(sel), sum(r['success'] for r in sel)
            lo, hi = wilson_interval(s, n) if n else (0.0, 1.0)
            out.setdefault(task, {})[variant] = {
                'episodes': n, 'successes': s, 'rate': s / n if n else float('nan'), 'wilson95': [lo, hi],
                'mean_real_return': float(np.mean([r['real_return'] for r in sel])) if sel else float('nan'),
                'plan_seconds_per_frame': (sum(r['plan_seconds'] for r in sel) / max(1, sum(r['frames'] for r in sel))
                                           if sel else float('nan'))}
    return out


def markdown(summary: dict[str, Any], cfg: MPCRunConfig, agreement: dict[str, Any] | None = None) -> str:
    p = cfg.planner
    lines = [f'CEM, {p.population} candidates x {p.iterations} iterations ({p.evaluations} plans scored per '
             f're-plan), {p.horizon}-frame plans, re-planned every {cfg.replan} frames, at most {cfg.max_frames} '
             f'frames; {cfg.layouts} held-out layouts per task (seed base {cfg.seed_base}). Success rate with the '
             'Wilson 95% interval.', '',
             '| task | ' + ' | '.join(cfg.variants) + ' |', '|' + ' --- |' * (len(cfg.variants) + 1)]
    for task, rows in summary.items():
        cells = []
        for v in cfg.variants:
            r = rows[v]
            cells.append(f'{r["successes"]}/{r["episodes"]} = {r["rate"]:.2f} [{r["wilson95"][0]:.2f}, '
                         f'{r["wilson95"][1]:.2f}]' if r['episodes'] else '-')
        lines.append(f'| {task} | ' + ' | '.join(cells) + ' |')
    lines += ['', '| task | variant | mean real return | planning time per frame |', '| --- | --- | --- | --- |']
    for task, rows in summary.items():
        for v in cfg.variants:
            r = rows[v]
            if r['episodes']:
                lines.append(f'| {task} | {v} | {r["mean_real_return"]:.1f} | {r["plan_seconds_per_frame"]:.3f} s |')
    if agreement:
        lines += ['', agreement_markdown(agreement, cfg)]
    return '\n'.join(lines)


def claim_folder(settings: Path, cfg: MPCRunConfig, what: str, free_keys: tuple[str, ...] = ()) -> dict[str, Any]:
    """The run's settings written to `settings`, after refusing a folder whose earlier run had other ones
    (keys in `free_keys` may differ): results of two configs never mix in one folder."""
    want = to_dict(cfg)
    if settings.exists():
        have = json.loads(settings.read_text())
        diff = sorted(k for k in set(have) | set(want) if k not in free_keys and have.get(k) != want.get(k))
        if diff:
            raise ConfigError(f'{settings.parent} holds {what} with other settings ({", ".join(diff)}; {settings}): '
                              'use another --out')
    settings.write_text(json.dumps(want, indent=2))
    return want


def agreement_markdown(agreement: dict[str, Any], cfg: MPCRunConfig) -> str:
    lines = ['Do imagined returns rank candidate plans as the real ones do? From real states along scripted '
             f'episodes, {cfg.planner.population} random candidates (the planner\'s first draws, and the same '
             'at 0.3x the speed) scored by the world model and by the simulator (`score_agreement`):', '',
             '| task, candidates | states | Spearman rho (mean per state) | imagined return: mean, spread in a '
             'state | real return: mean, spread in a state | real regret of the imagined best |',
             '| --- | --- | --- | --- | --- | --- |']
    for task, a in agreement.items():
        lines.append(f'| {task} | {a["states"]} | {a["spearman_per_state_mean"]:.3f} | '
                     f'{a["imagined_return_mean"]:.2f}, {a["imagined_return_std_within_state"]:.2f} | '
                     f'{a["real_return_mean"]:.2f}, {a["real_return_std_within_state"]:.2f} | '
                     f'{a["regret_of_the_imagined_best"]:.2f} |')
    return '\n'.join(lines)


def load_scorer_model(cfg: MPCRunConfig):
    """cfg.world_model (the bundled default when null), checked for what scoring plans needs."""
    from ..model.checkpoint_kinds import load_world_model
    model = load_world_model(cfg.world_model or str(model_path('default/world_model')), 'cpu')
    if not model.transformer.cfg.reward_head:
        raise ConfigError('the world model has no reward head: it cannot score plans')
    if cfg.planner.horizon > model.transformer.cfg.max_future_frames:
        raise ConfigError(f'planner.horizon {cfg.planner.horizon} > the model\'s max_future_frames '
                          f'{model.transformer.cfg.max_future_frames}')
    return model


def agreement_of(cfg: MPCRunConfig, out: Path, model=None) -> dict[str, Any]:
    """`score_agreement` for every task at both action scales, kept in out/agreement.json (reused when there)."""
    path = out / 'agreement.json'
    if path.exists():
        return json.loads(path.read_text())
    model = model if model is not None else load_scorer_model(cfg)
    agreement = {f'{t}, actions x{scale:g}': score_agreement(cfg, model, t, cfg.agreement_layouts, action_scale=scale)
                 for t in cfg.tasks for scale in (1.0, 0.3)}
    path.write_text(json.dumps(agreement, indent=2))
    return agreement


def run_agreement(cfg: MPCRunConfig, out: str | Path, model=None) -> dict[str, Any]:
    """Only the diagnostic (`rodyn mpc --agreement-only`): does cfg.world_model rank the planner's candidates
    as the simulator does? No episodes; agreement.json and agreement.md in `out`."""
    if cfg.agreement_layouts < 1:
        raise ConfigError('--agreement-only needs agreement_layouts >= 1')
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    claim_folder(out / 'agreement_config.json', cfg, 'an agreement run')
    agreement = agreement_of(cfg, out, model)
    (out / 'agreement.md').write_text(agreement_markdown(agreement, cfg) + '\n')
    return agreement


def save_plot(summary: dict[str, Any], cfg: MPCRunConfig, path: Path) -> Path:
    from ..viz import bar_chart, save_png
    groups = {task: {v: (rows[v]['rate'], *rows[v]['wilson95']) for v in cfg.variants if rows[v]['episodes']}
              for task, rows in summary.items()}
    return save_png(path, bar_chart(groups, 'MPC success rate (Wilson 95%)', y_range=(0.0, 1.0)))


def run_experiment(cfg: MPCRunConfig, out: str | Path, progress: bool = True, model=None) -> dict[str, Any]:
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    want = claim_folder(out / 'config.json', cfg, 'an MPC run', FREE_KEYS)
    csv_path = out / 'episodes.csv'
    rows = _read_rows(csv_path)
    done = {(r['variant'], r['task'], r['layout_seed']) for r in rows}
    todo = [(v, t, layout_seed(cfg.seed_base, i)) for t in cfg.tasks for i in range(cfg.layouts) for v in cfg.variants]
    todo = [job for job in todo if job not in done]
    if model is None and any(v == 'world_model' for v, _, _ in todo):
        model = load_scorer_model(cfg)
    new = not csv_path.exists()
    with open(csv_path, 'a', newline='') as fh:
        writer = csv.DictWriter(fh, FIELDS)
        if new:
            writer.writeheader()
        bar = tqdm(todo, desc='mpc', unit='ep', disable=not progress)
        for variant, task, seed in bar:
            row = run_episode(variant, task, seed, cfg, model)
            writer.writerow(row)
            fh.flush()               # a row per finished episode: an interrupted run resumes after it
            rows.append(row)
            bar.set_postfix_str(f'{variant}/{task} {"solved" if row["success"] else "failed"}')
    summary = summarize(rows, cfg)
    agreement = None
    if 'world_model' in cfg.variants and cfg.agreement_layouts > 0:
        agreement = agreement_of(cfg, out, model)
    (out / 'results.json').write_text(json.dumps({'config': want, 'results': summary, 'agreement': agreement},
                                                 indent=2))
    (out / 'table.md').write_text(markdown(summary, cfg, agreement) + '\n')
    save_plot(summary, cfg, out / 'success.png')
    return summary


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn mpc', description=__doc__.split('\n')[0])
    p.add_argument('--out', required=True, help='folder for episodes.csv, results.json, table.md, success.png')
    p.add_argument('--config', help='YAML config (default: the packaged config/mpc_cpu.yaml)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override a config key (dotted, YAML value), e.g. --set layouts=5 --set planner.population=8')
    p.add_argument('--agreement-only', action='store_true',
                   help='only the score-agreement diagnostic of the world model (no episodes): agreement.json and '
                        'agreement.md in --out, e.g. to compare checkpoints (--set world_model=PREFIX)')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    cfg = load_config(MPCRunConfig, args.config or config_path('mpc_cpu.yaml'), parse_overrides(args.set))
    if args.agreement_only:
        agreement = run_agreement(cfg, args.out)
        print(agreement_markdown(agreement, cfg))
        print(f'wrote {Path(args.out) / "agreement.json"}, agreement.md')
        return 0
    summary = run_experiment(cfg, args.out, progress=not args.no_progress)
    print(markdown(summary, cfg))
    print(f'wrote {Path(args.out) / "episodes.csv"}, results.json, table.md, success.png')
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())


def score_agreement(cfg: MPCRunConfig, model, task: str, layouts: int = 5, states: int = 4,
                    walk_frames: int = 3, action_scale: float = 1.0) -> dict[str, Any]:
    """Where a planner with the world model fails: from real states along scripted episodes (every
    `walk_frames` frames of the scripted policy), the same `population` random candidates scored by the world
    model and by the real simulator. Spearman rho per state between the two (does the imagined return rank the
    candidates as the real one does?), and the scale of each (calibration). The candidates are the planner's
    first draws (std init_std) times `action_scale` (< 1: slower motions, nearer the demos' own)."""
    from ..eval.ranking import spearman
    from ..sim.gym_env import MetaWorldPixelEnv
    from ..sim.scene import make_policy

    rhos, wm_ret, sim_ret, best_regret = [], [], [], []
    rng = np.random.default_rng(cfg.seed)
    for i in range(layouts):
        seed = layout_seed(cfg.seed_base, i)
        env = MetaWorldPixelEnv(task, horizon=states * walk_frames + 1, seed=seed)
        policy = make_policy(task)
        sim, wm = SimulatorModel(env), WorldModelScorer(model, cfg)
        try:
            obs, info = env.reset(seed=seed)
            history = [obs]
            for _ in range(states):
                cand = np.clip(action_scale * cfg.planner.init_std
                               * rng.standard_normal((cfg.planner.population, cfg.planner.horizon, 4)), -1, 1)
                wm.observe(history, env.ee_state)
                a, b = wm(cand.astype(np.float32)), sim(cand.astype(np.float32))
                rhos.append(spearman(a, b))
                wm_ret.append(a)
                sim_ret.append(b)
                best_regret.append(float(b.max() - b[int(np.argmax(a))]))
                for _ in range(walk_frames):       # the scripted policy moves on to the next state
                    obs, _, _, _, info = env.step(np.clip(policy.get_action(info['state']), -1, 1))
                    history = [*history[-7:], obs]
        finally:
            env.close()
    wm_all, sim_all = np.concatenate(wm_ret), np.concatenate(sim_ret)
    return {'task': task, 'action_scale': action_scale, 'states': len(rhos),
            'spearman_per_state_mean': float(np.nanmean(rhos)),
            'spearman_per_state': [round(float(r), 4) for r in rhos],
            'imagined_return_mean': float(wm_all.mean()), 'imagined_return_std_within_state':
                float(np.mean([r.std() for r in wm_ret])),
            'real_return_mean': float(sim_all.mean()), 'real_return_std_within_state':
                float(np.mean([r.std() for r in sim_ret])),
            'regret_of_the_imagined_best': float(np.mean(best_regret))}
