"""Checkpoints: tensors in safetensors + a JSON sidecar (kind, model config, format version, checksum).

Loading never unpickles. Every problem — a missing or truncated file, a checksum mismatch, another format
version or checkpoint kind, parameters that differ in name or shape from the model — raises
`CheckpointError` naming what differs. Files are written to a temporary name and renamed, so an interrupted
save never replaces a good checkpoint with a broken one.

The sidecar is not trusted: it must be a JSON object whose `config` is a mapping; the configs it holds are
range-checked by their dataclasses (`model/limits.py`); and before a module is built for real, `check_header`
builds it under an element budget (a tensor past twice the file's size is refused before it is allocated) and
compares every tensor name and shape with the safetensors file's own header (read alone: 8-byte length + JSON,
no tensor data), so a sidecar that lies about the model cannot make the loader allocate much more than the file
holds.
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch.overrides import TorchFunctionMode
from torch.utils._device import _device_constructors

from ..config import ConfigError, from_dict

FORMAT = 'rodyn_checkpoint'
FORMAT_VERSION = 1
MAX_SIDECAR_BYTES = 16 << 20       # a sidecar is a few KB; anything past this is not one
MAX_HEADER_BYTES = 100 << 20       # safetensors' own limit on its JSON header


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


def _umask() -> int:
    """The process umask, read without changing it where Linux says it (os.umask sets it to read it, which
    another thread creating a file at that moment would see)."""
    try:
        for line in Path('/proc/self/status').read_text().splitlines():
            if line.startswith('Umask:'):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def save(prefix: str | Path, kind: str, config: dict[str, Any], tensors: dict[str, torch.Tensor],
         extra: dict[str, Any] | None = None) -> Path:
    tpath, jpath = paths(prefix)
    tpath.parent.mkdir(parents=True, exist_ok=True)
    tmp_t, tmp_j = tpath.with_name(tpath.name + '.tmp'), jpath.with_name(jpath.name + '.tmp')
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp_t))
    meta = {'format': FORMAT, 'format_version': FORMAT_VERSION, 'kind': kind, 'config': config,
            'sha256': _sha256(tmp_t), 'extra': extra or {}}
    tmp_j.write_text(json.dumps(meta, indent=2, sort_keys=True))
    umask = _umask()   # the files get the user's usual mode (safetensors writes 0600)
    for f in (tmp_t, tmp_j):
        os.chmod(f, 0o666 & ~umask)
    os.replace(tmp_t, tpath)
    os.replace(tmp_j, jpath)
    return tpath


def read_meta(prefix: str | Path, kind: str | None = None) -> dict[str, Any]:
    tpath, jpath = paths(prefix)
    if not jpath.is_file() or not tpath.is_file():
        raise CheckpointError(f'checkpoint {Path(prefix)}: expected {tpath.name} and {jpath.name} in {tpath.parent}')
    if jpath.stat().st_size > MAX_SIDECAR_BYTES:
        raise CheckpointError(f'{jpath}: {jpath.stat().st_size} bytes, too large for a checkpoint sidecar')
    try:
        meta = json.loads(jpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise CheckpointError(f'{jpath}: not valid JSON ({exc})') from exc
    if not isinstance(meta, dict):
        raise CheckpointError(f'{jpath}: expected a JSON object, got {type(meta).__name__}')
    if not isinstance(meta.get('config'), dict):
        raise CheckpointError(f'{jpath}: "config" must be a mapping, got {type(meta.get("config")).__name__}')
    if not isinstance(meta.get('extra', {}), dict):
        raise CheckpointError(f'{jpath}: "extra" must be a mapping, got {type(meta.get("extra")).__name__}')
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
    where = f'{prefix} {key or ""} config'.replace('  ', ' ')
    config = meta.get('config') if isinstance(meta, dict) else None
    data = config if key is None or not isinstance(config, dict) else config.get(key)
    if not isinstance(data, dict):
        raise CheckpointError(f'{where}: expected a mapping, got {type(data).__name__}')
    try:
        return from_dict(cls, data, where=where)
    except (ConfigError, KeyError, TypeError, ValueError, ArithmeticError, AttributeError, RecursionError) as exc:
        # ValueError: out-of-range values (the dataclasses' __post_init__); ArithmeticError: ZeroDivision /
        # Overflow from values no check foresaw
        raise CheckpointError(f'{prefix}: the stored config does not fit this code: {exc}') from exc


def read_header(prefix: str | Path) -> dict[str, tuple[str, tuple[int, ...]]]:
    """{tensor name: (dtype, shape)} from a safetensors file's header alone (no tensor data is read):
    8 bytes little-endian header length, then that many bytes of JSON. CheckpointError when it is not a
    consistent safetensors header (offsets must tile the data that follows it exactly)."""
    tpath, _ = paths(prefix)
    try:
        size = tpath.stat().st_size
        with tpath.open('rb') as f:
            head = f.read(8)
            if len(head) < 8:
                raise CheckpointError(f'{tpath}: {size} bytes, too short for a safetensors file')
            n = int.from_bytes(head, 'little')
            if n > MAX_HEADER_BYTES or 8 + n > size:
                raise CheckpointError(f'{tpath}: header length {n} does not fit a file of {size} bytes')
            header = json.loads(f.read(n))
    except OSError as exc:
        raise CheckpointError(f'{tpath}: unreadable ({exc})') from exc
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise CheckpointError(f'{tpath}: safetensors header is not valid JSON ({exc})') from exc
    if not isinstance(header, dict):
        raise CheckpointError(f'{tpath}: safetensors header is not a JSON object')
    out: dict[str, tuple[str, tuple[int, ...]]] = {}
    spans = []
    for name, entry in header.items():
        if name == '__metadata__':
            continue
        try:
            dtype, shape, (lo, hi) = str(entry['dtype']), tuple(entry['shape']), entry['data_offsets']
            if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in (*shape, lo, hi)):
                raise ValueError('shape and offsets must be non-negative integers')
            if lo > hi:
                raise ValueError('data_offsets decrease')
        except (TypeError, KeyError, ValueError) as exc:
            raise CheckpointError(f'{tpath}: safetensors header entry {name!r} is malformed ({exc})') from exc
        out[name] = (dtype, shape)
        spans.append((lo, hi))
    data_bytes = size - 8 - n
    end = 0
    for lo, hi in sorted(spans):
        if lo != end:
            raise CheckpointError(f'{tpath}: safetensors tensors do not tile the data (gap or overlap at {lo})')
        end = hi
    if end != data_bytes:
        raise CheckpointError(f'{tpath}: safetensors header describes {end} data bytes, the file holds {data_bytes}')
    return out


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n


SLACK_ELEMS = 1 << 24     # check_header: tensors beyond the file's own a module may make (rope tables ...)


class _OverBudget(Exception):
    pass


class _Budget(TorchFunctionMode):
    """Counts the elements of every tensor factory call (torch.empty, zeros, randn ...) and refuses, before
    allocating, one that would take the total past `limit`: a module built on the CPU under it never grows
    beyond what the checkpoint file could fill. (Built on the meta device instead, the random initializers
    run torch's Python reference kernels, whose first use imports sympy and torch._dynamo: ~3 s of every node
    start on a 2-core CPU.)"""

    def __init__(self, limit: int):
        super().__init__()
        self.limit, self.total = limit, 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _SIZED:
            size = kwargs.get('size', args[0] if len(args) == 1 and not isinstance(args[0], int) else args)
            if func is torch.full:
                size = args[0] if args else kwargs['size']
            self._add(_numel(tuple(int(d) for d in size)))
            return func(*args, **kwargs)
        out = func(*args, **kwargs)
        if func in _device_constructors() and isinstance(out, torch.Tensor):
            self._add(out.numel())
        return out

    def _add(self, n: int) -> None:
        self.total += n
        if self.total > self.limit:
            raise _OverBudget(self.total)


_SIZED = (torch.empty, torch.zeros, torch.ones, torch.randn, torch.rand, torch.full)


def check_header(prefix: str | Path, builders: dict[str, Callable[[], torch.nn.Module]]) -> None:
    """Before the tensors are read: build each module on the CPU under a budget of elements (twice the file's
    plus SLACK_ELEMS: a tensor factory call past it is refused before it allocates) and require its state-dict
    names and shapes, under its key prefix, to match the tensor file's header.

    builders: {key prefix: () -> module}, e.g. {'model.': lambda: Tokenizer(cfg)}. A sidecar config that
    disagrees with the tensors it ships with (a lying width, depth, codebook size ...) is a CheckpointError
    naming the first differences, and nothing larger than the file is ever built."""
    tpath, _ = paths(prefix)
    header = read_header(prefix)
    file_elems = sum(_numel(shape) for _, shape in header.values())
    implied: dict[str, tuple[int, ...]] = {}
    budget = _Budget(2 * file_elems + SLACK_ELEMS)
    for key, build in builders.items():
        try:
            with torch.device('cpu'), budget:
                module = build()
        except _OverBudget as exc:
            raise CheckpointError(f'{tpath}: the sidecar config implies more than {budget.limit:,} values '
                                  f'({exc.args[0]:,} so far), the file holds {file_elems:,}') from None
        except (ValueError, TypeError, ArithmeticError, RuntimeError) as exc:
            raise CheckpointError(f'{prefix}: the stored config does not build a model: {exc}') from exc
        for name, t in module.state_dict().items():
            implied[key + name] = tuple(t.shape)
        del module
    total = sum(_numel(s) for s in implied.values())
    own = {k: v for k, v in header.items() if any(k.startswith(p) for p in builders)}
    missing = sorted(set(implied) - set(own))
    unexpected = sorted(set(own) - set(implied))
    reshaped = [f'{k}: file {own[k][1]} vs config {implied[k]}' for k in sorted(set(implied) & set(own))
                if tuple(own[k][1]) != implied[k]]
    if missing or unexpected or reshaped or total > file_elems:
        parts = [f'the config implies {total:,} values, the file holds {file_elems:,}'] if total > file_elems else []
        if missing:
            parts.append(f'missing {missing[:5]}{" ..." if len(missing) > 5 else ""}')
        if unexpected:
            parts.append(f'unexpected {unexpected[:5]}{" ..." if len(unexpected) > 5 else ""}')
        if reshaped:
            parts.append('shape differs: ' + '; '.join(reshaped[:5]))
        raise CheckpointError(f'{tpath}: the sidecar config does not match the tensor file: ' + ', '.join(parts))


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
