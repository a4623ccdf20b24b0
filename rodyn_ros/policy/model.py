"""The point-cloud policy, DP3-shaped and CPU-sized: a PointNet (shared MLP + max-pool) over each observed
cloud, an MLP over the EE state, and a head that maps both (for `n_obs_steps` frames) to a chunk of
`horizon` future actions, of which the caller executes `n_action_steps` from frame `n_obs_steps - 1` on.

Two heads: `regression` (one forward pass, MSE on the normalized chunk; the default, see
docs/imitation_experiment.md for why) and `diffusion` (DDPM training, DDIM sampling in a few steps, the
`sample` prediction DP3 uses). Normalization (DP3's `limits` mode: each channel's data range -> [-1, 1]) is a
part of the module, so its constants travel in the checkpoint's tensors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..model.limits import check_int

MAX_POINTS = 16384
MAX_DIM = 256
MAX_WIDTH = 4096


@dataclass
class PolicyConfig:
    use_point_cloud: bool = True          # false: state only (the experiment's variant e)
    use_color: bool = False               # also feed the points' rgb (DP3's default is xyz only)
    n_obs_steps: int = 2                  # observed frames (the newest and those before it)
    horizon: int = 8                      # predicted actions per chunk
    n_action_steps: int = 4               # executed actions per chunk
    encoder_channels: list[int] = field(default_factory=lambda: [64, 128, 256])   # PointNet shared-MLP widths
    encoder_out: int = 64                 # point feature per frame (projection + LayerNorm)
    state_hidden: int = 64                # state MLP: state_dim -> hidden -> hidden
    head: Literal['regression', 'diffusion'] = 'regression'
    head_width: int = 256                 # residual MLP blocks of the head
    head_blocks: int = 3
    diffusion_train_steps: int = 100      # DDPM noise levels (squared-cosine schedule)
    diffusion_inference_steps: int = 8    # DDIM steps at inference
    # filled from the data when training starts:
    n_points: int = 512
    point_channels: int = 6               # channels stored per point (xyz first)
    state_dim: int = 8
    action_dim: int = 8

    def __post_init__(self) -> None:
        check_int('n_obs_steps', self.n_obs_steps, 1, 16)
        check_int('horizon', self.horizon, 1, 256)
        check_int('n_action_steps', self.n_action_steps, 1, 256)
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(f'n_obs_steps - 1 + n_action_steps ({self.n_obs_steps - 1 + self.n_action_steps}) '
                             f'must be <= horizon ({self.horizon})')
        if not isinstance(self.encoder_channels, (list, tuple)) or not 1 <= len(self.encoder_channels) <= 8:
            raise ValueError(f'encoder_channels must be a list of 1-8 widths, got {self.encoder_channels!r}')
        for i, c in enumerate(self.encoder_channels):
            check_int(f'encoder_channels[{i}]', c, 1, MAX_WIDTH)
        for name in ('encoder_out', 'state_hidden', 'head_width'):
            check_int(name, getattr(self, name), 1, MAX_WIDTH)
        check_int('head_blocks', self.head_blocks, 1, 32)
        check_int('diffusion_train_steps', self.diffusion_train_steps, 2, 10000)
        check_int('diffusion_inference_steps', self.diffusion_inference_steps, 1, self.diffusion_train_steps)
        check_int('n_points', self.n_points, 1, MAX_POINTS)
        check_int('point_channels', self.point_channels, 3, 64)
        check_int('state_dim', self.state_dim, 1, MAX_DIM)
        check_int('action_dim', self.action_dim, 1, MAX_DIM)
        if self.head not in ('regression', 'diffusion'):
            raise ValueError(f'head must be regression or diffusion, got {self.head!r}')
        if self.use_color and self.point_channels < 6:
            raise ValueError(f'use_color needs xyz+rgb points (6 channels), the data has {self.point_channels}')

    @property
    def point_inputs(self) -> int:
        return 6 if self.use_color else 3


# -- normalization ------------------------------------------------------------------------------------------
class Normalizer(nn.Module):
    """Per-channel affine maps x -> x * scale + offset fitted on the data (DP3's `limits`: [min, max] ->
    [-1, 1]; a channel with a range under `eps` is only centred). Buffers, so they are saved with the model."""

    def __init__(self, dims: dict[str, int]):
        super().__init__()
        self.names = list(dims)
        for k, d in dims.items():
            self.register_buffer(f'{k}_scale', torch.ones(d))
            self.register_buffer(f'{k}_offset', torch.zeros(d))

    @torch.no_grad()
    def fit(self, data: dict[str, np.ndarray], eps: float = 1e-4) -> Normalizer:
        for k, x in data.items():
            flat = np.asarray(x, np.float64).reshape(-1, x.shape[-1])
            lo, hi = flat.min(0), flat.max(0)
            rng = hi - lo
            scale = np.where(rng < eps, 1.0, 2.0 / np.maximum(rng, eps))
            offset = -(lo + hi) / 2 * scale
            getattr(self, f'{k}_scale').copy_(torch.as_tensor(scale))
            getattr(self, f'{k}_offset').copy_(torch.as_tensor(offset))
        return self

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return x * getattr(self, f'{key}_scale') + getattr(self, f'{key}_offset')

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return (x - getattr(self, f'{key}_offset')) / getattr(self, f'{key}_scale')


# -- encoders -----------------------------------------------------------------------------------------------
class PointEncoder(nn.Module):
    """DP3's PointNet: Linear-LayerNorm-ReLU per point, max over points, projection + LayerNorm."""

    def __init__(self, in_channels: int, channels: list[int], out: int):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for i, w in enumerate(channels):
            layers += [nn.Linear(c, w), nn.LayerNorm(w)]
            if i < len(channels) - 1:
                layers.append(nn.ReLU())
            c = w
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Sequential(nn.Linear(c, out), nn.LayerNorm(out))

    def forward(self, points: torch.Tensor) -> torch.Tensor:   # (B, N, C) -> (B, out)
        return self.proj(self.mlp(points).max(dim=1).values)


class ResBlock(nn.Module):
    """x + MLP(LayerNorm(x) modulated by FiLM(cond))."""

    def __init__(self, width: int, cond: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.film = nn.Linear(cond, 2 * width)
        self.mlp = nn.Sequential(nn.Linear(width, width), nn.Mish(), nn.Linear(width, width))

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(cond).chunk(2, dim=-1)
        return x + self.mlp(self.norm(x) * (1 + scale) + shift)


class Head(nn.Module):
    """A residual MLP from (optional noisy chunk, condition) to a flat action chunk."""

    def __init__(self, inputs: int, cond: int, width: int, blocks: int, outputs: int):
        super().__init__()
        self.inp = nn.Linear(inputs, width) if inputs else None
        self.start = nn.Linear(cond, width)
        self.blocks = nn.ModuleList(ResBlock(width, cond) for _ in range(blocks))
        self.out = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, outputs))

    def forward(self, cond: torch.Tensor, x: torch.Tensor | None = None) -> torch.Tensor:
        h = self.start(cond) + (self.inp(x) if self.inp is not None else 0)
        for b in self.blocks:
            h = b(h, cond)
        return self.out(h)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    ang = t.float()[:, None] * freqs[None]
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


def cosine_alphas_cumprod(steps: int) -> torch.Tensor:
    """The squared-cosine ('squaredcos_cap_v2') schedule diffusion_policy and DP3 use, betas capped at 0.999."""
    s = 0.008
    f = lambda t: math.cos((t / steps + s) / (1 + s) * math.pi / 2) ** 2   # noqa: E731
    betas = torch.tensor([min(1 - f(i + 1) / f(i), 0.999) for i in range(steps)], dtype=torch.float64)
    return torch.cumprod(1 - betas, 0).float()


# -- the policy ---------------------------------------------------------------------------------------------
class PointCloudPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        dims = {'state': cfg.state_dim, 'action': cfg.action_dim}
        if cfg.use_point_cloud:
            dims['point_cloud'] = cfg.point_inputs
        self.normalizer = Normalizer(dims)
        self.point_encoder = (PointEncoder(cfg.point_inputs, list(cfg.encoder_channels), cfg.encoder_out)
                              if cfg.use_point_cloud else None)
        self.state_mlp = nn.Sequential(nn.Linear(cfg.state_dim, cfg.state_hidden), nn.ReLU(),
                                       nn.Linear(cfg.state_hidden, cfg.state_hidden))
        feat = cfg.state_hidden + (cfg.encoder_out if cfg.use_point_cloud else 0)
        cond = feat * cfg.n_obs_steps
        chunk = cfg.horizon * cfg.action_dim
        if cfg.head == 'diffusion':
            self.time_dim = 64
            self.head = Head(chunk, cond + self.time_dim, cfg.head_width, cfg.head_blocks, chunk)
            self.register_buffer('alphas_cumprod', cosine_alphas_cumprod(cfg.diffusion_train_steps),
                                 persistent=False)
        else:
            self.head = Head(0, cond, cfg.head_width, cfg.head_blocks, chunk)

    def fit_normalizer(self, point_cloud: np.ndarray | None, state: np.ndarray, action: np.ndarray) -> None:
        data = {'state': state, 'action': action}
        if self.cfg.use_point_cloud:
            data['point_cloud'] = point_cloud[..., :self.cfg.point_inputs]
        self.normalizer.fit(data)

    def encode(self, state: torch.Tensor, point_cloud: torch.Tensor | None) -> torch.Tensor:
        """(B, To, S) states and (B, To, N, C) clouds (raw units) -> (B, cond) features."""
        cfg = self.cfg
        b, to = state.shape[:2]
        if to != cfg.n_obs_steps:
            raise ValueError(f'expected {cfg.n_obs_steps} observed frames, got {to}')
        feats = [self.state_mlp(self.normalizer.normalize('state', state))]
        if cfg.use_point_cloud:
            if point_cloud is None:
                raise ValueError('this policy sees point clouds: pass point_cloud (B, To, N, C)')
            pts = self.normalizer.normalize('point_cloud', point_cloud[..., :cfg.point_inputs])
            feats.insert(0, self.point_encoder(pts.flatten(0, 1)).view(b, to, -1))
        return torch.cat(feats, dim=-1).flatten(1)

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        cond = self.encode(batch['state'], batch.get('point_cloud'))
        target = self.normalizer.normalize('action', batch['action']).flatten(1)
        if self.cfg.head == 'regression':
            return F.mse_loss(self.head(cond), target)
        # DDPM with the clean-sample target (DP3's prediction_type: sample)
        t = torch.randint(0, self.cfg.diffusion_train_steps, (len(target),), device=target.device)
        a = self.alphas_cumprod[t][:, None]
        noisy = a.sqrt() * target + (1 - a).sqrt() * torch.randn_like(target)
        cond_t = torch.cat([cond, timestep_embedding(t, self.time_dim)], dim=-1)
        return F.mse_loss(self.head(cond_t, noisy), target)

    @torch.no_grad()
    def predict(self, state: torch.Tensor, point_cloud: torch.Tensor | None = None,
                generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, horizon, A) actions in data units. Diffusion starts from noise drawn with `generator`."""
        cfg = self.cfg
        cond = self.encode(state, point_cloud)
        if cfg.head == 'regression':
            out = self.head(cond)
        else:
            out = self._ddim(cond, generator)
        return self.normalizer.unnormalize('action', out.view(-1, cfg.horizon, cfg.action_dim))

    def _ddim(self, cond: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """Deterministic DDIM (eta = 0) over `diffusion_inference_steps` evenly spaced noise levels."""
        cfg = self.cfg
        n, k = cfg.diffusion_train_steps, cfg.diffusion_inference_steps
        steps = (np.arange(k)[::-1] * (n // k)).astype(np.int64)
        x = torch.randn(len(cond), cfg.horizon * cfg.action_dim, generator=generator, device='cpu').to(cond.device)
        for i, t in enumerate(steps):
            a = self.alphas_cumprod[t]
            a_prev = self.alphas_cumprod[steps[i + 1]] if i + 1 < len(steps) else torch.ones_like(a)
            tt = torch.full((len(cond),), int(t), device=cond.device)
            x0 = self.head(torch.cat([cond, timestep_embedding(tt, self.time_dim)], dim=-1), x).clamp(-1, 1)
            eps = (x - a.sqrt() * x0) / (1 - a).sqrt()
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
        return x

    def act(self, state: torch.Tensor, point_cloud: torch.Tensor | None = None,
            generator: torch.Generator | None = None) -> torch.Tensor:
        """The `n_action_steps` actions to execute now: (B, k, A), from the newest observed frame on."""
        start = self.cfg.n_obs_steps - 1
        return self.predict(state, point_cloud, generator)[:, start:start + self.cfg.n_action_steps]
