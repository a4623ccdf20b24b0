"""Tiny, untrained-but-real checkpoints for node tests: a world model and a mask net, written like the real
commands write them (safetensors + JSON sidecar, kind, config, data info)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from rodyn_ros.config import to_dict
from rodyn_ros.data.actions import ACTION_DEFINITION, ACTION_NAMES
from rodyn_ros.model import checkpoint as ckpt
from rodyn_ros.model.mask_net import MaskNet, MaskNetConfig
from rodyn_ros.model.tokenizer import Tokenizer, TokenizerConfig
from rodyn_ros.model.transformer import TransformerConfig, WorldTransformer
from rodyn_ros.train.ar import ARRunConfig

TINY_TOK = dict(width=32, heads=2, stem_depth=1, encoder_depth=1, decoder_depth=1, code_dim=8,
                context_codebook=32, dynamics_codebook=32, refine_channels=0, restart_every=0)


def write_tiny_checkpoints(root: Path, rate_hz: float = 20.0, resolution: int = 64, max_future: int = 8,
                           parallel_decoding: bool = False) -> tuple[Path, Path]:
    torch.manual_seed(0)
    tc = TokenizerConfig(**{**TINY_TOK, 'resolution': resolution}, depth_mean=1.2, depth_std=0.3)
    wc = TransformerConfig(width=32, depth=2, heads=2, context_frames=2, context_tokens=tc.context_tokens,
                           dynamics_tokens=tc.dynamics_tokens, context_vocab=32, dynamics_vocab=32,
                           max_future_frames=max_future, parallel_decoding=parallel_decoding)
    tok, tr = Tokenizer(tc), WorldTransformer(wc)
    run = ARRunConfig(model=wc)
    config = {'run': to_dict(run), 'model': to_dict(wc), 'tokenizer': to_dict(tc), 'tokenizer_sha256': 'tiny',
              'data': {'rate_hz': rate_hz, 'resolution': [resolution, resolution], 'action_names': list(ACTION_NAMES),
                       'action_definition': ACTION_DEFINITION}}
    tensors = {**{f'tokenizer.{k}': v for k, v in tok.state_dict().items()},
               **{f'transformer.{k}': v for k, v in tr.state_dict().items()}}
    wm = root / 'world_model'
    ckpt.save(wm, 'world_model', config, tensors, {'step': 0})
    mcfg = MaskNetConfig(resolution=resolution, channels=8)
    net = MaskNet(mcfg)
    mask = root / 'mask_net'
    ckpt.save(mask, 'mask_net', dataclasses.asdict(mcfg), {f'model.{k}': v for k, v in net.state_dict().items()})
    return wm, mask
