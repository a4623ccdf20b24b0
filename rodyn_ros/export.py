"""`rodyn export`: copy a checkpoint for shipping, optionally with float16 tensors (half the size).

The exported files are ordinary checkpoints (same kind, config and format); loading casts the tensors back
to the model's float32 parameters. Optimizer state is never exported.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .model import checkpoint as ckpt


def export(src: str | Path, dst: str | Path, half: bool = False, force: bool = False,
           object_min_shift: float | None = None, code_temperature: float | None = None,
           shift_predictor: str | Path | None = None, scene_plate: bool | None = None) -> Path:
    """Copy checkpoint `src` to `dst` (prefixes). An existing `dst` is replaced only with `force`, never by
    its own source. object_min_shift: set the tokenizer's `model.object_min_shift` (a decode-time threshold of
    model.object_motion, no weight changes) in the copy. code_temperature: set a world model's
    `code_temperature` (the sampling temperature of its object_code slots) in the copy. shift_predictor: a world
    model whose trained shift predictor the copy takes (`with_shift_predictor`). scene_plate: turn the tokenizer's
    `model.scene_plate` (a decode-time swap of the arm out of the blend's reference, no weight changes) on or
    off in the copy."""
    src_files, dst_files = ckpt.paths(src), ckpt.paths(dst)
    if any(Path(a).resolve() == Path(b).resolve() for a, b in zip(src_files, dst_files)):
        raise ckpt.CheckpointError(f'{dst} is the checkpoint being exported: choose another destination')
    existing = [str(f) for f in dst_files if f.exists()]
    if existing and not force:
        raise ckpt.CheckpointError(f'{", ".join(existing)} already exist(s): pass --force to replace')
    meta, tensors = ckpt.load(src)
    config = meta['config']
    if object_min_shift is not None:
        config = set_object_min_shift(meta['kind'], config, object_min_shift, src)
    if shift_predictor is not None:
        config, tensors = with_shift_predictor(meta['kind'], config, tensors, shift_predictor, src)
    if code_temperature is not None:
        config = set_code_temperature(meta['kind'], config, code_temperature, src)
    if scene_plate is not None:
        config = set_scene_plate(meta['kind'], config, scene_plate)
    keep = {k: v for k, v in tensors.items() if not k.startswith(('optim.', 'disc_optim.', 'disc.'))}
    if half:
        keep = {k: v.half() if v.is_floating_point() else v for k, v in keep.items()}
    extra = {k: v for k, v in meta['extra'].items() if k not in ('optim', 'disc_optim')}
    extra['exported_from'] = str(src)
    extra['dtype'] = 'float16' if half else 'as trained'
    return ckpt.save(dst, meta['kind'], config, keep, extra)


def checked_section(cls: type, section: dict, changes: dict, flag: str) -> dict:
    """`section` (a config dict of dataclass `cls`) with `changes`, built and validated by `cls`: an invalid
    result is a CheckpointError naming the command-line `flag` that asked for it."""
    from dataclasses import asdict

    try:
        return asdict(cls(**{**section, **changes}))
    except (TypeError, ValueError) as exc:
        raise ckpt.CheckpointError(f'{flag}: {exc}') from exc


def set_object_min_shift(kind: str, config: dict, px: float, src: str | Path) -> dict:
    """A copy of a tokenizer's or world model's config with model.object_min_shift = px, checked."""
    from .model.tokenizer import TokenizerConfig

    key = {'tokenizer': 'model', 'world_model': 'tokenizer'}.get(kind)
    if key is None or not config.get(key, {}).get('object_motion'):
        raise ckpt.CheckpointError(f'--object-min-shift: {src} has no tokenizer with model.object_motion')
    return {**config, key: checked_section(TokenizerConfig, config[key], {'object_min_shift': px},
                                           '--object-min-shift')}


def set_scene_plate(kind: str, config: dict, on: bool) -> dict:
    """A copy of a tokenizer's or world model's config with model.scene_plate = on, checked (it needs a blending
    tokenizer with the mask modality)."""
    from .model.tokenizer import TokenizerConfig

    key = {'tokenizer': 'model', 'world_model': 'tokenizer'}.get(kind)
    if key is None:
        raise ckpt.CheckpointError(f'--scene-plate: a {kind} checkpoint has no tokenizer')
    return {**config, key: checked_section(TokenizerConfig, config[key], {'scene_plate': on}, '--scene-plate')}


def set_code_temperature(kind: str, config: dict, t: float, src: str | Path) -> dict:
    """A copy of a world model's config with its transformer's code_temperature = t, checked."""
    from .model.transformer import TransformerConfig

    if kind != 'world_model' or not config.get('model', {}).get('code_tokens'):
        raise ckpt.CheckpointError(f'--code-temperature: {src} is no world model with object_code tokens')
    if config['model'].get('shift_predictor'):
        raise ckpt.CheckpointError(f'--code-temperature: {src} takes its object_code tokens from its shift predictor, '
                                   'not from the logits a temperature would apply to')
    return {**config, 'model': checked_section(TransformerConfig, config['model'], {'code_temperature': t},
                                               '--code-temperature')}


# What the shift predictor reads besides the tokenizer's object layer: the two world models must agree on them.
PREDICTOR_INPUTS = ('action_dim', 'action_mean', 'action_std', 'mask_size', 'context_frames', 'code_tokens',
                    'code_vocab')


def with_shift_predictor(kind: str, config: dict, tensors: dict, donor: str | Path, src: str | Path
                         ) -> tuple[dict, dict]:
    """A world model's config and tensors with the shift predictor of world model `donor` in place of its own.

    The predictor reads the tokenizer's object layer, the robot mask and the actions, never the transformer
    (model/shift_predictor.py), so one trained on a tokenizer's token cache serves every transformer of that
    tokenizer with the same action statistics: `train.shift_only` from either one gives the same weights."""
    from .model.transformer import TransformerConfig

    if kind != 'world_model':
        raise ckpt.CheckpointError(f'--shift-predictor: {src} is no world model')
    dmeta, dtensors = ckpt.load(donor)
    dmodel = dmeta['config'].get('model', {}) if dmeta['kind'] == 'world_model' else {}
    if not dmodel.get('shift_predictor'):
        raise ckpt.CheckpointError(f'--shift-predictor: {donor} is no world model with a shift predictor')
    if dmeta['config'].get('tokenizer_sha256') != config.get('tokenizer_sha256'):
        raise ckpt.CheckpointError(f'--shift-predictor: {donor} was trained on another tokenizer than {src}: its '
                                   'predictor reads that tokenizer\'s object layer and codes')
    model = config['model']
    differ = [k for k in PREDICTOR_INPUTS if dmodel.get(k) != model.get(k)]
    if differ:
        raise ckpt.CheckpointError(f'--shift-predictor: {donor} and {src} differ in {", ".join(differ)}')
    keys = ('shift_predictor', 'shift_width', 'shift_target', 'shift_delta_std')
    checked = checked_section(TransformerConfig, model, {k: dmodel[k] for k in keys if k in dmodel},
                              '--shift-predictor')
    own = ('transformer.shift_predictor.', 'transformer.shift_delta_std')
    out = {k: v for k, v in tensors.items() if not k.startswith(own)}
    out.update({k: v for k, v in dtensors.items() if k.startswith(own)})
    return {**config, 'model': checked}, out


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog='rodyn export', description=__doc__.split('\n')[0])
    p.add_argument('checkpoint', help='checkpoint prefix to export')
    p.add_argument('out', help='destination prefix (e.g. models/default/world_model)')
    p.add_argument('--half', action='store_true', help='store float tensors as float16')
    p.add_argument('--force', action='store_true', help='replace an existing checkpoint at OUT')
    p.add_argument('--object-min-shift', type=float, metavar='PX',
                   help="set model.object_min_shift in the copy (model.object_motion: shifts under PX pixels count "
                        "as none)")
    p.add_argument('--code-temperature', type=float, metavar='T',
                   help='set code_temperature in the copy (a world model with object_code tokens: the sampling '
                        'temperature of the shift tokens, never above the rollout\'s; 0 draws the most likely)')
    p.add_argument('--shift-predictor', metavar='WORLD_MODEL',
                   help='take the trained shift predictor of this world model (same tokenizer and action '
                        'statistics: the predictor never reads the transformer)')
    p.add_argument('--scene-plate', choices=('on', 'off'),
                   help="set model.scene_plate in the copy: 'on' blends the scene behind the arm, not the arm, "
                        "where the arm has moved away from its place in the newest context frame")
    return p


def run(args: argparse.Namespace) -> int:
    path = export(args.checkpoint, args.out, args.half, args.force, args.object_min_shift, args.code_temperature,
                  args.shift_predictor, None if args.scene_plate is None else args.scene_plate == 'on')
    print(f'{path}: {path.stat().st_size / 1e6:.1f} MB')
    return 0


if __name__ == '__main__':
    sys.exit(run(build_parser().parse_args()))

