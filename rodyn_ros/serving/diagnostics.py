"""The predictor's health as /diagnostics shows it: the key / value pairs, and the level with its message.
The node only copies a `Health` into a diagnostic_msgs/DiagnosticStatus."""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum

from .. import conventions as C
from ..conventions import NS
from .stats import Latency, RateMeter


class RolloutHealth:
    """Failed rollouts: in total, in a row (reset by a published one), and the last reason."""

    def __init__(self):
        self.failed = 0
        self.in_a_row = 0
        self.last_error: str | None = None

    def ok(self) -> None:
        self.in_a_row = 0

    def fail(self, exc: BaseException) -> None:
        self.failed += 1
        self.in_a_row += 1
        self.last_error = f'{type(exc).__name__}: {exc}'[:300]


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
    recent_bad: Mapping[str, int] = field(default_factory=dict)      # bad inputs in the last window_s
    window_s: float = 10.0
    failures: RolloutHealth = field(default_factory=RolloutHealth)
    error_after_failures: int = 3             # ERROR once this many rollouts in a row failed
    overload: str | None = None               # more asked of the node than it serves (a plan flood): WARN


@dataclass(frozen=True)
class Health:
    level: Level
    message: str
    values: dict[str, str]


def _fmt(v: float | None, digits: int) -> str:
    return 'n/a' if v is None else f'{v:.{digits}f}'


def assemble(h: HealthInputs, now_mono: float | None = None) -> Health:
    """Key / values in a stable order, then the level: ERROR before the first synchronized observation or
    when the last `error_after_failures` rollouts all failed (the reason in the message and the values), WARN
    when the inputs are stale, inputs were rejected in the last `window_s` or camera_info is missing, OK while
    predicting."""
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
    kv[f'bad inputs in the last {h.window_s:g} s'] = str(sum(h.recent_bad.values()))
    kv['clock jumps'] = str(h.clock_jumps)
    kv['camera_info'] = 'ok' if h.has_camera_info else 'missing'
    f = h.failures
    kv['rollouts failed'] = str(f.failed)
    kv['rollouts failed in a row'] = str(f.in_a_row)
    kv['last rollout error'] = f.last_error or 'none'
    if age is None:
        return Health(Level.ERROR, 'no synchronized input yet', kv)
    if f.in_a_row >= h.error_after_failures:
        return Health(Level.ERROR, f'rollouts failing: the last {f.in_a_row} failed: {f.last_error}', kv)
    if age > h.max_obs_age_s:
        return Health(Level.WARN, 'inputs stale', kv)
    if h.overload:
        return Health(Level.WARN, h.overload, kv)
    if h.recent_bad:
        worst = sorted(h.recent_bad.items(), key=lambda kv_: -kv_[1])
        listing = ', '.join(f'{k} x{n}' for k, n in worst[:3]) + (', ...' if len(worst) > 3 else '')
        return Health(Level.WARN, f'bad inputs in the last {h.window_s:g} s: {listing}', kv)
    if not h.has_camera_info:
        return Health(Level.WARN, f'camera_info missing: {h.camera_info_topic} not published', kv)
    return Health(Level.OK, 'predicting', kv)


def state_health(state: str, phase: str, elapsed_s: float, rates: Mapping[str, RateMeter],
                 now_mono: float | None = None) -> Health:
    """The node while it does not serve: loading (WARN, with what it waits for), or a lifecycle state other
    than active (unconfigured / inactive: WARN, saying which transition makes it serve)."""
    kv = {'state': state, 'waiting for' if state in ('loading', 'configuring') else 'detail': phase,
          'since start (s)': f'{elapsed_s:.1f}'}
    kv.update({f'rate {k} (Hz)': f'{m.rate(now_mono):.1f}' for k, m in rates.items()})
    if state in ('loading', 'configuring'):
        return Health(Level.WARN, f'loading: {phase}', kv)
    return Health(Level.WARN, f'{state}: {phase}', kv)
