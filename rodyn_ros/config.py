"""YAML -> nested dataclasses, validated once at the edge: unknown keys and wrong types are errors."""
from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar('T')


class ConfigError(ValueError):
    """A configuration file or override does not fit the expected schema."""


def from_dict(cls: type[T], data: dict[str, Any] | None, where: str = '') -> T:
    """Build dataclass `cls` from a mapping; nested dataclass fields are built recursively."""
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f'{where or cls.__name__}: expected a mapping, got {type(data).__name__}')
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f'{where or cls.__name__}: unknown key(s) {unknown}; known: {sorted(fields)}')
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f'{where}.{name}' if where else name)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f'{where or cls.__name__}: {exc}') from exc


def _coerce(hint: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        errors = []
        for arg in non_none:
            try:
                return _coerce(arg, value, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError('; '.join(errors))
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f'{where}: expected a list, got {value!r}')
        inner = args[0] if args else Any
        items = [_coerce(inner, v, f'{where}[{i}]') for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f'{where}: expected a mapping, got {value!r}')
        return dict(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f'{where}: expected a number, got {value!r}')
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f'{where}: expected an integer, got {value!r}')
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f'{where}: expected true/false, got {value!r}')
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f'{where}: expected a string, got {value!r}')
        return value
    if typing.get_origin(hint) is typing.Literal:
        if value not in args:
            raise ConfigError(f'{where}: expected one of {list(args)}, got {value!r}')
        return value
    return value


# Limits of `parse_yaml`: far above any config of this project (the largest is ~3 KB, 4 levels deep).
MAX_YAML_BYTES = 1 << 20
MAX_YAML_DEPTH = 64
MAX_YAML_VALUES = 100_000   # scalars and collections once every alias is expanded


def parse_yaml(text: str, where: str) -> Any:
    """YAML text -> Python objects, with the size, nesting and alias-expansion limits checked on PyYAML's event
    stream (an iterative parser: no recursion, no object built) before anything is constructed: an alias bomb
    or 10^5 nested '[' is a one-line ConfigError naming `where`, not minutes of work or a RecursionError.
    Text that is not YAML raises yaml.YAMLError, as yaml.safe_load does."""
    if len(text) > MAX_YAML_BYTES:
        raise ConfigError(f'{where}: {len(text):,} characters of YAML, more than the limit of {MAX_YAML_BYTES:,}')
    sizes: dict[str, int] = {}   # anchor -> values it expands to
    open_: list[tuple[str | None, int]] = []   # (anchor, running total at its start) per open collection
    total = 0
    for ev in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(ev, yaml.CollectionStartEvent):
            open_.append((ev.anchor, total))
            total += 1
            if len(open_) > MAX_YAML_DEPTH:
                raise ConfigError(f'{where}: YAML nested deeper than {MAX_YAML_DEPTH} levels (line '
                                  f'{ev.start_mark.line + 1}); refused')
        elif isinstance(ev, yaml.CollectionEndEvent):
            anchor, start = open_.pop()
            if anchor is not None:
                sizes[anchor] = total - start
        elif isinstance(ev, yaml.ScalarEvent):
            total += 1
            if ev.anchor is not None:
                sizes[ev.anchor] = 1
        elif isinstance(ev, yaml.AliasEvent):
            total += sizes.get(ev.anchor, 1)
        if total > MAX_YAML_VALUES:
            raise ConfigError(f'{where}: YAML expands to more than {MAX_YAML_VALUES:,} values (aliases '
                              f'included; an alias bomb?) by line {ev.start_mark.line + 1}; refused')
    return yaml.safe_load(text)


def load_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f'config file {path} is a directory')
    if not path.is_file():
        raise ConfigError(f'config file {path} does not exist' if not path.exists() else
                          f'config file {path} is not a regular file')
    try:
        size = path.stat().st_size
        if size > MAX_YAML_BYTES:
            raise ConfigError(f'config file {path} is {size:,} bytes, more than the limit of {MAX_YAML_BYTES:,}')
        data = parse_yaml(path.read_bytes().decode('utf-8'), f'config file {path}')
    except (yaml.YAMLError, UnicodeDecodeError, OSError) as exc:
        raise ConfigError(f'config file {path} is not readable YAML: {exc}') from exc
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f'config file {path}: expected a mapping of settings at the top, got '
                          f'{type(data).__name__}')
    return data or {}


def load_config(cls: type[T], path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> T:
    """Defaults of `cls`, updated by the YAML at `path`, updated by `overrides` (dotted keys allowed)."""
    data: dict[str, Any] = load_yaml(path) if path is not None else {}
    for key, value in (overrides or {}).items():
        node = data
        *parents, leaf = key.split('.')
        for i, p in enumerate(parents):
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f'{key}: {".".join(parents[:i + 1])} is a setting, not a section')
        node[leaf] = value
    return from_dict(cls, data, where=str(path) if path else cls.__name__)


def to_dict(obj: Any) -> dict[str, Any]:
    return dataclasses.asdict(obj)
