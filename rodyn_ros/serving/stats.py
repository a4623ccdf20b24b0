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
