"""`rodyn train-tokenizer`: train the Robot-Dynamic tokenizer on a clip store.

Each sample is a window of T0 context + K future frames: the context pair reconstructs frames [:T0], the
dynamics pair frames [T0:] conditioned on the context. Writes to --out:
  last.{safetensors,json}       model + optimizer + step, for resuming (rewritten every ckpt_every steps)
  tokenizer.{safetensors,json}  the model alone, what eval-tokenizer / train-ar / the node load
  log.jsonl, val_<step>.png     training and validation records, real vs reconstructed grids
"""
from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch.nn.parallel import DistributedDataParallel as DDP

from ..config import ConfigError, from_dict, to_dict
from ..data.clip_dataset import ClipDataset
from ..eval.reconstruction import KEYS, evaluate, keys_for, save_grid
from ..model import checkpoint as ckpt
from ..model.checkpoint_kinds import TOKENIZER as KIND
from ..model.checkpoint_kinds import WORLD_MODEL, save_tokenizer, state_tensors
from ..model.losses import (
    LossConfig,
    PatchDiscriminator,
    PerceptualLoss,
    gate_target_loss,
    hinge_d_loss,
    hinge_g_loss,
    object_flow_loss,
    object_layer_loss,
    object_shift_loss,
    reconstruction_losses,
)
from ..model.tokenizer import OBJECT_MOTION_HEADS, Tokenizer, TokenizerConfig, count_parameters, reference_outputs
from ..runtime import autocast, collate, infinite, loader, setup_distributed, to_device
from . import engine


@dataclass
class TrainConfig:
    context_frames: int = 2
    future_frames: int = 2          # future frames per window (the dynamics pair's training frames)
    batch_size: int = 16
    lr: float = 4e-4
    weight_decay: float = 0.01
    warmup_steps: int = 100
    steps: int = 2000
    grad_clip: float = 1.0
    val_every: int = 250
    val_batches: int = 4
    ckpt_every: int = 250
    log_every: int = 10
    num_workers: int = 0
    seed: int = 0
    val_fraction: float = 0.1
    device: str = 'auto'
    disc_lr: float = 1e-4
    init: str = ''                  # tokenizer or world-model checkpoint a new run starts from (--init)
    freeze_context: bool = False    # train the dynamics pair only: context tokens stay those of the start
                                    #   checkpoint (and cost no backward pass)
    object_layer_warmup: int = 0    # with model.object_motion added by this fine-tune: steps that fit its object
                                    #   layer alone on single frames (batch 32, lr 3e-3) before step 1; the layer
                                    #   learns from loss.object_layer only, so it can be trained apart, on many
                                    #   more frames than the fine-tune's references
    object_motion_lr_scale: float = 1.0   # lr multiplier of model.object_motion's heads, which a fine-tune
                                    #   trains from scratch: at 2e-4, Adam moves the object layer's logit from
                                    #   its 'no object' start (-6) by ~0.02 per 100 steps

    def __post_init__(self) -> None:
        engine.check_train_section(self, ('context_frames', 'batch_size', 'steps', 'val_every', 'val_batches',
                                          'ckpt_every', 'log_every'), ('future_frames', 'warmup_steps', 'num_workers',
                                                                         'object_layer_warmup'),
                                   ('lr', 'grad_clip', 'disc_lr', 'object_motion_lr_scale'),
                                   ('val_fraction',))


@dataclass
class TokenizerRunConfig:
    model: TokenizerConfig = field(default_factory=TokenizerConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def _frames(x: dict[str, torch.Tensor], sl: slice) -> dict[str, torch.Tensor]:
    return {m: v[:, sl].flatten(0, 1) for m, v in x.items()}


def _present_mask(batch: dict[str, torch.Tensor], key: str) -> torch.Tensor:
    """(B, T, 1, H, W) float mask `key`, zero in frames whose `<key>_valid` flag is off."""
    return (batch[key].float() * batch[f'{key}_valid'].float()[:, :, None, None]).unsqueeze(2)


def compute_loss(model: Tokenizer, out: dict, inputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
                 cfg: TokenizerRunConfig, perceptual=None, disc=None, adversarial_on: bool = False
                 ) -> tuple[torch.Tensor, dict[str, float]]:
    t0 = cfg.train.context_frames
    lc = cfg.loss
    robot = _present_mask(batch, 'robot_mask')
    objects = _present_mask(batch, 'object_mask') if lc.object_weight and 'object_mask' in batch else None
    total = inputs['rgb'].new_zeros(())
    logs: dict[str, float] = {}
    for part, sl in (('context', slice(0, t0)), ('dynamics', slice(t0, None))):
        if part not in out:
            continue
        pred = {m: v.flatten(0, 1).float() for m, v in out[part].items()}
        target = _frames(inputs, sl)
        obj = None if objects is None else objects[:, sl].flatten(0, 1)
        terms = reconstruction_losses(pred, target, robot[:, sl].flatten(0, 1), lc, obj)
        if lc.content > 0 and f'{part}_content' in out:
            # The blend's new content must reconstruct the frame by itself as well: where the gate copies the
            # reference its gradient is small, and without this term the content path stops learning.
            content = {m: v.flatten(0, 1).float() for m, v in out[f'{part}_content'].items()}
            c_terms = reconstruction_losses(content, target, robot[:, sl].flatten(0, 1), lc, obj)
            terms['content'] = sum(getattr(lc, name) * value for name, value in c_terms.items())
        if lc.warp > 0 and f'{part}_warped' in out:
            warped = {m: v.flatten(0, 1).float() for m, v in out[f'{part}_warped'].items()}
            w_terms = reconstruction_losses(warped, target, robot[:, sl].flatten(0, 1), lc, obj)
            terms['warp'] = sum(getattr(lc, name) * value for name, value in w_terms.items())
        if lc.gate_target > 0 and f'{part}_moved_logit' in out:
            terms['gate_target'] = gate_target_loss(out[f'{part}_moved_logit'].flatten(0, 1).float(),
                                                    out[f'{part}_warped']['rgb'].flatten(0, 1).float(),
                                                    out[f'{part}_unmoved_rgb'].flatten(0, 1).float(),
                                                    target['rgb'], lc.gate_margin, lc.gate_keep_exact)
        if part == 'dynamics' and 'object_mask' in batch:   # the object's masks: each future frame, its reference
            every = _present_mask(batch, 'object_mask')
            fut_obj = every[:, sl].flatten(0, 1)
            ref_obj = every[:, t0 - 1:t0].expand(-1, every.shape[1] - t0, -1, -1, -1).flatten(0, 1)
            if lc.flow_object > 0 and f'{part}_flow' in out:
                terms['flow_object'] = object_flow_loss(out[f'{part}_flow'].flatten(0, 1).float(), fut_obj, ref_obj)
            if lc.object_layer > 0 and f'{part}_object_layer_logit' in out:
                present = batch['object_mask_valid'][:, t0 - 1][:, None].expand(-1, every.shape[1] - t0).flatten()
                terms['object_layer'] = object_layer_loss(
                    out[f'{part}_object_layer_logit'].flatten(0, 1).float(), ref_obj, present)
            if lc.object_shift > 0 and f'{part}_object_shift' in out:
                terms['object_shift'] = object_shift_loss(out[f'{part}_object_shift'].flatten(0, 1).float(),
                                                          fut_obj, ref_obj)
        enc = out[f'{part}_enc']
        terms['vq'] = enc.vq_loss
        if perceptual is not None:
            terms['perceptual'] = perceptual(pred['rgb'], target['rgb'])
        if adversarial_on and disc is not None:
            terms['adversarial'] = hinge_g_loss(disc(pred['rgb']))
        for name, value in terms.items():
            weight = getattr(lc, name)
            total = total + weight * value
            logs[f'{part}/{name}'] = float(value.detach())
        logs[f'{part}/perplexity'] = float(enc.perplexity)
    logs['loss'] = float(total.detach())
    return total, logs


def train(cfg: TokenizerRunConfig, data: str | Path, out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Train (or resume) into `out`; returns the final step, validation results, checkpoint path and model."""
    tc = cfg.train
    cadence = engine.Cadence(tc.steps, tc.log_every, tc.val_every, tc.ckpt_every, tc.lr, tc.warmup_steps)
    d = setup_distributed(tc.device)
    out = Path(out)
    torch.manual_seed(tc.seed + d.rank)
    # the object masks are read for training only when their loss weight needs them
    train_keys = keys_for(data) if (cfg.loss.object_weight or cfg.loss.flow_object or cfg.loss.object_layer
                                         or cfg.loss.object_shift) else KEYS
    train_ds = ClipDataset(data, tc.context_frames, tc.future_frames, 'train', tc.val_fraction, tc.seed,
                           keys=train_keys)
    val_ds = ClipDataset(data, tc.context_frames, tc.future_frames, 'val', tc.val_fraction, tc.seed,
                         keys=keys_for(data), stride=tc.context_frames + tc.future_frames)
    start_step, start_epoch = 0, 0
    last = out / 'last'
    resume = ckpt.paths(last)[1].is_file()
    lineage: dict[str, Any] | None = None   # the checkpoint a fine-tune started from (--init), kept in every save
    init_tensors = None
    if resume:
        meta, tensors = ckpt.load(last, KIND, device='cpu')
        saved = from_dict(TokenizerRunConfig, meta['config'], where=f'{last} config')
        mine = dataclasses.replace(cfg.model, depth_mean=saved.model.depth_mean, depth_std=saved.model.depth_std)
        if to_dict(mine) != to_dict(saved.model):
            diff = {k: (v, to_dict(saved.model)[k]) for k, v in to_dict(mine).items() if to_dict(saved.model)[k] != v}
            raise ckpt.CheckpointError(f'{out} holds a run with another model config (yours vs saved: {diff}); '
                                       'use a new --out or the same config')
        cfg = dataclasses.replace(cfg, model=saved.model)
        start_step, start_epoch = int(meta['extra']['step']), int(meta['extra'].get('epoch', 0))
        lineage = meta['extra'].get('init')
    elif tc.init:
        model_cfg, init_tensors, lineage = init_from(tc.init)
        if cfg.model.motion and not model_cfg.motion:   # what a fine-tune may add: the motion path (zero at start)
            model_cfg = dataclasses.replace(model_cfg, motion=True, max_flow=cfg.model.max_flow)
        if cfg.model.motion_gate and model_cfg.motion and not model_cfg.motion_gate:   # and its stay/move gate
            model_cfg = dataclasses.replace(model_cfg, motion_gate=True)
        if cfg.model.object_motion and model_cfg.motion and not model_cfg.object_motion:   # and its object layer
            model_cfg = dataclasses.replace(model_cfg, object_motion=True)
        if cfg.model.object_code and model_cfg.object_motion and not model_cfg.object_code:   # and its coded shift
            model_cfg = dataclasses.replace(model_cfg, object_code=True, object_code_bins=cfg.model.object_code_bins,
                                            object_code_margin=cfg.model.object_code_margin)
        cfg = dataclasses.replace(cfg, model=model_cfg)
    else:
        stats = train_ds.stats.get('depth')
        if stats and 'depth' in cfg.model.modalities:
            cfg = dataclasses.replace(cfg, model=dataclasses.replace(
                cfg.model, depth_mean=float(stats['mean'][0]), depth_std=max(float(stats['std'][0]), 1e-3)))
    w, h = train_ds.store.resolution
    if (w, h) != (cfg.model.resolution, cfg.model.resolution):   # before any output, not at the first batch
        raise ConfigError(f'model.resolution {cfg.model.resolution} does not match the data\'s {w}x{h} frames '
                          '(the tokenizer takes square frames of its resolution: convert or simulate at it)')
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
    model = Tokenizer(cfg.model).to(d.device)
    opt = torch.optim.AdamW(param_groups(model, tc), lr=tc.lr, weight_decay=tc.weight_decay, betas=(0.9, 0.95))
    perceptual = PerceptualLoss(cfg.loss.perceptual_weights).to(d.device) if cfg.loss.perceptual > 0 else None
    disc = PatchDiscriminator().to(d.device) if cfg.loss.adversarial > 0 else None
    disc_opt = torch.optim.AdamW(disc.parameters(), lr=tc.disc_lr, betas=(0.5, 0.9)) if disc is not None else None
    if init_tensors is not None:
        load_init(model, init_tensors)
    if resume:
        ckpt.load_into(model, tensors, 'model.')
        ckpt.load_optimizer(opt, tensors, meta['extra']['optim'], 'optim.')
        if disc is not None and 'disc_optim' in meta['extra']:
            ckpt.load_into(disc, tensors, 'disc.')
            ckpt.load_optimizer(disc_opt, tensors, meta['extra']['disc_optim'], 'disc_optim.')
    if not resume and tc.object_layer_warmup and model.dynamics_decoder.object_motion and 'object_mask' in train_keys:
        fit_object_layer(model, data, tc, d.device, progress and d.main)
    context_modules = (model.context_encoder, model.context_decoder, model.context_vq)
    if tc.freeze_context:
        for p in (p for mod in context_modules for p in mod.parameters()):
            p.requires_grad_(False)
    ddp = DDP(model) if d.enabled else model     # under torchrun, even with one process
    ddp_disc = DDP(disc) if disc is not None and d.enabled else disc
    train_dl = loader(train_ds, tc.batch_size, d, tc.seed, tc.num_workers)
    val_dl = loader(val_ds, tc.batch_size, d, tc.seed, 0, shuffle=False, drop_last=False) if len(val_ds) else None
    log = engine.JsonlLog(out / 'log.jsonl', d.main)
    if d.main and not resume:
        log.write(event='start', params=count_parameters(model), config=to_dict(cfg), train_windows=len(train_ds),
                  val_windows=len(val_ds), world=d.world, init=lineage)
    frames_per_step = train_dl.batch_size * (tc.context_frames + tc.future_frames)
    batches = infinite(train_dl, start_epoch)
    epoch = start_epoch

    def step_fn(step: int, lr: float) -> tuple[dict[str, float], int]:
        nonlocal epoch
        epoch, batch = next(batches)
        batch = to_device(batch, d.device)
        model.train()
        if tc.freeze_context:     # eval mode: the frozen quantizer neither counts usage nor restarts codes
            for mod in context_modules:
                mod.eval()
        adversarial_on = disc is not None and step >= cfg.loss.adversarial_start
        with autocast(d.device):
            inputs = model.prepare(batch)
            out_m = ddp(inputs, tc.context_frames, train_context=not tc.freeze_context)
            loss, logs = compute_loss(model, out_m, inputs, batch, cfg, perceptual, ddp_disc, adversarial_on)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        logs['grad_norm'] = float(torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip))
        opt.step()
        if adversarial_on:
            with autocast(d.device):
                real = inputs['rgb'].flatten(0, 1)
                fake = torch.cat([out_m[p]['rgb'].flatten(0, 1) for p in ('context', 'dynamics') if p in out_m])
                d_loss = hinge_d_loss(ddp_disc(real), ddp_disc(fake.detach().float()))
            disc_opt.zero_grad(set_to_none=True)
            d_loss.backward()
            disc_opt.step()
            logs['disc'] = float(d_loss.detach())
        logs['code_usage/context'] = model.context_vq.active_fraction()
        logs['code_usage/dynamics'] = model.dynamics_vq.active_fraction()
        return logs, frames_per_step

    def validate(step: int) -> dict[str, Any]:
        results = evaluate(model, val_dl, tc.context_frames, d.device, tc.val_batches)
        if d.main:
            save_grid(model, next(iter(val_dl)), tc.context_frames, out / f'val_{step:06d}.png')
        return results

    def save(step: int, results: dict[str, Any]) -> None:
        if not d.main:
            return
        opt_t, opt_meta = ckpt.optimizer_tensors(opt, 'optim.')
        extra: dict[str, Any] = {'step': step, 'epoch': epoch, 'optim': opt_meta, 'data': str(data)}
        if lineage is not None:
            extra['init'] = lineage
        tensors = {**state_tensors(model, 'model.'), **opt_t}
        if disc is not None:
            dt, dmeta = ckpt.optimizer_tensors(disc_opt, 'disc_optim.')
            tensors.update({**state_tensors(disc, 'disc.'), **dt})
            extra['disc_optim'] = dmeta
        ckpt.save(last, KIND, to_dict(cfg), tensors, extra)
        save_tokenizer(out / 'tokenizer', model, to_dict(cfg), {'step': step, 'data': str(data), 'results': results,
                                                                **({'init': lineage} if lineage else {})})

    step, results = engine.run_loop(
        'tokenizer', cadence, start_step, step_fn, d=d, log=log, optimizers=[opt], save=save,
        validate=validate if val_dl is not None else None, progress=progress,
        postfix=lambda logs, rate: {'loss': f'{logs["loss"]:.4f}', 'img_s': f'{rate:.0f}',
                                    'codes': f'{logs["code_usage/context"]:.2f}'})
    return {'step': step, 'results': results, 'checkpoint': str(out / 'tokenizer'), 'model': model}


def init_from(init: str) -> tuple[TokenizerConfig, dict[str, torch.Tensor], dict[str, Any]]:
    """A fine-tune's start: the tokenizer of checkpoint `init` (a tokenizer, or a world model such as
    models/default/world_model, whose tokenizer half is used): its model config (the architecture and depth
    normalization its weights were trained with replace the config's), float32 weights, and the lineage
    recorded in the new run's checkpoints ({'from', 'kind', 'tokenizer_sha256', 'ancestors'}: the tokenizers
    before that one, newest first). The lineage lets `rodyn train-ar --init` start from a world model of any
    tokenizer this one descends from by fine-tunes."""
    kind = ckpt.read_meta(init).get('kind')
    if kind not in (KIND, WORLD_MODEL):
        raise ConfigError(f'--init {init}: a {kind!r} checkpoint; expected a tokenizer or a world model')
    meta, tensors = ckpt.load(init, kind)
    if kind == KIND:
        model_cfg, prefix, sha = ckpt.config_of(TokenizerConfig, meta, init, 'model'), 'model.', meta['sha256']
    else:
        model_cfg = ckpt.config_of(TokenizerConfig, meta, init, 'tokenizer')
        prefix, sha = 'tokenizer.', meta['config'].get('tokenizer_sha256')
    weights = {'model.' + k[len(prefix):]: v.float() for k, v in tensors.items() if k.startswith(prefix)}
    if not weights:
        raise ckpt.CheckpointError(f'--init {init}: no tokenizer weights ({prefix}*) in it')
    parent = (meta.get('extra') or {}).get('init') if kind == KIND else None
    ancestors = []
    if isinstance(parent, dict) and isinstance(parent.get('tokenizer_sha256'), str):
        ancestors = [parent['tokenizer_sha256'], *[a for a in parent.get('ancestors') or [] if isinstance(a, str)]]
    return model_cfg, weights, {'from': str(init), 'kind': kind, 'tokenizer_sha256': sha, 'ancestors': ancestors}


def fit_object_layer(model: Tokenizer, data: str | Path, tc: TrainConfig, device, progress: bool) -> dict[str, float]:
    """model.object_motion's object layer fitted alone, `tc.object_layer_warmup` steps of 32 single training
    frames (every frame of the train split, shuffled), AdamW at 3e-3 on `loss.object_layer`'s objective. The layer
    sees only the reference frame and learns from that target alone (the tokenizer detaches it where it
    composes a frame), so this is the same training on ~30x the frames. Returns the first and last losses."""
    from tqdm import tqdm

    dec = model.dynamics_decoder
    frames = ClipDataset(data, 1, 0, 'train', tc.val_fraction, tc.seed, keys=keys_for(data))
    dl = torch.utils.data.DataLoader(frames, batch_size=32, shuffle=True, drop_last=True, collate_fn=collate,
                                     generator=torch.Generator().manual_seed(tc.seed))
    opt = torch.optim.AdamW(dec.flow_object_layer.parameters(), lr=3e-3, weight_decay=0.0)
    it, losses = infinite(dl, 0), []
    for _ in tqdm(range(tc.object_layer_warmup), desc='object layer', unit='step', disable=not progress):
        _, batch = next(it)
        batch = to_device(batch, device)
        logit = dec.object_layer_logit(reference_outputs({m: v[:, 0] for m, v in model.prepare(batch).items()}))
        loss = object_layer_loss(logit, batch['object_mask'][:, 0, None].float(), batch['object_mask_valid'][:, 0])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return {'first': losses[0], 'last': losses[-1]} if losses else {}


def param_groups(model: Tokenizer, tc: TrainConfig) -> list[dict[str, Any]]:
    """The optimizer's groups: everything at the schedule's lr, and model.object_motion's heads (when the model
    has them) at `object_motion_lr_scale` times it (engine.run_loop applies 'lr_scale'). The same split on a
    resume, so the saved optimizer state matches."""
    scratch, rest = [], []
    for name, p in model.named_parameters():
        (scratch if any(f'.{h}.' in f'.{name}' for h in OBJECT_MOTION_HEADS) else rest).append(p)
    groups = [{'params': rest}]
    if scratch:
        groups.append({'params': scratch, 'lr_scale': tc.object_motion_lr_scale})
    return groups


def load_init(model: Tokenizer, tensors: dict[str, torch.Tensor]) -> None:
    """Load `init_from`'s weights; only the motion path's heads (which a fine-tune may add) may be missing, and
    they keep their initialization (zero flow, so the moved reference is the unmoved one; motion_gate at
    'unmoved'), and the first step starts from the checkpoint's exact outputs."""
    own = {'model.' + k: v for k, v in model.state_dict().items()}
    added = {k: v for k, v in own.items() if k not in tensors and '.flow_' in k}
    ckpt.load_into(model, {**tensors, **added}, 'model.')


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn train-tokenizer', description=__doc__.split('\n')[0])
    p.add_argument('--config', help='YAML (model / loss / train); default: config/tokenizer_cpu.yaml')
    p.add_argument('--data', required=True, help='clip store (.zarr)')
    p.add_argument('--out', required=True, help='run folder; an existing run there is resumed')
    p.add_argument('--steps', type=int, help='override train.steps')
    p.add_argument('--batch-size', type=int, help='override train.batch_size (per process)')
    p.add_argument('--device', help='auto | cpu | cuda (override train.device)')
    p.add_argument('--init', help='tokenizer or world-model checkpoint prefix a new run starts from (fine-tuning, '
                                  'e.g. models/default/world_model on new data); overrides train.init')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override any config key, e.g. --set model.width=256 --set loss.robot_weight=2')
    p.add_argument('--no-progress', action='store_true')
    return p


def run(args: argparse.Namespace) -> int:
    code, summary = engine.run_command(args, TokenizerRunConfig, 'tokenizer_cpu.yaml', train, {
        'train.steps': args.steps, 'train.batch_size': args.batch_size, 'train.device': args.device,
        'train.init': args.init})
    for part, r in (summary or {}).get('results', {}).items():
        print(f'  val {part}: ' + ', '.join(f'{k}={v:.4f}' for k, v in sorted(r.items())))
    return code
