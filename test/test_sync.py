"""Stream alignment: nearest matching, resampling, ordering, clock jumps, gap splitting."""
import numpy as np

from rodyn_ros.data import sync

MS = 1_000_000


def test_nearest_within_tolerance():
    stamps = np.array([0, 100, 200, 300]) * MS
    q = np.array([-5, 49, 51, 150, 260, 330, 400]) * MS
    assert sync.nearest(stamps, q, 40 * MS).tolist() == [0, -1, -1, -1, 3, 3, -1]
    assert sync.nearest(stamps, q, 60 * MS).tolist() == [0, 0, 1, 1, 3, 3, -1]
    assert sync.nearest(np.zeros(0, np.int64), q, MS).tolist() == [-1] * 7


def test_order_by_stamp_counts_duplicates_and_reordering():
    stamps = np.array([10, 20, 20, 15, 30, 30, 40])
    o = sync.order_by_stamp(stamps)
    assert stamps[o.index].tolist() == [10, 15, 20, 30, 40]
    assert o.index.tolist() == [0, 3, 1, 4, 6]   # the first received of equal stamps wins
    assert (o.duplicates, o.out_of_order) == (2, 1)


def test_resample_30hz_with_jitter_to_10hz():
    rng = np.random.default_rng(0)
    n = 300
    stamps = (np.arange(n) * 1e9 / 30 + rng.uniform(-3, 3, n) * MS).astype(np.int64)
    stamps.sort()
    r = sync.resample(stamps, 10.0)
    assert r.empty_slots == 0 and r.repeats == 0
    assert r.index.size == 100
    dt = np.diff(stamps[r.index]) / 1e6
    assert np.all(np.abs(dt - 100) < 10)


def test_resample_source_slower_than_rate_reports_repeats_and_holes():
    stamps = np.arange(0, 10) * 250 * MS          # 4 Hz source
    r = sync.resample(stamps, 10.0)
    assert r.index.tolist() == list(range(10))   # each source frame used once
    assert r.empty_slots + r.repeats + r.index.size == 23  # 2.25 s at 10 Hz: 23 grid points
    assert r.repeats > 0 and r.empty_slots > 0


def test_clock_jumps_and_gaps():
    stamps = np.array([100, 101, 102, 5, 6, 7, 200, 201], dtype=np.int64) * sync.NS
    assert sync.clock_jumps(stamps, 1 * sync.NS).tolist() == [3]
    assert sync.clock_jumps(np.array([3, 2, 4]) * MS, sync.NS).tolist() == []   # jitter is not a jump
    assert sync.split_on_gaps(np.array([0, 1, 2, 10, 11, 30]), 5) == [(0, 3), (3, 5), (5, 6)]
    assert sync.split_on_gaps(np.array([0, 1, 50]), None) == [(0, 3)]
