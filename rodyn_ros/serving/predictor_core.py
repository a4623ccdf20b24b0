"""Run the world model for the node: context observations + a plan -> imagined frames with their stamps.

torch is imported only where the model runs (`LocalRunner`): a node whose model lives in the inference process
(serving/inference_process.py) never imports it."""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..conventions import NS
from .history import Observation
from .masks import MaskSource

if TYPE_CHECKING:
    from ..model.world_model import WorldModel


@dataclass
class Prediction:
    base_stamp: int            # ns, stamp of the last observed frame
    stamps: list[int]          # ns, the future time each step depicts
    rgb: np.ndarray            # (N, H, h, w, 3) uint8
    depth: np.ndarray          # (N, H, h, w) float32 metres, NaN invalid
    mask: np.ndarray           # (N, H, h, w) uint8 {0, 1}
    reward: np.ndarray | None  # (N, H)
    latency_s: float
    seed: int = 0              # the sampling seed of this rollout (seed parameter + call index)
    context_masks_valid: int | None = None   # context frames with a robot mask (None: counted in the child)
    future_masks: str = 'predicted'          # what mask guidance was fed: predicted | rendered


def sample_spread(depth: np.ndarray) -> np.ndarray:
    """(N, ...) depth of N samples -> the standard deviation over them (float32; NaN where any sample is NaN)."""
    with np.errstate(invalid='ignore'):
        return np.std(depth, axis=0).astype(np.float32)


@dataclass
class Scores:
    """Candidate plans scored through the world model (`PredictorCore.score`)."""
    base_stamp: int            # ns, stamp of the last observed frame
    returns: np.ndarray        # (K,) predicted return per plan: reward summed over its frames, mean over samples
    spread: np.ndarray         # (K,) standard deviation of that return over the samples (0 with one sample)
    rewards: np.ndarray        # (K, N, H) per sample and imagined frame
    latency_s: float
    seed: int


Frames = tuple[np.ndarray, np.ndarray, np.ndarray, 'np.ndarray | None']   # rgb, depth, mask, reward: (N, k, ...)


class LocalRunner:
    """The world model in this process: a context batch (numpy, one request) + a plan -> every sample's frames.
    `serving.inference_process.ProcessRunner` runs one of these in a child process behind the same `run`.
    With `mask_net` (a MaskNet), a context sent without 'robot_mask' gets its masks here, and `on_masks(seconds)`
    (when set) hears how long they took."""

    def __init__(self, model: WorldModel, samples: int = 1, temperature: float = 1.0, top_k: int | None = 100,
                 passes: int | None = None, mask_net: Any = None, device: str = 'cpu'):
        self.model, self.samples, self.temperature, self.top_k = model, samples, temperature, top_k
        self.passes, self.mask_net, self.device = passes, mask_net, device
        self.on_masks: Callable[[float], None] | None = None

    def run(self, ctx: dict[str, np.ndarray], plan: np.ndarray, seed: int,
            on_step: Callable[..., None] | None = None) -> Frames:
        """ctx: the model's context arrays without the batch axis; plan (H, 8). With `on_step`, one action at a
        time (`WorldModel.start` + `RolloutSession.step`, the same tokens for a seed as one call), calling
        on_step(j, rgb, depth, mask, reward) with every sample's frame j as soon as it exists."""
        import torch

        known = ctx.get('future_robot_mask')       # rendered future masks (a joint-space plan), or None
        ctx = {k: v for k, v in ctx.items() if k != 'future_robot_mask'}
        if 'robot_mask' not in ctx:
            ctx = {**ctx, **self._masks(ctx)}
        batch = {k: torch.from_numpy(np.asarray(v))[None] for k, v in ctx.items()}
        fm = torch.from_numpy(np.asarray(known, np.float32))[None] if known is not None else None
        actions = torch.from_numpy(plan[None].astype(np.float32))
        size = ctx['rgb'].shape[1:3]
        if on_step is None:
            known_masks = {'future_masks': fm} if fm is not None else {}    # only where there are any
            r = self.model.rollout(batch, actions, n_samples=self.samples, temperature=self.temperature,
                                   top_k=self.top_k, seed=seed, passes=self.passes, **known_masks)
            return _frames(r, size)
        with torch.no_grad():
            session = self.model.start(batch, n_samples=self.samples, temperature=self.temperature,
                                       top_k=self.top_k, seed=seed, passes=self.passes)
            steps = []
            for j in range(actions.shape[1]):
                step = session.step(actions[:, j]) if fm is None else session.step(actions[:, j], fm[:, j:j + 1])
                parts = _frames(step, size)
                on_step(j, *(None if x is None else x[:, 0] for x in parts))
                steps.append(parts)
        return tuple(None if parts[0] is None else np.concatenate(parts, 1) for parts in zip(*steps))

    def score(self, ctx: dict[str, np.ndarray], plans: np.ndarray, seed: int) -> np.ndarray:
        """K candidate plans (K, H, 8) from one context -> the reward head's (K, N, H) rewards, N = samples
        (`WorldModel.score`: only the masks mask guidance needs are decoded, never colour or depth)."""
        import torch

        if not self.model.transformer.cfg.reward_head:
            raise ValueError('the checkpoint has no reward head: candidate plans cannot be scored')
        if 'robot_mask' not in ctx:
            ctx = {**ctx, **self._masks(ctx)}
        batch = {k: torch.from_numpy(np.asarray(v))[None] for k, v in ctx.items()}
        r = self.model.score(batch, torch.from_numpy(np.asarray(plans, np.float32)), n_samples=self.samples,
                             temperature=self.temperature, top_k=self.top_k, seed=seed, passes=self.passes)
        k = plans.shape[0]
        return r.reward[0].reshape(k, self.samples, -1).cpu().numpy().astype(np.float32)

    def _masks(self, ctx: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The MaskNet's robot masks of the context frames (`LearnedMaskSource`, run where the model is)."""
        import torch

        if self.mask_net is None:
            raise ValueError("the context has no 'robot_mask' and this runner has no mask_net")
        t = time.perf_counter()
        with torch.no_grad():
            prob = self.mask_net.predict(torch.from_numpy(ctx['rgb']).to(self.device),
                                         torch.from_numpy(ctx['depth']).to(self.device)).cpu().numpy()
        if self.on_masks is not None:
            self.on_masks(time.perf_counter() - t)
        return {'robot_mask': (prob > 0.5).astype(np.uint8), 'robot_mask_valid': np.ones(len(prob), bool)}


class PredictorCore:
    """Context observations + a plan -> a Prediction: the robot masks (here), the rollout (in `runner`: this
    process by default, or a child process), the future stamps and the seed of each call. With a runner (the
    inference process) `model` may be None: `frame_dt_s` and `context_frames` then come from the child's facts;
    a `RemoteMasks` source leaves the masks to the runner."""

    def __init__(self, model: WorldModel | None, masks: MaskSource, horizon: int, samples: int = 1,
                 temperature: float = 1.0, top_k: int | None = 100, seed: int = 0, frame_dt_s: float | None = None,
                 passes: int | None = None, runner=None, context_frames: int | None = None):
        self.model, self.masks, self.horizon, self.seed = model, masks, horizon, seed
        self.passes = passes or None     # parallel decoding passes per frame; None = token by token
        self.runner = runner if runner is not None else LocalRunner(model, samples, temperature, top_k, self.passes)
        self._context_frames = context_frames if context_frames is not None else model.context_frames
        if frame_dt_s is None:
            rate = getattr(model, 'data_info', {}).get('rate_hz')
            if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not rate > 0:
                raise ValueError(f'the model data rate_hz is {rate!r}: expected a number > 0 (or pass frame_dt_s)')
            frame_dt_s = 1.0 / rate
        elif not frame_dt_s > 0:
            raise ValueError(f'frame_dt_s must be > 0, got {frame_dt_s!r}')
        self.dt_s = float(frame_dt_s)
        self.calls = 0

    @property
    def context_frames(self) -> int:
        return self._context_frames

    def _context(self, context: list[Observation]) -> tuple[dict[str, np.ndarray], int | None]:
        """The context arrays of a request and how many frames have a robot mask (None: the runner masks)."""
        ctx = {'rgb': np.stack([o.rgb for o in context]), 'depth': np.stack([o.depth for o in context]),
               'ee_pose': np.stack([o.ee_pose for o in context]).astype(np.float32),
               'gripper': np.array([o.gripper for o in context], np.float32)}
        valid = None
        if not isinstance(self.masks, RemoteMasks):
            ctx['robot_mask'], ctx['robot_mask_valid'] = self.masks.masks(context)
            valid = int(np.count_nonzero(ctx['robot_mask_valid']))
        return ctx, valid

    def score(self, context: list[Observation], plans: np.ndarray) -> Scores:
        """K candidate plans (K, H, 8) -> each plan's predicted return (the reward head summed over its H
        imagined frames, mean over the samples) and its spread (standard deviation over the samples)."""
        t = time.perf_counter()
        ctx, _ = self._context(context)
        seed = self.seed + self.calls
        rewards = self.runner.score(ctx, plans, seed)
        self.calls += 1
        returns = rewards.sum(-1)                                # (K, N)
        return Scores(context[-1].stamp, returns.mean(1), returns.std(1), rewards, time.perf_counter() - t, seed)

    def predict(self, context: list[Observation], plan: np.ndarray,
                on_step: Callable[[StepFrames], None] | None = None,
                future_masks: np.ndarray | None = None) -> Prediction:
        """Imagine `horizon` frames (x samples) after `context` for `plan` (H, 8). With `on_step`, each step's
        frames are handed over as soon as they exist (`LocalRunner.run`), so a consumer can publish the near
        future while the far future is still being imagined."""
        t = time.perf_counter()
        ctx, valid = self._context(context)
        if future_masks is not None:     # (H, h, w) rendered masks of the imagined frames: mask guidance
            ctx['future_robot_mask'] = np.asarray(future_masks, np.uint8)
        seed = self.seed + self.calls
        base = context[-1].stamp
        stamps = [base + int(round((j + 1) * self.dt_s * NS)) for j in range(self.horizon)]
        step_cb = None
        if on_step is not None:
            def step_cb(j, rgb, depth, mask, reward):
                on_step(StepFrames(j, stamps[j], rgb, depth, mask, reward, time.perf_counter() - t))
        rgb, depth, mask, reward = self.runner.run(ctx, plan, seed, step_cb)
        self.calls += 1      # after success: the seed of rollout i is seed + i (docs/node.md)
        return Prediction(base, stamps, rgb, depth, mask, reward, time.perf_counter() - t, seed, valid,
                          'predicted' if future_masks is None else 'rendered')

    def close(self) -> None:
        if hasattr(self.runner, 'close'):
            self.runner.close()


class RemoteMasks(MaskSource):
    """mask_source learned with the inference process: the MaskNet runs in the child (`LocalRunner.mask_net`);
    its times arrive in `latency` (the runner's)."""
    name = 'learned'

    def __init__(self, latency=None):
        super().__init__()
        if latency is not None:
            self.latency = latency


@dataclass
class StepFrames:
    """One step of a streamed rollout (`PredictorCore.predict(..., on_step=)`): every sample's frame j."""
    step: int                  # j: the frame depicts stamp = base_stamp + (j + 1) * frame_dt
    stamp: int                 # ns
    rgb: np.ndarray            # (N, h, w, 3) uint8
    depth: np.ndarray          # (N, h, w) float32 metres, NaN invalid
    mask: np.ndarray           # (N, h, w) uint8 {0, 1}
    reward: np.ndarray | None  # (N,)
    latency_s: float           # since the prediction started


def _frames(r, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """A batch-1 RolloutResult as numpy (N, k, ...): rgb uint8, depth float32 (NaN where the model has no
    depth), mask uint8 {0, 1} (zeros where it has no mask head), reward (N, k) or None."""
    rgb = r.rgb[0].cpu().numpy()
    n, k = rgb.shape[:2]
    depth = (r.depth[0].cpu().numpy().astype(np.float32) if r.depth is not None
             else np.full((n, k, *size), np.nan, np.float32))
    mask = ((r.mask[0].cpu().numpy() > 0.5).astype(np.uint8) if r.mask is not None
            else np.zeros((n, k, *size), np.uint8))
    return rgb, depth, mask, None if r.reward is None else r.reward[0].cpu().numpy()
