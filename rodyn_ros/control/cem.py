"""The cross-entropy method over action sequences, independent of the model that scores them.

A plan is H rows of Meta-World's 4-D delta action (dx, dy, dz, gripper effort) in [-1, 1], one per 20 Hz frame.
Each `plan` call samples `population` sequences around a Gaussian (mean, std), asks `score` for their
returns, refits the Gaussian to the `elites` best, and repeats `iterations` times; the best sequence seen is
the answer. Between calls the mean is shifted by the frames executed (warm start, as in PETS / MPPI-style
MPC), so a re-plan refines the last plan instead of starting over.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

ACTION_DIM = 4


@dataclass(frozen=True)
class CEMConfig:
    horizon: int = 8            # frames per plan (the world model imagines at most max_future_frames)
    population: int = 16        # candidate sequences scored per iteration
    elites: int = 4             # best candidates the Gaussian is refitted to
    iterations: int = 2         # sample-score-refit rounds per plan call
    init_std: float = 0.6       # std of a fresh Gaussian (actions are clipped to [-1, 1])
    min_std: float = 0.05       # floor of the refitted std (keeps some exploration)

    def __post_init__(self) -> None:
        if not (1 <= self.horizon and 1 <= self.elites <= self.population and self.iterations >= 1):
            raise ValueError(f'CEM needs horizon >= 1, 1 <= elites <= population, iterations >= 1, got {self}')
        if not (0 < self.init_std and 0 <= self.min_std <= self.init_std):
            raise ValueError(f'CEM needs 0 <= min_std <= init_std and init_std > 0, got {self}')

    @property
    def evaluations(self) -> int:
        """Candidate sequences scored per plan call (the budget the variants share)."""
        return self.population * self.iterations


class CEM:
    def __init__(self, cfg: CEMConfig, rng: np.random.Generator):
        self.cfg, self.rng = cfg, rng
        self.mean = np.zeros((cfg.horizon, ACTION_DIM))

    def reset(self) -> None:
        self.mean = np.zeros((self.cfg.horizon, ACTION_DIM))

    def plan(self, score: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, float]:
        """score: (K, H, 4) candidates -> (K,) returns. Returns the best sequence seen and its return."""
        c = self.cfg
        mean, std = self.mean.copy(), np.full_like(self.mean, c.init_std)
        best, best_ret = mean.copy(), -np.inf
        for _ in range(c.iterations):
            cand = np.clip(mean + std * self.rng.standard_normal((c.population, c.horizon, ACTION_DIM)), -1, 1)
            cand[0] = np.clip(mean, -1, 1)                      # the current mean is always a candidate
            ret = np.asarray(score(cand.astype(np.float32)), np.float64)
            if ret.shape != (c.population,) or not np.isfinite(ret).all():
                raise ValueError(f'score must give {c.population} finite returns, got {ret}')
            order = np.argsort(-ret)
            if ret[order[0]] > best_ret:
                best, best_ret = cand[order[0]].copy(), float(ret[order[0]])
            elite = cand[order[:c.elites]]
            mean, std = elite.mean(0), np.maximum(elite.std(0), c.min_std)
        self.mean = mean
        return best, best_ret

    def shift(self, frames: int) -> None:
        """Frames of the plan were executed: the rest becomes the next call's starting mean."""
        k = min(frames, self.cfg.horizon)
        self.mean = np.concatenate([self.mean[k:], np.zeros((k, ACTION_DIM))])


def random_plan(cfg: CEMConfig, rng: np.random.Generator) -> np.ndarray:
    """The no-model baseline: one uniform random sequence, no scoring."""
    return rng.uniform(-1, 1, (cfg.horizon, ACTION_DIM))
