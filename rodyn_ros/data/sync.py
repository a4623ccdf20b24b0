"""Time alignment of sensor streams (pure functions on int64 nanosecond stamps).

The bag converter and the live predictor share these: nearest-stamp matching within a tolerance, a
fixed-rate resampling grid, clock-jump detection and splitting on time gaps.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..conventions import NS


@dataclass(frozen=True)
class Ordering:
    """How a stream was put in stamp order: `index` selects the kept messages, sorted, unique stamps."""

    index: np.ndarray
    duplicates: int      # messages whose stamp repeats an earlier one (first kept)
    out_of_order: int    # messages whose stamp is earlier than the one received before it


def order_by_stamp(stamps: np.ndarray) -> Ordering:
    stamps = np.asarray(stamps, dtype=np.int64)
    out_of_order = int(np.sum(np.diff(stamps) < 0)) if stamps.size > 1 else 0
    order = np.argsort(stamps, kind='stable')   # stable: among equal stamps the first received wins
    sorted_stamps = stamps[order]
    keep = np.ones(order.size, dtype=bool)
    keep[1:] = sorted_stamps[1:] != sorted_stamps[:-1]
    return Ordering(order[keep], int(np.sum(~keep)), out_of_order)


def nearest(sorted_stamps: np.ndarray, queries: np.ndarray, tolerance_ns: int) -> np.ndarray:
    """For each query the index of the nearest stamp within tolerance, else -1 (ties go to the earlier)."""
    sorted_stamps = np.asarray(sorted_stamps, dtype=np.int64)
    queries = np.asarray(queries, dtype=np.int64)
    if sorted_stamps.size == 0:
        return np.full(queries.shape, -1, dtype=np.int64)
    right = np.clip(np.searchsorted(sorted_stamps, queries), 0, sorted_stamps.size - 1)
    left = np.clip(right - 1, 0, sorted_stamps.size - 1)
    d_left = np.abs(queries - sorted_stamps[left])
    d_right = np.abs(sorted_stamps[right] - queries)
    best = np.where(d_left <= d_right, left, right)
    dist = np.minimum(d_left, d_right)
    return np.where(dist <= tolerance_ns, best, -1).astype(np.int64)


@dataclass(frozen=True)
class Resampled:
    index: np.ndarray   # indices into the sorted stream, one per kept grid point, strictly increasing
    empty_slots: int    # grid points with no frame within tolerance
    repeats: int        # grid points whose nearest frame was already used (source slower than the grid)


def resample(sorted_stamps: np.ndarray, rate_hz: float, tolerance_ns: int | None = None) -> Resampled:
    """Pick the frame nearest to each point of a `rate_hz` grid anchored at the first stamp."""
    sorted_stamps = np.asarray(sorted_stamps, dtype=np.int64)
    if sorted_stamps.size == 0:
        return Resampled(np.zeros(0, np.int64), 0, 0)
    period = NS / rate_hz
    tol = int(period / 2) if tolerance_ns is None else tolerance_ns
    n = int(np.floor((sorted_stamps[-1] - sorted_stamps[0]) / period + 1e-9)) + 1
    grid = sorted_stamps[0] + np.round(np.arange(n) * period).astype(np.int64)
    idx = nearest(sorted_stamps, grid, tol)
    empty = int(np.sum(idx < 0))
    idx = idx[idx >= 0]
    keep = np.ones(idx.size, dtype=bool)
    keep[1:] = idx[1:] != idx[:-1]
    return Resampled(idx[keep], empty, int(np.sum(~keep)))


def clock_jumps(stamps_in_receive_order: np.ndarray, jump_ns: int) -> np.ndarray:
    """Positions i where stamp[i] is more than `jump_ns` earlier than the latest stamp before it."""
    stamps = np.asarray(stamps_in_receive_order, dtype=np.int64)
    if stamps.size < 2:
        return np.zeros(0, dtype=np.int64)
    jumps = []
    running_max = stamps[0]
    for i in range(1, stamps.size):   # a jump resets the running maximum: each segment is judged alone
        if stamps[i] < running_max - jump_ns:
            jumps.append(i)
            running_max = stamps[i]
        else:
            running_max = max(running_max, stamps[i])
    return np.asarray(jumps, dtype=np.int64)


def split_on_gaps(sorted_stamps: np.ndarray, gap_ns: int | None) -> list[tuple[int, int]]:
    """[start, end) ranges of runs whose consecutive stamps are at most `gap_ns` apart (None: one run)."""
    n = len(sorted_stamps)
    if n == 0:
        return []
    if gap_ns is None:
        return [(0, n)]
    cuts = np.nonzero(np.diff(np.asarray(sorted_stamps, dtype=np.int64)) > gap_ns)[0] + 1
    bounds = [0, *cuts.tolist(), n]
    return [(bounds[i], bounds[i + 1]) for i in range(len(bounds) - 1)]
