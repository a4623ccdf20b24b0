"""`rodyn train-policy`: train the point-cloud policy on DP3-layout demonstrations (real, imagined or both).

Config: config/policy_cpu.yaml (model / train). `--data` takes one or several DP3 zarr stores (comma-
separated: their episodes are pooled). `--out` is the checkpoint prefix (runs/policy/push ->
push.{safetensors,json}); `<prefix>_last.*` holds model + optimizer + step, so rerunning resumes.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import ConfigError, from_dict, to_dict
from ..model import checkpoint as ckpt
from ..runtime import setup_distributed
from ..train import engine
from .checkpoint import POLICY, save_policy
from .data import Demos, WindowSampler, load_demos, split_episodes
from .model import PointCloudPolicy, PolicyConfig


@dataclass
class PolicyTrainConfig:
    steps: int = 1500
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    log_every: int = 50
    val_every: int = 500
    ckpt_every: int = 500
    seed: int = 0
    val_episodes: int = 0
    val_windows: int = 512
    device: str = 'cpu'

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.val_episodes < 0 or self.val_windows < 1:
            raise ConfigError(f'train.batch_size and train.val_windows must be >= 1 and train.val_episodes >= 0 '
                              f'(got {self.batch_size}, {self.val_windows}, {self.val_episodes})')


@dataclass
class PolicyRunConfig:
    model: PolicyConfig = field(default_factory=PolicyConfig)   # n_points / dims come from the data
    train: PolicyTrainConfig = field(default_factory=PolicyTrainConfig)


def observation_info(demos: Demos) -> dict[str, Any]:
    """What closed-loop evaluation must reproduce: the stores' root attrs (the point-cloud recipe: workspace,
    points, camera; the action definition), the shapes and the sources."""
    attrs = demos.attrs[0] if demos.attrs else {}
    return {'data_attrs': json.loads(json.dumps(attrs, default=str)), 'sources': demos.sources,
            'n_points': None if demos.point_cloud is None else int(demos.point_cloud.shape[1]),
            'point_channels': None if demos.point_cloud is None else int(demos.point_cloud.shape[2]),
            'state_dim': int(demos.state.shape[1]), 'action_dim': int(demos.action.shape[1]),
            'episodes': demos.n_episodes, 'frames': demos.n_frames}


def with_data_dims(cfg: PolicyConfig, demos: Demos) -> PolicyConfig:
    dims = {'state_dim': int(demos.state.shape[1]), 'action_dim': int(demos.action.shape[1])}
    if demos.point_cloud is not None:
        dims.update(n_points=int(demos.point_cloud.shape[1]), point_channels=int(demos.point_cloud.shape[2]))
    try:
        return dataclasses.replace(cfg, **dims)
    except ValueError as exc:
        raise ConfigError(f'the model config does not fit the data: {exc}') from exc


def train(cfg: PolicyRunConfig, data: str | Path | list, out: str | Path, progress: bool = True) -> dict[str, Any]:
    tc = cfg.train
    cadence = engine.Cadence(tc.steps, tc.log_every, tc.val_every, tc.ckpt_every, tc.lr, tc.warmup_steps)
    out = Path(out)
    last = out.with_name(out.name + '_last')
    demos = load_demos(data, with_points=cfg.model.use_point_cloud)
    resume = ckpt.paths(last)[1].is_file()
    step = 0
    if resume:
        meta, tensors = ckpt.load(last, POLICY)
        saved = from_dict(PolicyRunConfig, meta['config']['run'], where=f'{last} config')
        if saved.model != with_data_dims(cfg.model, demos):
            raise ckpt.CheckpointError(f'{last} holds a run with another model config or data shape; use a new '
                                       '--out or the same config and data')
        step = int(meta['extra']['step'])
    cfg = dataclasses.replace(cfg, model=with_data_dims(cfg.model, demos))
    m = cfg.model
    train_eps, val_eps = split_episodes(demos.n_episodes, tc.val_episodes, tc.seed)
    sampler = WindowSampler(demos, m.horizon, m.n_obs_steps, m.n_action_steps, train_eps, m.use_point_cloud)
    val = WindowSampler(demos, m.horizon, m.n_obs_steps, m.n_action_steps, val_eps or train_eps, m.use_point_cloud)
    if not len(sampler):
        raise ValueError(f'{data}: no training windows')
    d = setup_distributed(tc.device)
    if d.world > 1:
        raise ValueError('train-policy runs in one process (the data set is small); start it without torchrun')
    torch.manual_seed(tc.seed)
    policy = PointCloudPolicy(m)
    train_idx = sampler.windows.ravel()
    policy.fit_normalizer(None if demos.point_cloud is None else demos.point_cloud[train_idx],
                          demos.state[train_idx], demos.action[train_idx])
    policy.to(d.device)
    opt = torch.optim.AdamW(policy.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    if resume:
        ckpt.load_into(policy, tensors, 'model.')
        ckpt.load_optimizer(opt, tensors, meta['extra']['optim'], 'optim.')
    out.parent.mkdir(parents=True, exist_ok=True)
    log = engine.JsonlLog(out.with_name(out.name + '_log.jsonl'), True)
    obs_info = observation_info(demos)
    if not resume:
        log.write(event='start', config=to_dict(cfg), train_windows=len(sampler), val_windows=len(val),
                  train_episodes=len(train_eps), val_episodes=len(val_eps), data=obs_info['sources'])
    val_rows = np.random.default_rng(tc.seed + 1).permutation(len(val))[:tc.val_windows]

    def tensors_of(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(v).to(d.device) for k, v in batch.items()}

    def step_fn(step: int, lr: float) -> tuple[dict[str, float], int]:
        batch = tensors_of(sampler.draw(step, tc.batch_size, tc.seed))
        policy.train()
        loss = policy.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return {'loss': float(loss.detach())}, tc.batch_size

    def validate(step: int) -> dict[str, Any]:
        return {'val_action_mae' if val_eps else 'train_action_mae': action_error(policy, val, val_rows, d.device)}

    def save(step: int, results: dict[str, Any]) -> None:
        ot, ometa = ckpt.optimizer_tensors(opt)
        ckpt.save(last, POLICY, {'model': to_dict(m), 'run': to_dict(cfg), 'observation': obs_info},
                  {**{f'model.{k}': v for k, v in policy.state_dict().items()}, **ot},
                  {'step': step, 'optim': ometa})
        save_policy(out, policy, to_dict(cfg), obs_info, {'steps': step, **results})

    step, results = engine.run_loop('policy', cadence, step, step_fn, d=d, log=log, optimizers=[opt], save=save,
                                    validate=validate, progress=progress, rate_unit='windows_per_s')
    return {'step': step, 'checkpoint': str(out), 'results': results, 'train_windows': len(sampler),
            'episodes': demos.n_episodes}


@torch.no_grad()
def action_error(policy: PointCloudPolicy, sampler: WindowSampler, rows: np.ndarray, device,
                 batch_size: int = 128) -> list[float]:
    """Mean absolute error per action channel (data units) of the executed steps of each window."""
    policy.eval()
    start, k = policy.cfg.n_obs_steps - 1, policy.cfg.n_action_steps
    errs = []
    gen = torch.Generator().manual_seed(0)
    for i in range(0, len(rows), batch_size):
        b = {key: torch.from_numpy(v).to(device) for key, v in sampler.batch(rows[i:i + batch_size]).items()}
        pred = policy.act(b['state'], b.get('point_cloud'), generator=gen)
        errs.append((pred - b['action'][:, start:start + k]).abs().flatten(0, 1).cpu().numpy())
    return np.concatenate(errs).mean(0).round(6).tolist() if errs else []


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn train-policy', description=__doc__.split('\n')[0])
    p.add_argument('--config', help='YAML (model / train); default: config/policy_cpu.yaml')
    p.add_argument('--data', required=True, help='DP3 zarr store(s), comma-separated (episodes pooled)')
    p.add_argument('--out', required=True, help='checkpoint prefix, e.g. runs/policy/push; resumes from '
                                                '<prefix>_last.*')
    p.add_argument('--steps', type=int, help='override train.steps')
    p.add_argument('--batch-size', type=int, help='override train.batch_size')
    p.add_argument('--head', choices=['regression', 'diffusion'], help='override model.head')
    p.add_argument('--state-only', action='store_true', help='no point cloud (model.use_point_cloud=false)')
    p.add_argument('--seed', type=int, help='override train.seed')
    p.add_argument('--device', help='cpu | cuda | auto (override train.device)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='override any config key')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    code, summary = engine.run_command(args, PolicyRunConfig, 'policy_cpu.yaml', train, {
        'train.steps': args.steps, 'train.batch_size': args.batch_size, 'model.head': args.head,
        'model.use_point_cloud': False if args.state_only else None, 'train.seed': args.seed,
        'train.device': args.device})
    if summary:
        for k, v in summary['results'].items():
            print(f'  {k}: {v}')
    return code
