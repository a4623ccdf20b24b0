"""`rodyn synthesize`: each source episode's first T0 real frames and its whole recorded action trajectory,
imagined forward by the world model into N new episodes of the same length, written as a clip store.

Per imagined episode (docs/imitation.md): frames [0, T0) are the source's real context frames, frames
[T0, L) are imagined (`imagined` per-frame flag); rgb, depth and the predicted robot mask come from the model;
actions, EE state, timestamps, intrinsics and the other per-frame low-dimensional keys (camera_pose,
mw_action) are the source's; the source's `reward` / `success` are kept as `source_reward` /
`source_success`, and `reward` is the reward head's prediction where the model has one. Its info holds
`imagined: true` and the provenance (source store / episode / uid, checkpoint and its SHA-256, seed, sample
index, the per-episode sampling seed).

Batched: episode x sample rows are imagined together, B rows per stepwise session (`RolloutSession`, which
slides its context window past max_future_frames); shorter episodes of a batch are padded by holding their
last action and the padding frames dropped. Every row draws its tokens from its own random stream, seeded
from (seed, source uid, sample index): the same seed gives the same frames whatever the batch size, the
order, or an interruption in between. Resumable: each finished episode is committed at once (the store's
atomic append under its write lock), and a rerun skips the (source, sample, seed, checkpoint) rows already
in the output. `decode_passes` P decodes each frame in P parallel passes (a checkpoint trained with
parallel_decoding, docs/model.md): the rows' uids and provenance record it, so a rerun with another decoding
makes new episodes instead of taking the old ones for its own. `future_masks: recorded` guides the imagined
frames by the source episode's robot masks (what the arm's model renders at its recorded joint positions; a
tokenizer with scene_plate then also places the scene behind the arm by them, in colour and depth); the uids
and provenance record it too.
"""
from __future__ import annotations

import argparse
import hashlib
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import ConfigError, load_config, to_dict
from ..data.clip_dataset import episode_origin, open_stores
from ..data.clip_store import REQUIRED_KEYS, ClipStore, ClipStoreError
from ..model.checkpoint import CheckpointError, read_meta
from ..model.rollout import CONTEXT_KEYS, SLIDES, RolloutSession

log = logging.getLogger(__name__)

# Source per-frame keys renamed in the imagined episode: they describe what happened in the real episode.
RENAMED = {'reward': 'source_reward', 'success': 'source_success'}
CONTEXT_MASK_MODES = ('auto', 'store', 'learned')
FUTURE_MASK_MODES = ('predicted', 'recorded')


@dataclass
class SynthConfig:
    samples: int = 1                   # imagined episodes per source episode (N)
    seed: int = 0                      # base seed; each episode's own stream is derived from it (module doc)
    batch: int = 16                    # episode x sample rows imagined together in one session
    temperature: float = 1.0           # token sampling temperature (<= 0: argmax, every sample identical)
    top_k: int | None = 100            # sample among the k most likely tokens (null: all)
    split: str = 'all'                 # source episodes of this split only: train | val | all
    val_fraction: float = 0.1          # how source episodes without an explicit split are split (ClipDataset)
    episodes: list[int] | None = None  # source episode indices (null: every episode of `split`)
    include_imagined: bool = False     # also imagine from source episodes that are imagined themselves
    context_masks: str = 'auto'        # auto: the store's masks, the mask net where a context frame has none;
                                       # store: the store's masks only (absent stay absent); learned: mask net
    mask_net: str | None = None        # mask-net checkpoint (null: the bundled models/default/mask_net)
    compiled: bool = False             # compiled fixed-shape decode step (rodyn_ros.model.fast_decode)
    decode_passes: int | None = None   # P: each frame in P parallel passes (parallel_decoding checkpoints);
                                       # null: token by token
    slide: str = 'imagined'            # past max_future_frames the session slides its context: imagined (the
                                       # frames as imagined) or anchored (their static scene set back to the
                                       # real context frame). imagined: the imitation experiment trained no
                                       # better policies on anchored episodes (docs/imitation_experiment.md)
    future_masks: str = 'predicted'    # mask guidance of the imagined frames: predicted (the model's own) or
                                       # recorded (the source episode's robot masks, what the arm's model renders
                                       # at its recorded joint positions: every imagined frame needs one)

    def __post_init__(self) -> None:
        if self.samples < 1:
            raise ConfigError(f'samples must be >= 1, got {self.samples}')
        if self.batch < 1:
            raise ConfigError(f'batch must be >= 1, got {self.batch}')
        if self.decode_passes is not None and self.decode_passes < 1:
            raise ConfigError(f'decode_passes must be >= 1 or null, got {self.decode_passes}')
        if self.slide not in SLIDES:
            raise ConfigError(f'slide must be one of {SLIDES}, got {self.slide!r}')
        if self.top_k is not None and self.top_k < 1:
            raise ConfigError(f'top_k must be >= 1 or null, got {self.top_k}')
        if self.split not in ('train', 'val', 'all'):
            raise ConfigError(f"split must be 'train', 'val' or 'all', got {self.split!r}")
        if self.future_masks not in FUTURE_MASK_MODES:
            raise ConfigError(f'future_masks must be one of {FUTURE_MASK_MODES}, got {self.future_masks!r}')
        if self.context_masks not in CONTEXT_MASK_MODES:
            raise ConfigError(f'context_masks must be one of {CONTEXT_MASK_MODES}, got {self.context_masks!r}')


@dataclass(frozen=True)
class Job:
    """One imagined episode to make: sample `sample` of source episode `episode`."""
    episode: int
    sample: int
    source_uid: str
    length: int

    def key(self, cfg: SynthConfig, sha256: str) -> str:
        return imagined_uid(self.source_uid, self.sample, cfg.seed, sha256, cfg.decode_passes, cfg.slide,
                            cfg.future_masks)


def imagined_uid(source_uid: str, sample: int, seed: int, sha256: str, passes: int | None = None,
                 slide: str = 'imagined', future_masks: str = 'predicted') -> str:
    """An imagined episode's uid: what made it. Episodes imagined before slides could be anchored, or before
    recorded future masks, have no slide / masks part (their slides re-encoded the frames as imagined, their
    guidance was the predicted masks)."""
    return (f'imagined:{source_uid}:seed{seed}:sample{sample}:{sha256[:16]}' + (f':passes{passes}' if passes else '')
            + (':anchored' if slide == 'anchored' else '')
            + (':recorded-masks' if future_masks == 'recorded' else ''))


def row_seed(seed: int, source_uid: str, sample: int) -> int:
    """The sampling seed of one imagined episode: stable across runs, batch sizes and interruptions."""
    digest = hashlib.sha256(f'rodyn-synthesize:{seed}:{source_uid}:{sample}'.encode()).digest()
    return int.from_bytes(digest[:8], 'big')


class RowSeededSession(RolloutSession):
    """A RolloutSession whose every flat row samples from its own numpy stream (inverse CDF on the same
    temperature / top-k distribution the base class samples from), so a row's tokens do not depend on
    which other rows share its batch."""

    def __init__(self, model: torch.nn.Module, context: dict[str, torch.Tensor], row_seeds: list[int],
                 temperature: float = 1.0, top_k: int | None = None, compiled: bool = False,
                 passes: int | None = None, slide: str = 'imagined'):
        if len(row_seeds) != context['rgb'].shape[0]:
            raise ValueError(f'{len(row_seeds)} row seeds for {context["rgb"].shape[0]} contexts')
        super().__init__(model, context, n_samples=1, temperature=temperature, top_k=top_k, seed=None,
                         compiled=compiled, passes=passes, slide=slide)
        self.row_rngs = [np.random.default_rng(s) for s in row_seeds]

    def _draw(self, probs: torch.Tensor) -> torch.Tensor:
        """probs (rows x n, V), row-major (n = 1 token by token, Nd for a parallel pass): each row draws its n
        uniforms from its own stream, in slot order (inverse CDF)."""
        n = probs.shape[0] // len(self.row_rngs)
        cdf = probs.double().cpu().cumsum(-1)
        u = torch.from_numpy(np.concatenate([g.random(n) for g in self.row_rngs]))[:, None] * cdf[:, -1:]
        return torch.searchsorted(cdf, u).squeeze(-1).clamp_(max=probs.shape[-1] - 1).to(probs.device)


def default_checkpoint() -> Path:
    from ..paths import model_path

    try:
        return model_path('default/world_model')
    except FileNotFoundError as exc:
        raise CheckpointError(f'no --checkpoint given and {exc}') from exc


def parse_episodes(text: str | None) -> list[int] | None:
    """'0,3,5-9' -> [0, 3, 5, 6, 7, 8, 9]; None -> None."""
    if text is None:
        return None
    out: list[int] = []
    for part in (p.strip() for p in text.split(',')):
        if not part:
            continue
        try:
            if '-' in part:
                lo, hi = (int(v) for v in part.split('-', 1))
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ConfigError(f"--episodes takes indices and ranges like '0,3,5-9', got {text!r}") from None
    return out


def _check_model_fits(model: Any, store: Any, data: str) -> None:
    """The model's training data and the source store must agree on resolution, action space and rate."""
    w, h = store.resolution
    res = model.tokenizer.cfg.resolution
    problems = []
    if (w, h) != (res, res):
        problems.append(f'the store is {w}x{h}, the model imagines {res}x{res} (convert the bags with '
                        f'bag2dataset --resolution {res} {res})')
    info = model.data_info or {}
    names = info.get('action_names')
    if names is not None and list(names) != list(store.attrs.get('action_names', [])):
        problems.append(f'action names {store.attrs.get("action_names")} vs the model\'s {names}')
    rate = info.get('rate_hz')
    if rate is not None and abs(float(rate) - float(store.attrs.get('rate_hz', rate))) > 1e-6:
        problems.append(f'the store runs at {store.attrs.get("rate_hz")} Hz, the model was trained at {rate} Hz '
                        f'(convert with bag2dataset --rate {rate})')
    if model.transformer.cfg.action_dim != len(store.attrs.get('action_names', [])):
        problems.append(f'the model takes {model.transformer.cfg.action_dim} action values, the store has '
                        f'{len(store.attrs.get("action_names", []))}')
    if problems:
        raise ClipStoreError(f'{data} cannot be imagined with this model: ' + '; '.join(problems))


def plan_jobs(store: Any, cfg: SynthConfig, t0: int) -> tuple[list[Job], list[str]]:
    """Every (source episode, sample) row to imagine, and the reasons episodes were left out."""
    from ..data.clip_dataset import episode_splits

    chosen = episode_splits(store, cfg.val_fraction)[cfg.split]
    if cfg.episodes is not None:
        bad = [i for i in cfg.episodes if not 0 <= i < store.n_episodes]
        if bad:
            raise ClipStoreError(f'episode(s) {bad} out of range: the store has {store.n_episodes}')
        wanted = set(cfg.episodes)
        chosen = [i for i in chosen if i in wanted]
    jobs, skipped = [], []
    for i in chosen:
        info = store.episodes[i]
        length = int(info.get('n_frames', store.episode_slice(i).stop - store.episode_slice(i).start))
        if episode_origin(info) == 'imagined' and not cfg.include_imagined:
            skipped.append(f'episode {i}: imagined itself (include_imagined is off)')
            continue
        if length <= t0:
            skipped.append(f'episode {i}: {length} frames, needs more than the {t0} context frames')
            continue
        uid = str(info.get('uid', f'{store.path}#{i}'))
        jobs.extend(Job(i, s, uid, length) for s in range(cfg.samples))
    return jobs, skipped


class _ContextMasks:
    """Context robot masks: the store's, or the mask net's where the store has none (cfg.context_masks)."""

    def __init__(self, mode: str, checkpoint: str | None, device: torch.device):
        self.mode, self.checkpoint, self.device = mode, checkpoint, device
        self.net = None
        self.used_net = False

    def _load(self) -> None:
        if self.net is None:
            from ..model.checkpoint_kinds import load_mask_net
            from ..paths import model_path

            path = self.checkpoint or model_path('default/mask_net')
            self.net = load_mask_net(path, self.device)
            self.checkpoint = str(path)

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, valid: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, str]:
        """(mask, valid, where each came from) for T0 context frames."""
        need = np.ones_like(valid) if self.mode == 'learned' else ~valid
        if self.mode == 'store' or not need.any():
            return mask, valid, 'store'
        try:
            self._load()
        except (FileNotFoundError, CheckpointError) as exc:
            if self.mode == 'learned':
                raise CheckpointError(f'context_masks learned needs a mask net: {exc}') from exc
            log.warning('context frames without a robot mask and no mask net (%s): masks stay absent', exc)
            self.mode = 'store'
            return mask, valid, 'store'
        self.used_net = True
        with torch.no_grad():
            prob = self.net.predict(torch.from_numpy(rgb[need]).to(self.device),
                                    torch.from_numpy(depth[need]).to(self.device)).cpu().numpy()
        mask, valid = mask.copy(), valid.copy()
        mask[need] = (prob > 0.5).astype(mask.dtype)
        valid[need] = True
        return mask, valid, 'learned' if need.all() else 'store+learned'


def _episode_arrays(src: dict[str, np.ndarray], ctx_mask: np.ndarray, ctx_valid: np.ndarray, t0: int,
                    pred: dict[str, np.ndarray | None], keys: list[str]) -> dict[str, np.ndarray]:
    """One imagined episode's per-frame arrays (module docstring): real context + imagined frames."""
    n = len(src['timestamp'])
    k = n - t0
    h, w = src['rgb'].shape[1:3]
    out: dict[str, np.ndarray] = {}
    out['rgb'] = np.concatenate([src['rgb'][:t0], pred['rgb'][:k]])
    depth = pred['depth'][:k] if pred['depth'] is not None else np.full((k, h, w), np.nan, np.float32)
    out['depth'] = np.concatenate([src['depth'][:t0], depth.astype(np.float32)])
    if pred['mask'] is not None:
        mask, mvalid = (pred['mask'][:k] > 0.5).astype(np.uint8), np.ones(k, bool)
    else:
        mask, mvalid = np.zeros((k, h, w), np.uint8), np.zeros(k, bool)
    out['robot_mask'] = np.concatenate([ctx_mask.astype(np.uint8), mask])
    out['robot_mask_valid'] = np.concatenate([ctx_valid.astype(bool), mvalid])
    out['object_mask'] = np.concatenate([src['object_mask'][:t0], np.zeros((k, h, w), np.uint8)])
    out['object_mask_valid'] = np.concatenate([src['object_mask_valid'][:t0], np.zeros(k, bool)])
    for key in ('ee_pose', 'gripper', 'action', 'timestamp', 'intrinsics'):
        out[key] = src[key]
    for key in keys:   # the other low-dimensional per-frame keys of the source
        if key not in REQUIRED_KEYS:
            out[RENAMED.get(key, key)] = src[key]
    out['imagined'] = np.r_[np.zeros(t0, bool), np.ones(k, bool)]
    if pred['reward'] is not None:
        # reward[t]: transition t -> t+1. Context transitions are real: the source's reward where it has
        # one (NaN = unknown); from the newest context frame on, the head's prediction; last frame 0.
        reward = np.full(n, np.nan, np.float32)
        if 'reward' in src:
            reward[:t0 - 1] = src['reward'][:t0 - 1]
        reward[t0 - 1:n - 1] = pred['reward'][:k]
        reward[n - 1] = 0.0
        out['reward'] = reward
    return out


def _joined(parts: list[Any], name: str) -> np.ndarray | None:
    """One RolloutResult field over the session's step calls: (B, frames, ...) numpy, None if absent."""
    vals = [getattr(r, name) for r in parts]
    return None if vals[0] is None else torch.cat(vals, dim=2)[:, 0].cpu().numpy()


def _low_dim_keys(store: Any) -> list[str]:
    """Per-frame keys of the source copied into imagined episodes: every non-image key."""
    keys = []
    for key in store.keys:
        if key in REQUIRED_KEYS or key == 'imagined':
            continue
        if len(store.data[key].shape) <= 2:
            keys.append(key)
    return sorted(keys)


def synthesize(data: str | Path, checkpoint: str | Path | None, out: str | Path, cfg: SynthConfig,
               device: str = 'cpu', progress: bool = True) -> dict[str, Any]:
    """Imagine every planned row not yet in `out` (module docstring); returns a summary."""
    from tqdm import tqdm

    from ..model.checkpoint_kinds import load_world_model

    ckpt_path = Path(checkpoint) if checkpoint is not None else default_checkpoint()
    sha = str(read_meta(ckpt_path, 'world_model').get('sha256'))
    src = open_stores(data)
    src_paths = [Path(p).resolve() for p in getattr(src, 'paths', [src.path])]
    if Path(out).resolve() in src_paths:
        raise ClipStoreError(f'--out {out} is the source store; write the imagined episodes to a new store')
    dev = torch.device(device)
    model = load_world_model(ckpt_path, dev)
    _check_model_fits(model, src, str(data))
    t0 = model.context_frames
    jobs, skipped = plan_jobs(src, cfg, t0)
    for why in skipped:
        log.warning('not imagined: %s', why)
    extra_keys = _low_dim_keys(src)
    has_reward_head = model.transformer.reward is not None
    if cfg.decode_passes is not None and not model.transformer.cfg.parallel_decoding:
        raise ConfigError(f'decode_passes={cfg.decode_passes}: {ckpt_path} was not trained with parallel_decoding')
    if cfg.future_masks == 'recorded' and not model.transformer.cfg.mask_guidance:
        raise ConfigError(f'future_masks recorded: {ckpt_path} has no mask guidance to feed them to')
    store = ClipStore.open_or_create(out, resolution=src.resolution, rate_hz=float(src.attrs['rate_hz']),
                                     action_names=tuple(src.attrs['action_names']),
                                     action_definition=src.attrs['action_definition'],
                                     chunk_frames=int(src.attrs.get('chunk_frames', 16)),
                                     attrs={'converter': 'rodyn synthesize', 'imagined': True})
    have = {e.get('uid') for e in store.episodes}
    todo = [j for j in jobs if j.key(cfg, sha) not in have]
    masks = _ContextMasks(cfg.context_masks, cfg.mask_net, dev)
    total = sum(j.length - t0 for j in todo)
    bar = tqdm(total=total, desc='imagined frames', unit='frame', disable=not progress)
    t_start = time.perf_counter()
    frames = written = 0
    chunk = model.transformer.cfg.max_future_frames
    keys = {id(j): j.key(cfg, sha) for j in todo}
    try:
        for b0 in range(0, len(todo), cfg.batch):
            with store.writing():   # re-read: another run into the same --out may have committed meanwhile
                have = {e.get('uid') for e in store.episodes}
            batch = [j for j in todo[b0:b0 + cfg.batch] if keys[id(j)] not in have]
            if not batch:
                continue
            episodes = {j.episode: src.episode(j.episode) for j in batch}
            ctx_np: dict[str, list[np.ndarray]] = {k: [] for k in CONTEXT_KEYS}
            mask_src = {}
            for j in batch:
                ep = episodes[j.episode]
                m, v, where = masks(ep['rgb'][:t0], ep['depth'][:t0], ep['robot_mask'][:t0],
                                    ep['robot_mask_valid'][:t0].astype(bool))
                mask_src[j] = (m, v, where)
                for k in CONTEXT_KEYS:
                    ctx_np[k].append({'robot_mask': m, 'robot_mask_valid': v}.get(k, ep[k][:t0]))
            context = {k: torch.from_numpy(np.stack(v)) for k, v in ctx_np.items()}
            horizon = max(j.length for j in batch) - t0
            acts = np.stack([np.concatenate([episodes[j.episode]['action'][t0 - 1:j.length - 1],
                                             np.repeat(episodes[j.episode]['action'][j.length - 2:j.length - 1],
                                                       horizon - (j.length - t0), axis=0)])
                             for j in batch]).astype(np.float32)
            known = _recorded_masks(episodes, batch, t0, horizon) if cfg.future_masks == 'recorded' else None
            session = RowSeededSession(model, context, [row_seed(cfg.seed, j.source_uid, j.sample) for j in batch],
                                       cfg.temperature, cfg.top_k, cfg.compiled, cfg.decode_passes, cfg.slide)
            parts: list[Any] = []
            for k0 in range(0, horizon, chunk):
                res = session.step(torch.from_numpy(acts[:, k0:k0 + chunk]),
                                   None if known is None else torch.from_numpy(known[:, k0:k0 + chunk]))
                parts.append(res)
                k1 = min(horizon, k0 + chunk)
                real = sum(max(0, min(j.length - t0, k1) - k0) for j in batch)
                frames += real
                bar.update(real)
            rgb, depth, mask, reward = (_joined(parts, name) for name in ('rgb', 'depth', 'mask', 'reward'))
            for r, j in enumerate(batch):
                ep = episodes[j.episode]
                m, v, where = mask_src[j]
                pred = {'rgb': rgb[r], 'depth': None if depth is None else depth[r],
                        'mask': None if mask is None else mask[r], 'reward': None if reward is None else reward[r]}
                arrays = _episode_arrays(ep, m, v, t0, pred, extra_keys)
                info = _episode_info(src, j, cfg, ckpt_path, sha, t0, where, session.slides, has_reward_head,
                                     str(data))
                if store.append_new_episode(arrays, info) is not None:   # check + commit under the lock
                    written += 1
                bar.set_postfix(episodes=written)
    except BaseException:
        if written == 0:
            store.discard_if_empty()   # e.g. a damaged source episode: no empty output store left behind
        raise
    finally:
        bar.close()
    return {'store': str(store.path), 'episodes': store.n_episodes, 'new_episodes': written,
            'skipped_rows': len(jobs) - written, 'not_imagined': skipped, 'new_frames': frames,
            'seconds': time.perf_counter() - t_start, 'checkpoint_sha256': sha,
            'mask_net': masks.checkpoint if masks.used_net else None}


def _recorded_masks(episodes: dict[int, dict[str, np.ndarray]], batch: list[Job], t0: int, horizon: int
                    ) -> np.ndarray:
    """future_masks 'recorded': the source episodes' robot masks of the imagined frames (B, horizon, h, w) float32,
    a shorter episode padded with its last mask (its padding frames hold the last action and are dropped)."""
    rows = []
    for j in batch:
        ep = episodes[j.episode]
        valid = ep['robot_mask_valid'][t0:j.length].astype(bool)
        if not valid.all():
            missing = [int(i) + t0 for i in np.flatnonzero(~valid)]
            raise ConfigError(f'future_masks recorded: source episode {j.episode} has no robot mask in frame(s) '
                              f'{missing[:5]}{" ..." if len(missing) > 5 else ""}; use future_masks predicted')
        m = (ep['robot_mask'][t0:j.length] > 0).astype(np.float32)
        rows.append(np.concatenate([m, np.repeat(m[-1:], horizon - len(m), axis=0)]))
    return np.stack(rows)


def _episode_info(src: Any, job: Job, cfg: SynthConfig, ckpt_path: Path, sha: str, t0: int, ctx_masks: str,
                  slides: int, has_reward_head: bool, data: str) -> dict[str, Any]:
    info_src = src.episodes[job.episode]
    source_store = info_src.get('store', str(src.path))
    info = {
        'uid': job.key(cfg, sha),
        'source': f'rodyn synthesize: episode {job.episode} of {source_store}, sample {job.sample}',
        'source_kind': 'imagined',
        'imagined': True,
        # The split follows the source episode: imagined copies of a val demo never land in train.
        'split_key': str(info_src.get('split_key', job.source_uid)),
        'provenance': {
            'source_store': str(Path(source_store).resolve()), 'source_episode': job.episode,
            'source_uid': job.source_uid, 'data': data,
            'checkpoint': str(ckpt_path), 'checkpoint_sha256': sha,
            'seed': cfg.seed, 'sample_index': job.sample, 'samples': cfg.samples,
            'row_seed': row_seed(cfg.seed, job.source_uid, job.sample),
            'temperature': cfg.temperature, 'top_k': cfg.top_k,
            'decode_passes': cfg.decode_passes,   # null: token by token
            'slide': cfg.slide,
            'future_masks': cfg.future_masks,
            'real_context_frames': t0,
            'note': f'frames 0..{t0 - 1} are the source episode\'s real context frames; frames {t0}.. are '
                    'imagined from its recorded actions',
            'context_masks': ctx_masks, 'context_slides': slides,
            'reward': 'reward head (context transitions: source reward)' if has_reward_head else None,
            'torch': torch.__version__,
            'created': time.strftime('%Y-%m-%dT%H:%M:%S'),
        },
    }
    for key in ('task', 'split', 'distortion_model', 'distortion', 'start_ns', 'end_ns', 'camera'):
        if key in info_src:
            info[key] = info_src[key]
    for key in ('seed', 'solved', 'success_step', 'stride', 'sim_dt_s'):   # what the source's info said
        if key in info_src:
            info['provenance'][f'source_{key}'] = info_src[key]
    return info


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn synthesize', description=__doc__.split('\n')[0])
    p.add_argument('--data', required=True, help='source clip store(s): a path, a,b or a glob')
    p.add_argument('--checkpoint', help='world-model checkpoint prefix (default: the bundled '
                                        'models/default/world_model)')
    p.add_argument('--out', required=True, help='clip store for the imagined episodes (created, or resumed)')
    p.add_argument('--config', help='YAML with SynthConfig keys (rodyn_ros/synth/synthesize.py); flags override it')
    p.add_argument('--samples', type=int, help='imagined episodes per source episode (default 1)')
    p.add_argument('--episodes', help="source episode indices, e.g. '0,3,5-9' (default: all of --split)")
    p.add_argument('--split', choices=['train', 'val', 'all'], help='source episodes of this split (default all)')
    p.add_argument('--batch', type=int, help='episode x sample rows imagined together (default 16)')
    p.add_argument('--seed', type=int, help='base seed (default 0): same seed, same frames')
    p.add_argument('--temperature', type=float)
    p.add_argument('--top-k', type=int)
    p.add_argument('--context-masks', choices=list(CONTEXT_MASK_MODES),
                   help='context robot masks: auto (store, mask net where absent), store, learned')
    p.add_argument('--mask-net', help='mask-net checkpoint for --context-masks auto/learned '
                                      '(default models/default/mask_net)')
    p.add_argument('--compiled', action='store_true', help='compiled decode step (fast_decode)')
    p.add_argument('--decode-passes', type=int, help='decode each frame in this many parallel passes (checkpoints '
                                                     'trained with parallel_decoding; default: token by token)')
    p.add_argument('--slide', choices=list(SLIDES),
                   help='past max_future_frames: what a slide re-encodes (default imagined: the frames as imagined; '
                        'anchored: their static scene set back to the real context frame, a fixed camera)')
    p.add_argument('--future-masks', choices=list(FUTURE_MASK_MODES),
                   help="mask guidance of the imagined frames (default predicted: the model's own; recorded: the "
                        "source episode's robot masks, what the arm's model renders at its joint positions)")
    p.add_argument('--device', default='cpu', help='cpu, cuda, cuda:1, or auto')
    p.add_argument('--threads', type=int, default=0, help='torch CPU threads (0: torch default)')
    p.add_argument('--no-progress', action='store_true')
    return p


def config_from_args(args: argparse.Namespace) -> SynthConfig:
    overrides = {k: v for k, v in (('samples', args.samples), ('split', args.split), ('batch', args.batch),
                                   ('seed', args.seed), ('temperature', args.temperature), ('top_k', args.top_k),
                                   ('context_masks', args.context_masks), ('mask_net', args.mask_net),
                                   ('decode_passes', args.decode_passes), ('slide', args.slide),
                                   ('future_masks', args.future_masks),
                                   ('episodes', parse_episodes(args.episodes))) if v is not None}
    if args.compiled:
        overrides['compiled'] = True
    return load_config(SynthConfig, args.config, overrides)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    device = args.device
    if device == 'auto':
        device = 'cuda' if torch.cuda.is_available() else 'cpu'
    if device.startswith('cuda') and not torch.cuda.is_available():
        print(f'error: --device {args.device} but CUDA is not available', file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        summary = synthesize(args.data, args.checkpoint, args.out, cfg, device, progress=not args.no_progress)
    except KeyboardInterrupt:
        n = ClipStore(args.out).n_episodes if (Path(args.out) / '.zgroup').is_file() else 0
        print(f'\ninterrupted: {args.out} holds {n} complete imagined episode(s); run the same command again to '
              'resume.', file=sys.stderr)
        return 130
    rate = summary['new_frames'] / max(summary['seconds'], 1e-9)
    print(f'{summary["store"]}: {summary["episodes"]} imagined episode(s) ({summary["new_episodes"]} new, '
          f'{summary["skipped_rows"]} already there); {summary["new_frames"]} frames imagined in '
          f'{summary["seconds"]:.1f} s ({rate:.1f} frames/s); checkpoint sha256 {summary["checkpoint_sha256"][:12]}')
    for why in summary['not_imagined']:
        print(f'  not imagined: {why}')
    log.info('config: %s', to_dict(cfg))
    return 0
