"""A DrQ-v2-style actor-critic (Yarats et al. 2021) on stacked 64x64 rgb (+ depth) frames and the 8-D EE state:
random-shift augmentation, a conv encoder trained by the critic, twin Q with clipped double-Q targets on n-step
returns, a deterministic tanh actor with scheduled Gaussian exploration noise (clipped in the target).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ConfigError


@dataclass
class DrQConfig:
    channels: int = 32                 # conv channels
    strides: list[int] = field(default_factory=lambda: [2, 1, 1, 1])   # one 3x3 conv per entry
    feature_dim: int = 50              # trunk output (LayerNorm + tanh)
    hidden_dim: int = 1024             # actor / critic MLP width
    lr: float = 1e-4
    critic_tau: float = 0.01           # target critic EMA rate
    std_init: float = 1.0              # exploration std schedule: linear from std_init ...
    std_final: float = 0.1             # ... to std_final ...
    std_steps: int = 500_000           # ... over this many agent steps
    std_clip: float = 0.3              # target-policy noise clip
    shift_pad: int = 4                 # random-shift augmentation: replicate-pad and crop back (pixels)
    gamma: float = 0.99                # discount per agent step (the replay's n-step discount uses it too)
    reward_scale: float = 1.0          # rewards are multiplied by this before the TD target

    def __post_init__(self) -> None:
        if not self.strides or any(s < 1 for s in self.strides) or self.channels < 1:
            raise ConfigError(f'need >= 1 conv layer with stride >= 1 and channels >= 1, got {self.strides}, '
                             f'{self.channels}')

    def std(self, step: int) -> float:
        mix = min(max(step / max(self.std_steps, 1), 0.0), 1.0)
        return (1.0 - mix) * self.std_init + mix * self.std_final


class RandomShiftsAug(nn.Module):
    """DrQ's augmentation: pad by `pad` (replicate) and crop a random (H, W) window, per image, bilinear."""

    def __init__(self, pad: int):
        super().__init__()
        self.pad = pad

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        if self.pad == 0:
            return x
        n, _, h, w = x.shape
        if h != w:
            raise ValueError(f'random shifts need square images, got {h}x{w}')
        x = F.pad(x, (self.pad,) * 4, mode='replicate')
        eps = 1.0 / (h + 2 * self.pad)
        arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * self.pad, device=x.device)[:h]
        arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
        base = torch.cat([arange, arange.transpose(1, 0)], dim=2).unsqueeze(0).repeat(n, 1, 1, 1)
        shift = torch.randint(0, 2 * self.pad + 1, (n, 1, 1, 2), device=x.device, generator=generator,
                              dtype=x.dtype) * (2.0 / (h + 2 * self.pad))
        return F.grid_sample(x, base + shift, padding_mode='zeros', align_corners=False)


class Encoder(nn.Module):
    def __init__(self, in_channels: int, resolution: int, cfg: DrQConfig):
        super().__init__()
        layers, c = [], in_channels
        for s in cfg.strides:
            layers += [nn.Conv2d(c, cfg.channels, 3, stride=s), nn.ReLU()]
            c = cfg.channels
        self.convnet = nn.Sequential(*layers)
        with torch.no_grad():
            self.repr_dim = int(self.convnet(torch.zeros(1, in_channels, resolution, resolution)).numel())

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.convnet(pixels / 255.0 - 0.5).flatten(1)


class Actor(nn.Module):
    def __init__(self, repr_dim: int, state_dim: int, action_dim: int, cfg: DrQConfig):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(repr_dim, cfg.feature_dim), nn.LayerNorm(cfg.feature_dim), nn.Tanh())
        self.policy = nn.Sequential(nn.Linear(cfg.feature_dim + state_dim, cfg.hidden_dim), nn.ReLU(),
                                    nn.Linear(cfg.hidden_dim, cfg.hidden_dim), nn.ReLU(),
                                    nn.Linear(cfg.hidden_dim, action_dim))

    def forward(self, h: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.policy(torch.cat([self.trunk(h), state], -1)))


class Critic(nn.Module):
    def __init__(self, repr_dim: int, state_dim: int, action_dim: int, cfg: DrQConfig):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(repr_dim, cfg.feature_dim), nn.LayerNorm(cfg.feature_dim), nn.Tanh())
        d = cfg.feature_dim + state_dim + action_dim

        def q() -> nn.Module:
            return nn.Sequential(nn.Linear(d, cfg.hidden_dim), nn.ReLU(), nn.Linear(cfg.hidden_dim, cfg.hidden_dim),
                                 nn.ReLU(), nn.Linear(cfg.hidden_dim, 1))
        self.q1, self.q2 = q(), q()

    def forward(self, h, state, action) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.trunk(h), state, action], -1)
        return self.q1(x), self.q2(x)


class DrQV2Agent:
    """Acts on {'pixels': (C, H, W) uint8, 'state': (S,)} observations (see rl/replay.py) with actions in
    [-1, 1]^A; `update(batch, step)` takes one replay batch (`EpisodeReplay.sample` / `mixed_batch`)."""

    def __init__(self, in_channels: int, resolution: int, state_dim: int, action_dim: int, cfg: DrQConfig,
                 seed: int = 0, device: str | torch.device = 'cpu'):
        self.cfg, self.device, self.action_dim = cfg, torch.device(device), action_dim
        torch.manual_seed(seed)
        self.gen = torch.Generator(device=self.device).manual_seed(seed)
        self.encoder = Encoder(in_channels, resolution, cfg).to(self.device)
        r = self.encoder.repr_dim
        self.actor = Actor(r, state_dim, action_dim, cfg).to(self.device)
        self.critic = Critic(r, state_dim, action_dim, cfg).to(self.device)
        self.critic_target = Critic(r, state_dim, action_dim, cfg).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.aug = RandomShiftsAug(cfg.shift_pad)
        self.encoder_opt = torch.optim.Adam(self.encoder.parameters(), lr=cfg.lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.updates = 0

    def _t(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), device=self.device).float()

    @torch.no_grad()
    def act(self, pixels: np.ndarray, state: np.ndarray, step: int, eval_mode: bool) -> np.ndarray:
        """Actions (B, A) for observations (B, C, H, W) and (B, S): the actor's mean, plus N(0, std(step))
        noise clipped to [-1, 1] unless `eval_mode`."""
        mu = self.actor(self.encoder(self._t(pixels)), self._t(state))
        if not eval_mode:
            noise = torch.randn(mu.shape, generator=self.gen, device=self.device) * self.cfg.std(step)
            mu = (mu + noise).clamp(-1.0, 1.0)
        return mu.cpu().numpy().astype(np.float32)

    def update(self, batch: dict[str, np.ndarray], step: int) -> dict[str, float]:
        cfg = self.cfg
        pix = self.aug(self._t(batch['pixels']), self.gen)
        nxt = self.aug(self._t(batch['next_pixels']), self.gen)
        state, next_state = self._t(batch['state']), self._t(batch['next_state'])
        action = self._t(batch['action'])
        reward = self._t(batch['reward'])[:, None] * cfg.reward_scale
        discount = self._t(batch['discount'])[:, None]
        h = self.encoder(pix)
        with torch.no_grad():
            h_next = self.encoder(nxt)
            mu = self.actor(h_next, next_state)
            noise = (torch.randn(mu.shape, generator=self.gen, device=self.device) * cfg.std(step)).clamp(
                -cfg.std_clip, cfg.std_clip)
            q1t, q2t = self.critic_target(h_next, next_state, (mu + noise).clamp(-1.0, 1.0))
            target = reward + discount * torch.min(q1t, q2t)
        q1, q2 = self.critic(h, state, action)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.encoder_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.encoder_opt.step()
        # actor on detached features
        h = h.detach()
        mu = self.actor(h, state)
        q1, q2 = self.critic(h, state, mu)
        actor_loss = -torch.min(q1, q2).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters()):
                tp.lerp_(p, cfg.critic_tau)
        self.updates += 1
        return {'critic_loss': float(critic_loss.detach()), 'actor_loss': float(actor_loss.detach()),
                'q': float(q1.detach().mean()),
                'target_q': float(target.mean())}

    def state_dict(self) -> dict[str, dict]:
        return {'encoder': self.encoder.state_dict(), 'actor': self.actor.state_dict(),
                'critic': self.critic.state_dict(), 'critic_target': self.critic_target.state_dict()}
