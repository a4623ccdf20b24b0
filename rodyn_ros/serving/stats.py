"""Health numbers for /diagnostics: message rates, latency percentiles, counters. Message-time or monotonic."""
from __future__ import annotations

import time
from collections import deque

import numpy as np


class RateMeter:
    """Messages per second over a sliding window of arrival times (monotonic clock)."""

    def __init__(self, window_s: float = 5.0):
        self.window = window_s
        self.times: deque[float] = deque(maxlen=10_000)
        self.last: float | None = None

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self.times.append(now)
        self.last = now

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        while self.times and now - self.times[0] > self.window:
            self.times.popleft()
        return len(self.times) / self.window

    def age(self, now: float | None = None) -> float | None:
        now = time.monotonic() if now is None else now
        return None if self.last is None else now - self.last


class Latency:
    """The last N durations (seconds) and their percentiles."""

    def __init__(self, n: int = 200):
        self.values: deque[float] = deque(maxlen=n)

    def add(self, seconds: float) -> None:
        self.values.append(seconds)

    def percentile(self, q: float) -> float | None:
        return float(np.percentile(self.values, q)) if self.values else None


class EventWindow:
    """How often each kind of event happened in the last `window_s` seconds (monotonic clock), bounded."""

    def __init__(self, window_s: float = 10.0, maxlen: int = 10_000):
        self.window = window_s
        self.events: deque[tuple[float, str]] = deque(maxlen=maxlen)

    def add(self, key: str, now: float | None = None) -> None:
        self.events.append((time.monotonic() if now is None else now, key))

    def counts(self, now: float | None = None) -> dict[str, int]:
        now = time.monotonic() if now is None else now
        while self.events and now - self.events[0][0] > self.window:
            self.events.popleft()
        out: dict[str, int] = {}
        for _, k in self.events:
            out[k] = out.get(k, 0) + 1
        return out
