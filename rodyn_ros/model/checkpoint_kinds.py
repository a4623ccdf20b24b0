"""The three checkpoint kinds and their save / load functions: `tokenizer`, `world_model` (tokenizer +
transformer, self-contained: what the node and `rodyn evaluate` load) and `mask_net`.

Each kind is a `checkpoint.save` file pair whose sidecar config says how to build the module before its
tensors are loaded strictly. Training writes them, everything else reads them; nothing here imports the
training code.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from ..config import to_dict
from . import checkpoint as ckpt
from .mask_net import MaskNet, MaskNetConfig
from .tokenizer import Tokenizer, TokenizerConfig
from .transformer import TransformerConfig, WorldTransformer
from .world_model import WorldModel

TOKENIZER, WORLD_MODEL, MASK_NET = 'tokenizer', 'world_model', 'mask_net'


def state_tensors(module: torch.nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    return {f'{prefix}{k}': v for k, v in module.state_dict().items()}


# -- tokenizer ----------------------------------------------------------------------------------------------
def save_tokenizer(prefix: str | Path, model: Tokenizer, run_config: dict[str, Any],
                   extra: dict[str, Any] | None = None) -> Path:
    """run_config: the whole training config (its `model` entry is the TokenizerConfig)."""
    return ckpt.save(prefix, TOKENIZER, run_config, state_tensors(model, 'model.'), extra)


def load_tokenizer(prefix: str | Path, device: torch.device | str = 'cpu') -> Tokenizer:
    """A trained tokenizer from `tokenizer` (or `last`) checkpoint files, in eval mode."""
    meta, tensors = ckpt.load(prefix, TOKENIZER)
    model = Tokenizer(ckpt.config_of(TokenizerConfig, meta, prefix, 'model'))
    ckpt.load_into(model, tensors, prefix='model.')
    return model.to(device).eval()


# -- world model --------------------------------------------------------------------------------------------
def world_model_config(run_config: dict[str, Any], model: TransformerConfig, tokenizer_meta: dict[str, Any],
                       data_info: dict[str, Any]) -> dict[str, Any]:
    """The sidecar config of a world model: how to rebuild both halves and what data it was trained on."""
    return {'run': run_config, 'model': to_dict(model), 'tokenizer': tokenizer_meta['config']['model'],
            'tokenizer_sha256': tokenizer_meta['sha256'], 'data': data_info}


def save_world_model(prefix: str | Path, tokenizer: Tokenizer, transformer: WorldTransformer,
                     config: dict[str, Any], extra: dict[str, Any] | None = None) -> Path:
    """config: from `world_model_config`."""
    tensors = {**state_tensors(transformer, 'transformer.'), **state_tensors(tokenizer, 'tokenizer.')}
    return ckpt.save(prefix, WORLD_MODEL, config, tensors, extra)


def load_world_model(prefix: str | Path, device: torch.device | str = 'cpu') -> WorldModel:
    """A self-contained world-model checkpoint (tokenizer + transformer), in eval mode."""
    meta, tensors = ckpt.load(prefix, WORLD_MODEL)
    tok = Tokenizer(ckpt.config_of(TokenizerConfig, meta, prefix, 'tokenizer'))
    tr = WorldTransformer(ckpt.config_of(TransformerConfig, meta, prefix, 'model'))
    ckpt.load_into(tok, tensors, 'tokenizer.')
    ckpt.load_into(tr, tensors, 'transformer.')
    try:
        wm = WorldModel(tok, tr)
    except ValueError as exc:
        raise ckpt.CheckpointError(f'{prefix}: {exc}') from exc
    wm = wm.to(device).eval()
    wm.data_info = dict(meta['config'].get('data', {}))   # rate_hz, resolution, action space of the training data
    return wm


# -- mask net -----------------------------------------------------------------------------------------------
def save_mask_net(prefix: str | Path, net: MaskNet, extra: dict[str, Any] | None = None) -> Path:
    return ckpt.save(prefix, MASK_NET, dataclasses.asdict(net.cfg), state_tensors(net, 'model.'), extra)


def load_mask_net(prefix: str | Path, device: torch.device | str = 'cpu') -> MaskNet:
    meta, tensors = ckpt.load(prefix, MASK_NET)
    net = MaskNet(ckpt.config_of(MaskNetConfig, meta, prefix))
    ckpt.load_into(net, tensors, 'model.')
    return net.to(device).eval()
