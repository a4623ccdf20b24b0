"""The last few synchronized observations, and the T0 context frames at the model's frame interval."""
from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..conventions import NS


@dataclass
class Observation:
    stamp: int                    # ns
    rgb: np.ndarray | None        # (h, w, 3) uint8 at the model resolution (None: not decoded yet, see raw)
    depth: np.ndarray | None      # (h, w) float32 metres, NaN invalid (None: not decoded yet)
    ee_pose: np.ndarray           # (7,) x y z qx qy qz qw
    gripper: float
    mask: np.ndarray | None = None  # (h, w) uint8 {0, 1}, None when no mask is known
    src_size: tuple[int, int] = (0, 0)
    frame_id: str = ''
    raw: Any = None               # the undecoded (colour, depth) messages when decoding on demand, else None

    @property
    def decoded(self) -> bool:
        return self.raw is None

    def decode(self, fn: Callable[[Any], tuple[np.ndarray, np.ndarray]]) -> None:
        """Decode on demand, once: fn(raw) -> (rgb, depth); the raw messages are then dropped. An exception
        from fn propagates and leaves the observation undecoded."""
        if self.raw is not None:
            self.rgb, self.depth = fn(self.raw)
            self.raw = None


class ContextHistory:
    """Keeps `keep_s` seconds of observations; a stamp jumping back by more than `jump_s` clears it.
    Observations may hold raw messages (`Observation.raw`) that are decoded only when a request picks them."""

    def __init__(self, keep_s: float = 2.0, jump_s: float = 0.5, maxlen: int = 256):
        self.keep_ns, self.jump_ns = int(keep_s * NS), int(jump_s * NS)
        self.obs: deque[Observation] = deque(maxlen=maxlen)
        self.clock_jumps = 0

    def add(self, o: Observation) -> bool:
        """Append; returns False (and clears the history) on a clock jump back."""
        if self.obs and o.stamp < self.obs[-1].stamp - self.jump_ns:
            self.obs.clear()
            self.clock_jumps += 1
            self.obs.append(o)
            return False
        if self.obs and o.stamp <= self.obs[-1].stamp:
            return True    # duplicate or slightly out of order: keep the newer one we have
        self.obs.append(o)
        while self.obs and self.obs[-1].stamp - self.obs[0].stamp > self.keep_ns:
            self.obs.popleft()
        return True

    def clear(self) -> None:
        self.obs.clear()

    @property
    def latest(self) -> Observation | None:
        return self.obs[-1] if self.obs else None

    def context(self, frames: int, dt_s: float) -> list[Observation] | None:
        """`frames` observations ending at the latest one, spaced `dt_s` apart (nearest within dt/2)."""
        if not self.obs:
            return None
        stamps = np.array([o.stamp for o in self.obs], dtype=np.int64)
        dt = int(dt_s * NS)
        picked = []
        for i in range(frames):
            target = stamps[-1] - (frames - 1 - i) * dt
            j = int(np.argmin(np.abs(stamps - target)))
            if abs(int(stamps[j]) - target) > dt // 2:
                return None
            picked.append(self.obs[j])
        return picked
