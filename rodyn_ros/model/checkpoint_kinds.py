"""The three checkpoint kinds and their save / load functions: `tokenizer`, `world_model` (tokenizer +
transformer, self-contained: what the node and `rodyn evaluate` load) and `mask_net`.

Each kind is a `checkpoint.save` file pair whose sidecar config says how to build the module before its
tensors are loaded strictly. Training writes them, everything else reads them; nothing here imports the
training code.

Loading order (so a tampered sidecar is a CheckpointError, never a traceback or a huge allocation): the
sidecar is read and its configs validated (`ckpt.config_of`), the modules they describe are built under an
element budget and compared with the tensor file's header (`ckpt.check_header`), and only then are the
checksum verified, the tensors read, and the modules built and loaded.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from ..config import to_dict
from . import checkpoint as ckpt
from .limits import check_data_info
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
    cfg = ckpt.config_of(TokenizerConfig, ckpt.read_meta(prefix, TOKENIZER), prefix, 'model')
    ckpt.check_header(prefix, {'model.': lambda: Tokenizer(cfg)})
    _, tensors = ckpt.load(prefix, TOKENIZER)
    model = Tokenizer(cfg)
    ckpt.load_into(model, tensors, prefix='model.')
    return model.to(_device(device)).eval()


def load_tokenizer_with_meta(prefix: str | Path, device: torch.device | str = 'cpu'
                             ) -> tuple[Tokenizer, dict[str, Any]]:
    """A tokenizer and the facts that training a world model on its codes records (`sha256`, `config.model`,
    `extra`): from a tokenizer checkpoint, or from the tokenizer half of a world-model one, so a shipped model
    can be fine-tuned on new data (or its reconstruction ceiling measured) without its separate tokenizer
    file. A world model's half answers to the sha256 of the tokenizer it was trained on; its tensors are the
    exported ones (float16-rounded after `export --half`), which is what serving it encodes with."""
    meta = ckpt.read_meta(prefix)
    if meta.get('kind') != WORLD_MODEL:
        tok = load_tokenizer(prefix, device)
        return tok, ckpt.read_meta(prefix, TOKENIZER)
    wm = load_world_model(prefix, device)
    sha = meta['config'].get('tokenizer_sha256')
    if not isinstance(sha, str) or not sha:
        raise ckpt.CheckpointError(f'{prefix}: a world model without the tokenizer_sha256 of its tokenizer')
    return wm.tokenizer, {'sha256': sha, 'config': {'model': meta['config']['tokenizer']}, 'extra': {}}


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
    meta = ckpt.read_meta(prefix, WORLD_MODEL)
    tok_cfg = ckpt.config_of(TokenizerConfig, meta, prefix, 'tokenizer')
    tr_cfg = ckpt.config_of(TransformerConfig, meta, prefix, 'model')
    try:   # every number the serving / evaluation code derives a rate or a size from, checked here once
        data_info = check_data_info(meta['config'].get('data', {}))
    except ValueError as exc:
        raise ckpt.CheckpointError(f'{prefix}: {exc}') from exc
    ckpt.check_header(prefix, {'tokenizer.': lambda: Tokenizer(tok_cfg),
                               'transformer.': lambda: WorldTransformer(tr_cfg)})
    meta, tensors = ckpt.load(prefix, WORLD_MODEL)
    tok, tr = Tokenizer(tok_cfg), WorldTransformer(tr_cfg)
    ckpt.load_into(tok, tensors, 'tokenizer.')
    ckpt.load_into(tr, tensors, 'transformer.')
    try:
        wm = WorldModel(tok, tr)
    except ValueError as exc:
        raise ckpt.CheckpointError(f'{prefix}: {exc}') from exc
    wm = wm.to(_device(device)).eval()
    wm.data_info = dict(data_info)   # rate_hz, resolution, action space of the training data
    wm.tokenizer_sha256 = meta['config'].get('tokenizer_sha256')   # which tokenizer its tokens are of
    return wm


def _device(device: torch.device | str) -> torch.device:
    from ..runtime import check_device  # a bad --device is a ConfigError, not torch's RuntimeError
    return check_device(device)


# -- mask net -----------------------------------------------------------------------------------------------
def save_mask_net(prefix: str | Path, net: MaskNet, extra: dict[str, Any] | None = None) -> Path:
    return ckpt.save(prefix, MASK_NET, dataclasses.asdict(net.cfg), state_tensors(net, 'model.'), extra)


def load_mask_net(prefix: str | Path, device: torch.device | str = 'cpu') -> MaskNet:
    cfg = ckpt.config_of(MaskNetConfig, ckpt.read_meta(prefix, MASK_NET), prefix)
    ckpt.check_header(prefix, {'model.': lambda: MaskNet(cfg)})
    _, tensors = ckpt.load(prefix, MASK_NET)
    net = MaskNet(cfg)
    ckpt.load_into(net, tensors, 'model.')
    return net.to(_device(device)).eval()
