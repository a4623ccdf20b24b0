"""The predictor's health as /diagnostics shows it: the key / value pairs, and the level with its message.
The node only copies a `Health` into a diagnostic_msgs/DiagnosticStatus."""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum

from .. import conventions as C
from ..conventions import NS
from .stats import Latency, RateMeter


class Level(IntEnum):       # the values of diagnostic_msgs/DiagnosticStatus
    OK = 0
    WARN = 1
    ERROR = 2


@dataclass
class HealthInputs:
    now_ns: int
    latest_stamp_ns: int | None               # the newest synchronized observation, None before the first
    max_obs_age_s: float
    rates: Mapping[str, RateMeter]
    latency: Latency                          # rollouts
    mask_latency: Latency
    rollouts: int
    has_camera_info: bool
    dropped: Mapping[str, int] = field(default_factory=dict)         # requests, by reason
    sync_dropped: Mapping[str, int] = field(default_factory=dict)    # frames dropped by the synchronizer
    bad: Mapping[str, int] = field(default_factory=dict)             # bad inputs, by kind
    clock_jumps: int = 0
    camera_info_topic: str = C.OUTPUT_CAMERA_INFO_TOPIC                # where it would be published


@dataclass(frozen=True)
class Health:
    level: Level
    message: str
    values: dict[str, str]


def _fmt(v: float | None, digits: int) -> str:
    return 'n/a' if v is None else f'{v:.{digits}f}'


def assemble(h: HealthInputs, now_mono: float | None = None) -> Health:
    """Key / values in a stable order, then the level: ERROR before the first synchronized observation, WARN
    when the inputs are stale or camera_info is missing, OK while predicting."""
    kv: dict[str, str] = {f'rate {k} (Hz)': f'{m.rate(now_mono):.1f}' for k, m in h.rates.items()}
    age = None if h.latest_stamp_ns is None else (h.now_ns - h.latest_stamp_ns) / NS
    kv['observation age (s)'] = 'none' if age is None else f'{age:.3f}'
    for q in (50, 95):
        kv[f'inference latency p{q} (s)'] = _fmt(h.latency.percentile(q), 3)
    kv['mask extraction p50 (s)'] = _fmt(h.mask_latency.percentile(50), 4)
    kv['rollouts published'] = str(h.rollouts)
    kv['requests dropped'] = str(sum(h.dropped.values()))
    kv.update({f'dropped: {k}': str(v) for k, v in h.dropped.items()})
    kv.update({f'sync dropped: {k}': str(v) for k, v in h.sync_dropped.items()})
    kv.update({f'bad input: {k}': str(v) for k, v in h.bad.items()})
    kv['clock jumps'] = str(h.clock_jumps)
    kv['camera_info'] = 'ok' if h.has_camera_info else 'missing'
    if age is None:
        return Health(Level.ERROR, 'no synchronized input yet', kv)
    if age > h.max_obs_age_s:
        return Health(Level.WARN, 'inputs stale', kv)
    if not h.has_camera_info:
        return Health(Level.WARN, f'camera_info missing: {h.camera_info_topic} not published', kv)
    return Health(Level.OK, 'predicting', kv)
