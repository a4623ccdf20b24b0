"""What the suite promises about floats, in one place.

A world model's rollout for a seed is a promise about *tokens*: the same context, plan and seed give the same
sampled tokens, hence the same uint8 images and 0/1 masks decoded from them. Floats derived beside the tokens
(depth in metres, rewards) are the same computation, but not bit for bit across processes, thread counts or
CPUs: oneDNN / MKL pick GEMM blockings by thread count and instruction set (an AMD EPYC with AVX2 rounds the
last bits differently from a Xeon with AVX-512, and 1 thread differently from 2). Those are compared to a
tolerance far below any real error (a reward taken from the wrong step differs by 1e-3 or more).
"""
from __future__ import annotations

import contextlib

import numpy as np

FLOAT_RTOL = 1e-5
FLOAT_ATOL = 1e-6


@contextlib.contextmanager
def torch_threads(n: int):
    """Run the block with torch's intra-op threads set to n (0: leave them), then restore them: an in-process
    reference computed with the thread count of the process it is compared with."""
    import torch

    before = torch.get_num_threads()
    if n > 0:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def assert_same_frames(want, got) -> None:
    """(rgb, depth, mask, reward) of two rollouts for one seed: images and masks equal (the same tokens),
    depth and rewards equal to FLOAT_RTOL / FLOAT_ATOL, NaN where the other is NaN."""
    names = ('rgb', 'depth', 'mask', 'reward')
    assert len(want) == len(got) == len(names)
    for name, a, b in zip(names, want, got):
        assert (a is None) == (b is None), f'{name}: one rollout has it, the other does not'
        if a is None:
            continue
        assert a.shape == b.shape and a.dtype == b.dtype, f'{name}: {a.shape} {a.dtype} vs {b.shape} {b.dtype}'
        if name in ('rgb', 'mask'):
            assert np.array_equal(a, b), f'{name}: {int((a != b).sum())} of {a.size} values differ'
        else:
            np.testing.assert_allclose(a, b, rtol=FLOAT_RTOL, atol=FLOAT_ATOL, equal_nan=True, err_msg=name)
