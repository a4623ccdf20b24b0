"""`rodyn train-ar`: train the mask-guided transformer on a frozen tokenizer's tokens.

Tokens are computed once per window (T0 + K frames, stride 1) and cached in `--out` (`tokens_<split>.npz`,
keyed by the tokenizer checksum and the window settings), so training epochs cost only the transformer.
The cache also holds what each transition token needs: actions, the pooled robot masks (observed for the
context frames, the tokenizer's reconstruction for future frames, which is what a rollout feeds back) and
rewards when the store has them. Writes `last.*` (resume) and `world_model.*` (tokenizer + transformer in one
self-contained checkpoint) like train-tokenizer.
"""
from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel as DDP

from ..config import ConfigError, from_dict, to_dict
from ..data.clip_dataset import ClipDataset
from ..model import checkpoint as ckpt
from ..model.checkpoint_kinds import WORLD_MODEL as KIND
from ..model.checkpoint_kinds import load_tokenizer_with_meta, save_world_model, state_tensors, world_model_config
from ..model.shift_predictor import (
    codes_to_px,
    predicted_shift,
    shift_loss,
    training_predictions,
    transition_states,
)
from ..model.token_windows import WINDOW_KEYS, batch_from, encode_windows
from ..model.tokenizer import Tokenizer, TokenizerConfig, count_parameters, quantize_shift
from ..model.transformer import TransformerConfig, WorldTransformer
from ..runtime import autocast, setup_distributed
from . import engine

CACHE_VERSION = 2   # 2: frame 0's EE state and the pooled object layer (the shift predictor's inputs)


@dataclass
class ARTrainConfig:
    tokenizer: str = ''              # tokenizer checkpoint prefix (required; --tokenizer)
    init: str = ''                   # world-model checkpoint prefix to start from (a new run only; --init)
    context_frames: int = 2
    future_frames: int = 8
    batch_size: int = 16
    lr: float = 6e-4
    weight_decay: float = 0.1
    warmup_steps: int = 100
    steps: int = 3000
    grad_clip: float = 1.0
    reward_weight: float = 1.0
    val_every: int = 250
    val_batches: int = 8
    ckpt_every: int = 250
    log_every: int = 10
    seed: int = 0
    val_fraction: float = 0.1
    device: str = 'auto'
    encode_batch: int = 32           # windows per tokenizer batch when building the token cache
    window_stride: int = 1           # frames between the starts of two cached training windows (1: every
                                     #   window; 2 halves the cache's encoding cost, e.g. for a CPU fine-tune)
    shift_weight: float = 1.0        # weight of the shift predictor's loss (model.shift_predictor)
    shift_only: bool = False         # train the shift predictor alone; the transformer stays as --init gave it

    def __post_init__(self) -> None:
        engine.check_train_section(self, ('context_frames', 'future_frames', 'batch_size', 'steps', 'val_every',
                                          'val_batches', 'ckpt_every', 'log_every', 'encode_batch',
                                          'window_stride'),
                                   ('warmup_steps',), ('lr', 'grad_clip', 'shift_weight'), ('val_fraction',))


@dataclass
class ARRunConfig:
    model: TransformerConfig = field(default_factory=TransformerConfig)
    train: ARTrainConfig = field(default_factory=ARTrainConfig)


# -- token cache -------------------------------------------------------------------------------------------


def token_cache(tok: Tokenizer, tok_sha: str, data: str | Path, split: str, tc: ARTrainConfig, mask_size: int,
                out: Path, device, progress: bool, main: bool) -> dict[str, np.ndarray]:
    """Load the cached tokens of a split, or build and save them."""
    key = {'version': CACHE_VERSION, 'tokenizer': tok_sha, 'data': str(Path(data).resolve()), 'split': split,
           't0': tc.context_frames, 'k': tc.future_frames, 'val_fraction': tc.val_fraction, 'seed': tc.seed,
           'mask_size': mask_size, **({'stride': tc.window_stride} if tc.window_stride != 1 else {})}
    path = out / f'tokens_{split}.npz'
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if str(z['key']) == repr(key):
                return {k: z[k] for k in z.files if k != 'key'}
    ds = ClipDataset(data, tc.context_frames, tc.future_frames, split, tc.val_fraction, tc.seed, keys=WINDOW_KEYS,
                     stride=tc.window_stride)
    if 'reward' in ds.store.keys:
        ds = ClipDataset(data, tc.context_frames, tc.future_frames, split, tc.val_fraction, tc.seed,
                         keys=[*WINDOW_KEYS, 'reward'], stride=tc.window_stride)
    arrays = encode_windows(tok, ds, mask_size, tc.encode_batch, device, progress and main, f'tokens ({split})')
    if main:
        tmp = path.with_name(path.stem + '.tmp.npz')
        np.savez(tmp, key=np.array(repr(key)), **arrays)
        tmp.replace(path)
    return arrays


# -- training ----------------------------------------------------------------------------------------------
def train(cfg: ARRunConfig, data: str | Path, out: str | Path, progress: bool = True) -> dict[str, Any]:
    tc = cfg.train
    if not tc.tokenizer:
        raise ConfigError('train.tokenizer (--tokenizer) is required: the tokenizer checkpoint to train on')
    cadence = engine.Cadence(tc.steps, tc.log_every, tc.val_every, tc.ckpt_every, tc.lr, tc.warmup_steps)
    d = setup_distributed(tc.device)
    out = Path(out)
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(tc.seed + d.rank)
    tok, tok_meta = load_tokenizer_with_meta(tc.tokenizer, d.device)
    tok.requires_grad_(False)
    last = out / 'last'
    resume = ckpt.paths(last)[1].is_file()
    if resume:
        meta, tensors = ckpt.load(last, KIND)
        saved = from_dict(ARRunConfig, meta['config']['run'], where=f'{last} config')
        if meta['config']['tokenizer_sha256'] != tok_meta['sha256']:
            raise ckpt.CheckpointError(f'{out} was trained on another tokenizer checkpoint; use a new --out')
        cfg = dataclasses.replace(cfg, model=saved.model)
    init_tensors = None
    if tc.init and not resume:   # before the token cache: its masks are pooled at the checkpoint's mask_size
        cfg, init_tensors = init_from(cfg, tc.init, tok_meta, tok.cfg)
    train_tok = token_cache(tok, tok_meta['sha256'], data, 'train', tc, cfg.model.mask_size, out, d.device,
                            progress, d.main)
    val_tok = None
    try:
        val_tok = token_cache(tok, tok_meta['sha256'], data, 'val', tc, cfg.model.mask_size, out, d.device,
                              progress, d.main)
    except ValueError:
        pass
    if init_tensors is None and not resume:
        stats = ClipDataset(data, tc.context_frames, tc.future_frames, 'train', tc.val_fraction, tc.seed).stats
        a = stats.get('action', {})
        tcfg = tok.cfg
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(
            cfg.model, context_frames=tc.context_frames, max_future_frames=max(cfg.model.max_future_frames,
                                                                               tc.future_frames),
            context_tokens=tcfg.context_tokens, dynamics_tokens=tcfg.dynamics_tokens,
            context_vocab=tcfg.context_codebook, dynamics_vocab=tcfg.dynamics_vocab,
            code_tokens=tcfg.code_tokens, code_vocab=tcfg.code_vocab,
            action_dim=train_tok['actions'].shape[-1],
            action_mean=[float(v) for v in a.get('mean', [0.0] * 8)],
            action_std=[max(float(v), 1e-3) for v in a.get('std', [1.0] * 8)],
            reward_head=cfg.model.reward_head and 'rewards' in train_tok,
            reward_scale=max(float(train_tok['rewards'].std()), 1e-3) if 'rewards' in train_tok else 1.0))
    if cfg.model.shift_predictor and not resume and (init_tensors is None or not any(
            k.startswith('shift_predictor.') for k in init_tensors)):
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(
            cfg.model, shift_delta_std=delta_spread(train_tok, cfg.model.action_dim, cfg.model.shift_target,
                                                    tc.context_frames)))
    if cfg.model.shift_predictor and not tok.cfg.object_code:
        raise ConfigError('model.shift_predictor predicts object_code\'s shift tokens: train.tokenizer has no '
                          'object_code')
    if cfg.model.shift_predictor and d.enabled:
        raise ConfigError('model.shift_predictor trains on one process (its loss is outside the DDP forward): train '
                          'the transformer with torchrun first, then the predictor with train.shift_only=true')
    if tc.shift_only and not cfg.model.shift_predictor:
        raise ConfigError('train.shift_only trains the shift predictor alone: set model.shift_predictor=true')
    if tc.shift_only and init_tensors is None and not resume:
        raise ConfigError('train.shift_only keeps the transformer as it is: it needs --init (a trained world model)')
    store_attrs = ClipDataset(data, 1, 0, 'all').store.attrs
    data_info = {'rate_hz': float(store_attrs['rate_hz']), 'resolution': list(store_attrs['resolution']),
                 'action_names': list(store_attrs['action_names']),
                 'action_definition': store_attrs['action_definition']}
    model = WorldTransformer(cfg.model).to(d.device)
    trained = model.shift_predictor if tc.shift_only else model
    opt = torch.optim.AdamW(trained.parameters(), lr=tc.lr, weight_decay=tc.weight_decay, betas=(0.9, 0.95))
    step = 0
    if resume:
        ckpt.load_into(model, tensors, 'transformer.')
        ckpt.load_optimizer(opt, tensors, meta['extra']['optim'], 'optim.')
        step = int(meta['extra']['step'])
    elif init_tensors is not None:
        load_init(model, init_tensors)
    ddp = DDP(model) if d.enabled else model
    log = engine.JsonlLog(out / 'log.jsonl', d.main)
    n_train = train_tok['ctx'].shape[0]
    if d.main and not resume:
        log.write(event='start', params=count_parameters(model), config=to_dict(cfg), train_windows=n_train,
                  val_windows=0 if val_tok is None else val_tok['ctx'].shape[0], world=d.world)
    # Each rank draws from its own shard of the cached windows (windows rank, rank + world, ...), with a
    # distinct random stream per rank and resume point.
    shard = np.arange(d.rank, n_train, d.world) if n_train >= d.world else np.arange(n_train)
    rng = np.random.default_rng(tc.seed * 1000 + d.rank + step)
    bs = min(tc.batch_size, len(shard))
    tokens_per_step = bs * cfg.model.max_len

    def step_fn(step: int, lr: float) -> tuple[dict[str, float], int]:
        b = batch_from(train_tok, rng.choice(shard, size=bs), d.device)
        model.train()
        res: dict[str, torch.Tensor] = {}
        with autocast(d.device):
            if not tc.shift_only:
                res = ddp(b['ctx_ids'], b['dyn_ids'], b['actions'], b['masks'], b.get('rewards'))
                loss = res['ce'] + (tc.reward_weight * res['reward'] if 'reward' in res else 0.0)
                if 'ce_parallel' in res:
                    loss = loss + cfg.model.parallel_weight * res['ce_parallel']
            else:
                loss = torch.zeros((), device=d.device)
            if cfg.model.shift_predictor:
                res['shift'] = shift_predictor_loss(model, tok.cfg, b, tc.context_frames)[0]
                loss = loss + tc.shift_weight * res['shift']
        opt.zero_grad(set_to_none=True)
        loss.backward()
        logs = {'grad_norm': float(torch.nn.utils.clip_grad_norm_(trained.parameters(), tc.grad_clip))}
        if 'ce' in res:
            logs['ce'] = float(res['ce'].detach())
        if 'shift' in res:
            logs['shift'] = float(res['shift'].detach())
        opt.step()
        if 'reward' in res:
            logs['reward'] = float(res['reward'].detach())
        if 'ce_parallel' in res:
            logs['ce_parallel'] = float(res['ce_parallel'].detach())
        return logs, tokens_per_step

    def save(step: int, results: dict[str, Any]) -> None:
        if not d.main:
            return
        config = world_model_config(to_dict(cfg), cfg.model, tok_meta, data_info)
        ot, ometa = ckpt.optimizer_tensors(opt)
        ckpt.save(last, KIND, config, {**state_tensors(model, 'transformer.'), **ot},
                  {'step': step, 'optim': ometa, 'data': str(data)})
        save_world_model(out / 'world_model', tok, model, config, {'step': step, 'data': str(data),
                                                                    'results': results})

    step, results = engine.run_loop(
        'world model', cadence, step, step_fn, d=d, log=log, optimizers=[opt], save=save,
        validate=(lambda step: validate(model, val_tok, tc, d.device, tok.cfg)) if val_tok is not None else None,
        progress=progress, rate_unit='tokens_per_s',
        postfix=lambda logs, rate: {**({'ce': f'{logs["ce"]:.3f}'} if 'ce' in logs else {}),
                                    **({'shift': f'{logs["shift"]:.3f}'} if 'shift' in logs else {}),
                                    'tok_s': f'{rate:.0f}'})
    return {'step': step, 'results': results, 'checkpoint': str(out / 'world_model')}


def init_from(cfg: ARRunConfig, init: str, tok_meta: dict[str, Any], tok_cfg: TokenizerConfig | None = None
              ) -> tuple[ARRunConfig, dict[str, torch.Tensor]]:
    """The run config of a run that starts from the world-model checkpoint `init`: its transformer's
    architecture and data statistics (they must fit its weights), with the parallel-decoding keys and the dropout
    of this config (what a fine-tune from it may change). The checkpoint must be of the same tokenizer, or of the one
    train.tokenizer descends from by fine-tunes (`rodyn train-tokenizer --init`: its codes start as that one's).
    A tokenizer that adds object_code tokens to the checkpoint's frames (`tok_cfg`) widens the token layout:
    `load_init` then starts the new slots and ids fresh."""
    meta, tensors = ckpt.load(init, KIND)
    lineage = tok_meta.get('extra', {}).get('init') or {}
    ancestors = lineage.get('ancestors') if isinstance(lineage.get('ancestors'), list) else []
    allowed = {tok_meta['sha256'], lineage.get('tokenizer_sha256'), *ancestors} - {None}
    if meta['config'].get('tokenizer_sha256') not in allowed:
        raise ConfigError(f'--init {init} was trained on another tokenizer than train.tokenizer (nor on the one '
                          'train.tokenizer was fine-tuned from)')
    saved = from_dict(TransformerConfig, meta['config']['model'], where=f'{init} model config')
    tc = cfg.train
    if saved.context_frames != tc.context_frames or tc.future_frames > saved.max_future_frames:
        raise ConfigError(f'--init {init} has {saved.context_frames} context frames and max_future_frames '
                          f'{saved.max_future_frames}; train.context_frames={tc.context_frames} and '
                          f'train.future_frames={tc.future_frames} must fit them')
    # dropout is a training knob, not architecture: a fine-tune takes this config's (model.dropout)
    model = dataclasses.replace(saved, parallel_decoding=saved.parallel_decoding or cfg.model.parallel_decoding,
                                parallel_weight=cfg.model.parallel_weight, dropout=cfg.model.dropout)
    if cfg.model.shift_predictor and not saved.shift_predictor:   # a fine-tune may add the shift predictor
        model = dataclasses.replace(model, shift_predictor=True, shift_width=cfg.model.shift_width,
                                    shift_target=cfg.model.shift_target)
    if tok_cfg is not None and (tok_cfg.dynamics_tokens, tok_cfg.dynamics_vocab) != (saved.dynamics_tokens,
                                                                                   saved.dynamics_vocab):
        if (saved.code_tokens or (saved.dynamics_tokens, saved.dynamics_vocab)
                != (tok_cfg.quantized_tokens, tok_cfg.dynamics_codebook)):
            raise ConfigError(f'--init {init} has {saved.dynamics_tokens} tokens per future frame over '
                              f'{saved.dynamics_vocab} ids; train.tokenizer has {tok_cfg.dynamics_tokens} over '
                              f'{tok_cfg.dynamics_vocab}, which is not the same frames with object_code added')
        model = dataclasses.replace(model, dynamics_tokens=tok_cfg.dynamics_tokens,
                                    dynamics_vocab=tok_cfg.dynamics_vocab, code_tokens=tok_cfg.code_tokens,
                                    code_vocab=tok_cfg.code_vocab)
    return dataclasses.replace(cfg, model=model), {k[len('transformer.'):]: v.float() for k, v in tensors.items()
                                                   if k.startswith('transformer.')}


def load_init(model: WorldTransformer, tensors: dict[str, torch.Tensor]) -> None:
    """Load `init_from`'s weights; only the parameters a fine-tune adds (mask_embed, the shift predictor) may be
    missing."""
    own = model.state_dict()
    missing = sorted(set(own) - set(tensors))
    if {k for k in missing if k not in ('mask_embed', 'shift_delta_std') and not k.startswith('shift_predictor.')}:
        raise ckpt.CheckpointError(f'--init checkpoint lacks {missing[:5]}')
    tensors = {**tensors, **widen_token_layout(model, tensors)}
    ckpt.load_into(model, {**tensors, **{k: own[k] for k in missing}})


def widen_token_layout(model: WorldTransformer, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A checkpoint's token tables widened to `model`'s object_code layout (`init_from`): the codebook's ids,
    the context's, [E] and the quantized slots keep their trained rows; the code ids and code slots start as this
    model's fresh initialization. Nothing when the layout is the checkpoint's."""
    cfg, own = model.cfg, model.state_dict()
    old_vocab = tensors['head.weight'].shape[0]
    old_slots = tensors['dynamics_slot'].shape[0]
    if (old_vocab, old_slots) == (cfg.dynamics_vocab, cfg.dynamics_tokens):
        return {}
    out = {}
    embed = own['token_embed.weight'].clone()
    n = cfg.context_vocab + old_vocab
    embed[:n] = tensors['token_embed.weight'][:n]
    embed[cfg.pad_id] = tensors['token_embed.weight'][n]                    # [E]
    out['token_embed.weight'] = embed
    head = own['head.weight'].clone()
    head[:old_vocab] = tensors['head.weight']
    out['head.weight'] = head
    slots = own['dynamics_slot'].clone()
    slots[:old_slots] = tensors['dynamics_slot']
    out['dynamics_slot'] = slots
    return out


@torch.no_grad()
def validate(model: WorldTransformer, arrays: dict[str, np.ndarray], tc: ARTrainConfig, device,
             tok_cfg: TokenizerConfig | None = None) -> dict[str, float]:
    """Teacher-forced cross-entropy and next-token accuracy on held-out windows (with code tokens, also their
    accuracy alone: 'val_code_acc'; with the shift predictor its loss, its step's mean error in pixels and the
    accuracy of the code tokens it gives: 'val_shift', 'val_shift_err_px', 'val_shift_code_acc')."""
    model.eval()
    n = arrays['ctx'].shape[0]
    idx_all = np.arange(n)[:: max(1, n // (tc.val_batches * tc.batch_size))][: tc.val_batches * tc.batch_size]
    ce, acc, count, reward, par_ce, par_acc, code_acc = 0.0, 0.0, 0, 0.0, 0.0, 0.0, 0.0
    shift = {'val_shift': 0.0, 'val_shift_err_px': 0.0, 'val_shift_code_acc': 0.0}
    gen = torch.Generator().manual_seed(0)    # the same [M] slots at every validation
    for start in range(0, len(idx_all), tc.batch_size):
        idx = idx_all[start:start + tc.batch_size]
        b = batch_from(arrays, idx, device)
        res = model(b['ctx_ids'], b['dyn_ids'], b['actions'], b['masks'], b.get('rewards'), generator=gen)
        pred = res['logits'].argmax(-1)
        if 'ce_parallel' in res:
            m = res['masked'].flatten(1)
            hit = (res['logits_parallel'].argmax(-1) == b['dyn_ids'].flatten(1)) & m
            par_ce += float(res['ce_parallel']) * len(idx)
            par_acc += float(hit.sum() / m.sum().clamp(min=1)) * len(idx)
        acc += float((pred == b['dyn_ids'].flatten(1)).float().mean()) * len(idx)
        if model.cfg.code_tokens:   # the object_code slots alone: is the object's shift predicted?
            code = (pred == b['dyn_ids'].flatten(1)).view_as(b['dyn_ids'])[..., -model.cfg.code_tokens:]
            code_acc += float(code.float().mean()) * len(idx)
        ce += float(res['ce']) * len(idx)
        reward += float(res.get('reward', torch.tensor(0.0))) * len(idx)
        if model.shift_predictor is not None and tok_cfg is not None:
            loss, pred, target = shift_predictor_loss(model, tok_cfg, b, tc.context_frames)
            codes = b['dyn_ids'][..., -2:] - tok_cfg.dynamics_codebook
            given = quantize_shift(predicted_shift(pred, target, codes_to_px(codes, tok_cfg.shift_values),
                                                   model.cfg.shift_target), tok_cfg.shift_values)
            shift['val_shift'] += float(loss) * len(idx)
            shift['val_shift_err_px'] += float((pred - target).abs().mean()) * len(idx)
            shift['val_shift_code_acc'] += float((given == codes).float().mean()) * len(idx)
        count += len(idx)
    out = {'val_ce': ce / count, 'val_token_acc': acc / count}
    if model.cfg.code_tokens:
        out['val_code_acc'] = code_acc / count
    if model.reward is not None and 'rewards' in arrays:
        out['val_reward_mse'] = reward / count
    if model.shift_predictor is not None and tok_cfg is not None:
        out.update({k: v / count for k, v in shift.items()})
    if model.cfg.parallel_decoding:   # cross-entropy / accuracy at the masked query slots
        out['val_ce_parallel'], out['val_token_acc_parallel'] = par_ce / count, par_acc / count
    return out


def shift_predictor_loss(model: WorldTransformer, tok_cfg: TokenizerConfig, b: dict[str, torch.Tensor], t0: int
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The shift predictor's teacher-forced loss on a cache batch, its predicted and its target steps (B, K, 2) px."""
    codes = b['dyn_ids'][..., -2:] - tok_cfg.dynamics_codebook
    pred, target = training_predictions(
        model.shift_predictor, b['layers'], b['masks'], b['actions'], b['state0'],
        codes_to_px(codes, tok_cfg.shift_values), t0, tok_cfg.resolution, model.action_mean, model.action_std,
        model.shift_delta_std)
    return shift_loss(pred, target), pred, target


def delta_spread(arrays: dict[str, np.ndarray], action_dim: int, target: str, t0: int) -> list[float]:
    """The spread (std) over the cached transitions of the EE's step a_t - state_t ('step'), or of its displacement
    since the reference frame a_t - state_{T0-1} over the future frames ('total'): the shift predictor's unit of
    motion (the EE moves a few millimetres per frame, far under the spread of where it is)."""
    acts = torch.from_numpy(arrays['actions'][:4096]).float()
    states = transition_states(acts, torch.from_numpy(arrays['state0'][:4096]).float())
    if target == 'total':
        delta = acts[:, t0 - 1:] - states[:, t0 - 1:t0]
    else:
        delta = acts - states
    std = delta.flatten(0, 1).std(0)
    return [max(float(v), 1e-4) for v in std[:action_dim]]


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn train-ar', description=__doc__.split('\n')[0])
    p.add_argument('--config', help='YAML (model / train); default: config/world_model_cpu.yaml')
    p.add_argument('--data', required=True, help='clip store (.zarr), or several, comma-separated')
    p.add_argument('--tokenizer', help='tokenizer checkpoint prefix, or a world model\'s (its tokenizer half, e.g. '
                                        'models/default/world_model); overrides train.tokenizer')
    p.add_argument('--out', required=True, help='run folder; an existing run there is resumed')
    p.add_argument('--init', help='world-model checkpoint prefix to start a new run from (fine-tuning, e.g. '
                                  'with --set model.parallel_decoding=true); overrides train.init')
    p.add_argument('--steps', type=int)
    p.add_argument('--batch-size', type=int)
    p.add_argument('--device')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    code, summary = engine.run_command(args, ARRunConfig, 'world_model_cpu.yaml', train, {
        'train.steps': args.steps, 'train.batch_size': args.batch_size, 'train.device': args.device,
        'train.tokenizer': args.tokenizer, 'train.init': args.init})
    if summary:
        print('  ' + ', '.join(f'{k}={v:.4f}' for k, v in sorted(summary['results'].items())))
    return code
