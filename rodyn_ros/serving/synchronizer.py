"""Approximate time synchronization of camera and arm streams (message_filters has no wheel; this is ours).

Colour frames are the pivot. A colour frame is emitted once every required stream has a message within its
tolerance of the frame's stamp; it waits while a match can still arrive (the stream has nothing newer than
stamp + tolerance yet) for at most `max_wait_s` of message time, then is dropped with the reason (an optional
stream is waited for only once it has published; without a match the frame goes out without it). Buffers are
bounded, so nothing grows without limit. Time is message time (header stamps), never the wall clock.
"""
from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

from ..conventions import NS


@dataclass
class StreamSpec:
    name: str
    tolerance_s: float
    required: bool = True


@dataclass
class Synced:
    stamp: int                                  # ns, the colour frame's stamp
    values: dict[str, Any] = field(default_factory=dict)   # stream -> matched value (absent if optional)


def predictor_streams(sync_tolerance_s: float, state_tolerance_s: float, mask_topic: bool) -> list[StreamSpec]:
    """The streams the predictor synchronizes with its colour frames: depth (and a mask topic, optional) within
    sync_tolerance_s, the EE pose and the gripper joint within state_tolerance_s."""
    streams = [StreamSpec('depth', sync_tolerance_s), StreamSpec('ee_pose', state_tolerance_s),
               StreamSpec('gripper', state_tolerance_s)]
    if mask_topic:
        streams.append(StreamSpec('mask', sync_tolerance_s, required=False))
    return streams


class ApproximateSync:
    def __init__(self, streams: list[StreamSpec], max_wait_s: float = 0.2, buffer: int = 64, pending: int = 8,
                 jump_s: float = 0.5):
        self.specs = {s.name: s for s in streams}
        self.buffers: dict[str, deque] = {s.name: deque(maxlen=buffer) for s in streams}
        self.pending: deque = deque(maxlen=pending)
        self.max_wait_ns = int(max_wait_s * NS)
        self.jump_ns = int(jump_s * NS)
        self.latest_ns = 0
        self.clock_jumps = 0
        self.dropped: Counter = Counter()

    def reset(self) -> None:
        for b in self.buffers.values():
            b.clear()
        self.pending.clear()
        self.latest_ns = 0

    def add(self, stream: str, stamp_ns: int, value: Any) -> list[Synced]:
        """Add a message; returns the colour frames that became complete (oldest first)."""
        if self.latest_ns and stamp_ns < self.latest_ns - self.jump_ns:   # the clock went back: start over
            self.reset()
            self.clock_jumps += 1
        self.latest_ns = max(self.latest_ns, stamp_ns)
        if stream == 'color':
            if len(self.pending) == self.pending.maxlen:
                self.dropped['pending queue full (inputs missing or late)'] += 1
            self.pending.append((stamp_ns, value))
        else:
            self.buffers[stream].append((stamp_ns, value))
        return self._emit()

    def _match(self, name: str, stamp: int) -> tuple[str, Any]:
        """('ok', value) | ('wait', None) | ('miss', None) for one stream and a colour stamp."""
        tol = int(self.specs[name].tolerance_s * NS)
        buf = self.buffers[name]
        can_wait = self.latest_ns - stamp < self.max_wait_ns
        newest = max((s for s, _ in buf), default=None)
        near = [(abs(s - stamp), v) for s, v in buf if abs(s - stamp) <= tol]
        if near:
            d, value = min(near, key=lambda x: x[0])
            if d > 0 and newest < stamp and can_wait:   # a closer one may still arrive
                return 'wait', None
            return 'ok', value
        if can_wait and (newest is None or newest < stamp + tol):
            return 'wait', None
        return 'miss', None

    def _emit(self) -> list[Synced]:
        out = []
        while self.pending:
            stamp, color = self.pending[0]
            synced = Synced(stamp, {'color': color})
            status = 'ok'
            for name, spec in self.specs.items():
                if name == 'color' or (not spec.required and not self.buffers[name]):
                    continue   # an optional stream that never published is not waited for
                st, value = self._match(name, stamp)
                if st == 'ok':
                    synced.values[name] = value
                elif st == 'wait':
                    status = 'wait'
                    break
                elif spec.required:
                    status = f'no {name} within {spec.tolerance_s * 1e3:.0f} ms'
                    break
            if status == 'wait':
                break
            self.pending.popleft()
            if status == 'ok':
                out.append(synced)
            else:
                self.dropped[status] += 1
        return out
