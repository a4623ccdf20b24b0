"""The imitation experiment of issue 14: one policy per (variant, task) trained on the same demo action
sequences, evaluated closed loop in Meta-World; writes the table of success rates with Wilson intervals.

Variants (docs/imitation_experiment.md): real = the recorded observations; imagined = RoDyn-imagined
observations from the same actions (one sample per demo); null_model = a "null world model" (each demo's first
frame repeated); real_imagined = the real demos plus `imagined_samples` imagined samples per demo;
state_only = the real demos without point clouds; real_diffusion (not in the default list) = the real demos with
the diffusion head instead of the regression head. Stages (each skipped when its output exists, so a rerun
resumes): `rodyn sim` demos per task -> `rodyn synthesize` -> `rodyn export-dp3` (+ the null and one-sample
subsets) -> `rodyn train-policy` -> `rodyn eval-policy`, then the table and a cloud-fidelity diagnostic
(what the imagined clouds lose, measured against the real ones frame by frame).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shutil
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from ..config import ConfigError, load_config, to_dict
from ..eval.clouds import cloud_fidelity
from ..paths import config_path

log = logging.getLogger(__name__)

VARIANTS = ('real', 'imagined', 'null_model', 'real_imagined', 'state_only', 'real_diffusion')


@dataclass
class EvalSettings:
    episodes: int = 50
    seed_base: int = 1000
    max_frames: int = 100


@dataclass
class ImitationConfig:
    tasks: list[str] = field(default_factory=lambda: ['push', 'hammer'])
    demos: int = 15
    demo_seed: int = 1
    world_model: str | None = None
    imagined_samples: int = 4
    synth_seed: int = 0
    synth_batch: int = 16
    synth_slide: str = 'imagined'
    synth_future_masks: str = 'predicted'
    temperature: float = 1.0
    top_k: int | None = 100
    points: int = 512
    workspace: list[float] | None = None
    export_seed: int = 0
    variants: list[str] = field(default_factory=lambda: list(VARIANTS))
    policy_config: str = 'policy_cpu.yaml'
    policy: dict[str, Any] = field(default_factory=dict)
    eval: EvalSettings = field(default_factory=EvalSettings)
    fidelity_frames: int = 200

    def __post_init__(self) -> None:
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad or not self.variants:
            raise ConfigError(f'variants must be a non-empty list of {list(VARIANTS)}, got {self.variants}')
        if not self.tasks or self.demos < 1 or self.imagined_samples < 1 or self.points < 1:
            raise ConfigError('need tasks, demos >= 1, imagined_samples >= 1 and points >= 1')
        from ..synth.synthesize import FUTURE_MASK_MODES

        if self.synth_future_masks not in FUTURE_MASK_MODES:
            raise ConfigError(f'synth_future_masks must be one of {FUTURE_MASK_MODES}, got {self.synth_future_masks!r}')
        if self.workspace is not None:
            from ..data.point_cloud import Workspace

            Workspace.parse(self.workspace)   # 6 numbers, min below max
        if self.eval.seed_base == self.demo_seed:
            raise ConfigError(f'eval.seed_base {self.eval.seed_base} equals demo_seed: the evaluation layouts '
                              'would include the demos\' validation layouts; choose another')


# -- DP3 store surgery (the one-sample and null-world-model variants) ---------------------------------------
def derive_dp3(src: str | Path, dst: str | Path, episodes: list[int], first_frame_only: bool = False,
               note: str = '') -> Path:
    """A DP3 store with the chosen episodes of `src`; with `first_frame_only`, every frame's img, depth and
    point cloud are the episode's first (the null world model: the first frame repeated), state and action
    kept. Built beside `dst` and renamed into place."""
    src, dst = Path(src), Path(dst)
    root = zarr.open_group(str(src), mode='r')
    ends = np.asarray(root['meta/episode_ends'][:], np.int64)
    starts = np.r_[0, ends[:-1]]
    if not episodes or min(episodes) < 0 or max(episodes) >= len(ends):
        raise ValueError(f'{src}: episodes must be in [0, {len(ends) - 1}], got {episodes}')
    visual = ('img', 'depth', 'point_cloud')
    tmp = dst.parent / f'.{dst.name}.building-{os.getpid()}-{uuid.uuid4().hex[:8]}'
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        out = zarr.open_group(str(tmp), mode='w')
        data = out.create_group('data')
        for key in root['data'].array_keys():
            a = root[f'data/{key}']
            parts = []
            for e in episodes:
                rows = a[int(starts[e]):int(ends[e])]
                if first_frame_only and key in visual:
                    rows = np.repeat(rows[:1], len(rows), axis=0)
                parts.append(rows)
            data.array(key, np.concatenate(parts), chunks=a.chunks, dtype=a.dtype, compressor=a.compressor)
        lengths = (ends - starts)[episodes]
        out.create_group('meta').array('episode_ends', np.cumsum(lengths).astype(np.int64),
                                       chunks=(len(lengths),), dtype='int64', compressor=None)
        attrs = dict(root.attrs)
        if isinstance(attrs.get('episodes'), list) and len(attrs['episodes']) == len(ends):
            attrs['episodes'] = [attrs['episodes'][e] for e in episodes]
        attrs.update(derived_from=str(src), derived_episodes=list(map(int, episodes)),
                     null_world_model=bool(first_frame_only), derivation=note)
        out.attrs.put(attrs)
        if dst.exists():
            shutil.rmtree(dst)
        os.rename(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dst


def sample_index(uid: str) -> int | None:
    m = re.search(r':sample(\d+):', uid)
    return int(m.group(1)) if m else None


def first_samples(dp3: str | Path) -> list[int]:
    """Episode numbers of an imagined DP3 store that are sample 0 of their source demo."""
    eps = zarr.open_group(str(dp3), mode='r').attrs.get('episodes', [])
    return [i for i, e in enumerate(eps) if sample_index(str(e.get('uid', ''))) == 0]


# -- the experiment -----------------------------------------------------------------------------------------
def _stage(name: str, done: bool) -> bool:
    print(f'[{time.strftime("%H:%M:%S")}] {name}{" (done, skipped)" if done else ""}', flush=True)
    return done


def prepare_data(cfg: ImitationConfig, root: Path, task: str, progress: bool) -> dict[str, Any]:
    """Demos, imagined episodes and the DP3 stores of one task; returns their paths and summaries."""
    from ..data.point_cloud import Workspace
    from ..sim.cli import generate
    from ..sim.record import SimConfig
    from ..synth.dp3_export import export_dp3
    from ..synth.synthesize import SynthConfig, synthesize

    demos = root / 'demos' / f'{task}.zarr'
    imagined = root / 'imagined' / f'{task}.zarr'
    dp3 = {k: root / 'dp3' / f'{task}_{k}.zarr' for k in ('real', 'imagined_all', 'imagined', 'null')}
    info: dict[str, Any] = {'demos': str(demos), 'imagined_store': str(imagined), 'dp3': {k: str(v) for k, v in
                                                                                        dp3.items()}}
    _stage(f'{task}: {cfg.demos} demos (rodyn sim --seed {cfg.demo_seed})', False)
    sim_cfg = load_config(SimConfig, config_path('sim.yaml'), {'tasks': [task], 'episodes': cfg.demos,
                                                               'val_episodes': 0, 'seed': cfg.demo_seed})
    summary = generate(sim_cfg, demos, progress=progress)
    info['demo_summary'] = summary['per_task']
    if not _stage(f'{task}: imagine {cfg.imagined_samples} sample(s) per demo (rodyn synthesize)', False):
        synth_cfg = SynthConfig(samples=cfg.imagined_samples, seed=cfg.synth_seed, batch=cfg.synth_batch,
                                temperature=cfg.temperature, top_k=cfg.top_k, slide=cfg.synth_slide,
                                future_masks=cfg.synth_future_masks)
        s = synthesize(demos, cfg.world_model, imagined, synth_cfg, progress=progress)
        info['synth'] = {k: s[k] for k in ('new_frames', 'seconds') if k in s}
    ws = Workspace.parse(cfg.workspace) if cfg.workspace is not None else Workspace()
    for key, src, origin in (('real', demos, 'real'), ('imagined_all', imagined, 'imagined')):
        if not _stage(f'{task}: export-dp3 {key}', dp3[key].exists()):
            export_dp3(src, dp3[key], cfg.points, ws, origin=origin, seed=cfg.export_seed, progress=progress)
    if not _stage(f'{task}: one imagined sample per demo', dp3['imagined'].exists()):
        derive_dp3(dp3['imagined_all'], dp3['imagined'], first_samples(dp3['imagined_all']),
                   note='sample 0 of each demo')
    if not _stage(f'{task}: null world model (first frame repeated)', dp3['null'].exists()):
        n = len(zarr.open_group(str(dp3['real']), mode='r')['meta/episode_ends'])
        derive_dp3(dp3['real'], dp3['null'], list(range(n)), first_frame_only=True, note='first frame repeated')
    return info


def variant_data(variant: str, dp3: dict[str, str]) -> tuple[list[str], dict[str, Any]]:
    """(DP3 stores, policy config overrides) of a variant."""
    return {'real': ([dp3['real']], {}), 'imagined': ([dp3['imagined']], {}), 'null_model': ([dp3['null']], {}),
            'real_imagined': ([dp3['real'], dp3['imagined_all']], {}),
            'state_only': ([dp3['real']], {'model.use_point_cloud': False}),
            'real_diffusion': ([dp3['real']], {'model.head': 'diffusion'})}[variant]


def run_experiment(cfg: ImitationConfig, out: str | Path, progress: bool = True) -> dict[str, Any]:
    from .evaluate import evaluate, format_table, wilson_interval
    from .train import PolicyRunConfig, train

    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    check_same_experiment(root / 'config.json', cfg)
    (root / 'config.json').write_text(json.dumps(to_dict(cfg), indent=2))
    t_start = time.perf_counter()
    data, rows, timing = {}, [], {}
    for task in cfg.tasks:
        t0 = time.perf_counter()
        data[task] = prepare_data(cfg, root, task, progress)
        timing[f'data/{task}'] = time.perf_counter() - t0
    for variant in cfg.variants:
        for task in cfg.tasks:
            stores, overrides = variant_data(variant, data[task]['dp3'])
            prefix = root / 'policies' / variant / task
            results = root / 'eval' / variant / task / 'results.json'
            t0 = time.perf_counter()
            if not _stage(f'{variant}/{task}: train-policy', ckpt_done(prefix, cfg, overrides)):
                pcfg = load_config(PolicyRunConfig, config_path(cfg.policy_config), {**cfg.policy, **overrides})
                train(pcfg, stores, prefix, progress=progress)
            timing[f'train/{variant}/{task}'] = time.perf_counter() - t0
            t0 = time.perf_counter()
            if not _stage(f'{variant}/{task}: eval-policy ({cfg.eval.episodes} layouts)', results.is_file()):
                evaluate(prefix, task, cfg.eval.episodes, cfg.eval.seed_base, cfg.eval.max_frames, results.parent,
                         progress=progress)
            timing[f'eval/{variant}/{task}'] = time.perf_counter() - t0
            r = json.loads(results.read_text())
            r['label'] = variant
            rows.append(r)
    fidelity = {}
    if 'imagined' in cfg.variants or 'real_imagined' in cfg.variants:
        for task in cfg.tasks:
            _stage(f'{task}: cloud fidelity of the imagined demos', False)
            d = data[task]
            fidelity[task] = cloud_fidelity(d['dp3']['real'], d['dp3']['imagined'], d['demos'], cfg.fidelity_frames)
    table = format_table(rows, 'variant')
    summary = {'config': to_dict(cfg), 'rows': [{k: r[k] for k in ('label', 'task', 'successes', 'episodes',
                                                                    'success_rate', 'wilson95')} for r in rows],
               'pooled': pooled(rows, wilson_interval), 'fidelity': fidelity, 'data': data, 'seconds': timing,
               'total_seconds': time.perf_counter() - t_start}
    (root / 'results.json').write_text(json.dumps(summary, indent=2, default=str))
    (root / 'table.md').write_text(table + '\n\n' + pooled_table(summary['pooled']) + '\n')
    return summary


FREE_KEYS = ('variants', 'fidelity_frames')   # may change between runs in one folder; everything else may not


def check_same_experiment(path: Path, cfg: ImitationConfig) -> None:
    """A rerun resumes only the same experiment: stages skip outputs that exist, so a folder made with other
    demos, models, exports, policy or evaluation settings would mix stale results into the table."""
    if not path.is_file():
        return
    old, new = json.loads(path.read_text()), json.loads(json.dumps(to_dict(cfg)))
    # a key added after the folder was made reads as its default there (the folder was made as the default makes it)
    defaults = json.loads(json.dumps(to_dict(ImitationConfig())))
    old = {**{k: defaults[k] for k in new if k not in old and k in defaults}, **old}
    diff = sorted(k for k in set(old) | set(new) if k not in FREE_KEYS and old.get(k) != new.get(k))
    if diff:
        raise ConfigError(f'{path.parent} holds an experiment with other settings ({", ".join(diff)}: '
                          f'{[old.get(k) for k in diff]} there, {[new.get(k) for k in diff]} now); use a new --out')


def ckpt_done(prefix: Path, cfg: ImitationConfig, overrides: dict[str, Any]) -> bool:
    """The policy at `prefix` exists and was trained for the configured number of steps."""
    from ..model import checkpoint as ckpt
    from .train import PolicyRunConfig

    if not ckpt.paths(prefix)[1].is_file():
        return False
    want = load_config(PolicyRunConfig, config_path(cfg.policy_config), {**cfg.policy, **overrides}).train.steps
    return int(ckpt.read_meta(prefix).get('extra', {}).get('steps', -1)) >= want


def pooled(rows: list[dict[str, Any]], wilson) -> dict[str, Any]:
    """Per variant, successes pooled over the tasks, with the Wilson interval of the pooled rate."""
    out: dict[str, Any] = {}
    for r in rows:
        p = out.setdefault(r['label'], {'successes': 0, 'episodes': 0})
        p['successes'] += r['successes']
        p['episodes'] += r['episodes']
    for p in out.values():
        p['success_rate'] = p['successes'] / max(p['episodes'], 1)
        p['wilson95'] = list(wilson(p['successes'], p['episodes']))
    return out


def pooled_table(p: dict[str, Any]) -> str:
    lines = ['| variant | all tasks | rate | Wilson 95% |', '| --- | --- | --- | --- |']
    for k, v in p.items():
        lines.append(f'| {k} | {v["successes"]}/{v["episodes"]} | {v["success_rate"]:.2f} | '
                     f'[{v["wilson95"][0]:.2f}, {v["wilson95"][1]:.2f}] |')
    return '\n'.join(lines)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='python -m rodyn_ros.policy.experiment',
                                          description=__doc__.split('\n')[0])
    p.add_argument('--config', help='YAML (ImitationConfig); default: config/imitation_cpu.yaml')
    p.add_argument('--out', required=True, help='experiment folder (demos, stores, policies, eval, table.md)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='override any config key')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    from ..model.checkpoint import CheckpointError
    from ..sim.scene import SimUnavailable
    from ..train.engine import parse_overrides

    try:
        cfg = load_config(ImitationConfig, args.config or config_path('imitation_cpu.yaml'), parse_overrides(args.set))
        summary = run_experiment(cfg, args.out, progress=not args.no_progress)
    except (ValueError, CheckpointError, SimUnavailable) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'\ninterrupted: rerun the same command to resume from {args.out}', file=sys.stderr)
        return 130
    print((Path(args.out) / 'table.md').read_text())
    for task, f in summary['fidelity'].items():
        if f.get('frames'):
            print(f'{task}: imagined clouds keep {f["object_points_kept"]:.2f} of the real object points (the real '
                  f'clouds {f["object_points_kept_by_real_cloud"]:.2f}) and {f["robot_points_kept"]:.2f} of the robot '
                  f'points (real {f["robot_points_kept_by_real_cloud"]:.2f}) within {f["near_m"] * 100:.0f} cm; '
                  f'mean NN distance real->imagined {f["real_to_imagined_m"] * 100:.1f} cm '
                  f'({f["frames"]} imagined frames)')
    print(f'total {summary["total_seconds"] / 60:.1f} min; results: {Path(args.out) / "results.json"}')
    return 0


if __name__ == '__main__':
    logging.basicConfig(level=os.environ.get('RODYN_LOG_LEVEL', 'WARNING'), format='%(levelname)s %(message)s')
    sys.exit(run(build_parser().parse_args()))
