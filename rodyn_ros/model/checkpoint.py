"""Checkpoints: tensors in safetensors + a JSON sidecar (kind, model config, format version, checksum).

Loading never unpickles. Every problem — a missing or truncated file, a checksum mismatch, another format
version or checkpoint kind, parameters that differ in name or shape from the model — raises
`CheckpointError` naming what differs. Files are written to a temporary name and renamed, so an interrupted
save never replaces a good checkpoint with a broken one.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..config import ConfigError, from_dict

FORMAT = 'rodyn_checkpoint'
FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    pass


def paths(prefix: str | Path) -> tuple[Path, Path]:
    """`out/tokenizer` (or `out/tokenizer.safetensors` / `.json`) -> (tensors path, sidecar path)."""
    p = Path(prefix)
    if p.suffix in ('.safetensors', '.json'):
        p = p.with_suffix('')
    return p.with_name(p.name + '.safetensors'), p.with_name(p.name + '.json')


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open('rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            h.update(block)
    return h.hexdigest()


def save(prefix: str | Path, kind: str, config: dict[str, Any], tensors: dict[str, torch.Tensor],
         extra: dict[str, Any] | None = None) -> Path:
    tpath, jpath = paths(prefix)
    tpath.parent.mkdir(parents=True, exist_ok=True)
    tmp_t, tmp_j = tpath.with_name(tpath.name + '.tmp'), jpath.with_name(jpath.name + '.tmp')
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp_t))
    meta = {'format': FORMAT, 'format_version': FORMAT_VERSION, 'kind': kind, 'config': config,
            'sha256': _sha256(tmp_t), 'extra': extra or {}}
    tmp_j.write_text(json.dumps(meta, indent=2, sort_keys=True))
    os.replace(tmp_t, tpath)
    os.replace(tmp_j, jpath)
    return tpath


def read_meta(prefix: str | Path, kind: str | None = None) -> dict[str, Any]:
    tpath, jpath = paths(prefix)
    if not jpath.is_file() or not tpath.is_file():
        raise CheckpointError(f'checkpoint {Path(prefix)}: expected {tpath.name} and {jpath.name} in {tpath.parent}')
    try:
        meta = json.loads(jpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f'{jpath}: not valid JSON ({exc})') from exc
    if meta.get('format') != FORMAT:
        raise CheckpointError(f'{jpath}: format {meta.get("format")!r}, expected {FORMAT!r}')
    if meta.get('format_version') != FORMAT_VERSION:
        raise CheckpointError(f'{jpath}: format_version {meta.get("format_version")}, this code reads '
                              f'{FORMAT_VERSION}')
    if kind is not None and meta.get('kind') != kind:
        raise CheckpointError(f'{jpath}: a {meta.get("kind")!r} checkpoint, expected {kind!r}')
    return meta


def load(prefix: str | Path, kind: str | None = None, device: str = 'cpu'
         ) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """(sidecar metadata, tensors), after checking format, kind and checksum."""
    meta = read_meta(prefix, kind)
    tpath, _ = paths(prefix)
    digest = _sha256(tpath)
    if digest != meta.get('sha256'):
        raise CheckpointError(f'{tpath}: checksum {digest[:12]}... does not match the sidecar '
                              f'({str(meta.get("sha256"))[:12]}...): the file is corrupt or from another save')
    try:
        tensors = load_file(str(tpath), device=device)
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f'{tpath}: unreadable safetensors file ({exc})') from exc
    return meta, tensors


def config_of(cls: type, meta: dict[str, Any], prefix: str | Path, key: str | None = None) -> Any:
    """The dataclass config `cls` stored in a checkpoint's sidecar (under `key`), or CheckpointError."""
    try:
        data = meta['config'] if key is None else meta['config'][key]
        return from_dict(cls, data, where=f'{prefix} {key or ""} config'.replace('  ', ' '))
    except (ConfigError, KeyError, TypeError) as exc:
        raise CheckpointError(f'{prefix}: the stored config does not fit this code: {exc!r}') from exc


def load_into(module: torch.nn.Module, tensors: dict[str, torch.Tensor], prefix: str = '') -> None:
    """Strict load of `prefix`-ed tensors into `module`, naming missing, unexpected and reshaped entries."""
    own = module.state_dict()
    got = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    missing = sorted(set(own) - set(got))
    unexpected = sorted(set(got) - set(own))
    reshaped = [f'{k}: checkpoint {tuple(got[k].shape)} vs model {tuple(own[k].shape)}'
                for k in sorted(set(own) & set(got)) if got[k].shape != own[k].shape]
    if missing or unexpected or reshaped:
        parts = []
        if missing:
            parts.append(f'missing {missing[:5]}{" ..." if len(missing) > 5 else ""}')
        if unexpected:
            parts.append(f'unexpected {unexpected[:5]}{" ..." if len(unexpected) > 5 else ""}')
        if reshaped:
            parts.append('shape differs: ' + '; '.join(reshaped[:5]))
        raise CheckpointError('checkpoint does not fit the model: ' + ', '.join(parts))
    module.load_state_dict(got, strict=True)


def optimizer_tensors(opt: torch.optim.Optimizer, prefix: str = 'optim.') -> tuple[dict[str, torch.Tensor], dict]:
    """An optimizer's state as flat tensors plus a JSON-able description of its param groups."""
    sd = opt.state_dict()
    tensors = {}
    for idx, state in sd['state'].items():
        for name, value in state.items():
            t = value if torch.is_tensor(value) else torch.tensor(value)
            tensors[f'{prefix}{idx}.{name}'] = t
    return tensors, {'param_groups': sd['param_groups']}


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], groups: dict,
                   prefix: str = 'optim.') -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith(prefix):
            idx, name = key[len(prefix):].split('.', 1)
            state.setdefault(int(idx), {})[name] = value
    try:
        opt.load_state_dict({'state': state, 'param_groups': groups['param_groups']})
    except (ValueError, KeyError) as exc:
        raise CheckpointError(f'optimizer state does not fit: {exc}') from exc
