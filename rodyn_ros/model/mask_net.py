"""A small network that extracts the robot mask from RGB + depth (the node's `learned` mask source).

Trained by `rodyn train-mask` on a clip store's masks and shipped next to the default world model. A
four-level conv encoder-decoder with skip connections at the model resolution; ~0.1 M parameters, a few
milliseconds per 64x64 frame on a CPU core.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class MaskNetConfig:
    resolution: int = 64
    channels: int = 16
    depth_mean: float = 1.0
    depth_std: float = 0.5

    def __post_init__(self) -> None:
        from . import limits as L  # bounds documented there
        L.check_int('resolution', self.resolution, 8, L.MAX_RESOLUTION)
        if self.resolution % 8:   # three 2x poolings, then upsampling back onto the skips
            raise ValueError(f'resolution {self.resolution} is not a multiple of 8')
        L.check_int('channels', self.channels, 4, L.MAX_CHANNELS)
        if self.channels % 4:     # GroupNorm(4, channels)
            raise ValueError(f'channels {self.channels} is not a multiple of 4')
        L.check_float('depth_mean', self.depth_mean, -L.MAX_ABS_VALUE, L.MAX_ABS_VALUE)
        L.check_float('depth_std', self.depth_std, 0.0, L.MAX_ABS_VALUE, lo_open=True)


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(4, cout), nn.SiLU(),
                         nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(4, cout), nn.SiLU())


class MaskNet(nn.Module):
    def __init__(self, cfg: MaskNetConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        self.enc = nn.ModuleList([_block(5, c), _block(c, 2 * c), _block(2 * c, 4 * c)])
        self.mid = _block(4 * c, 4 * c)
        self.dec = nn.ModuleList([_block(8 * c, 2 * c), _block(4 * c, c), _block(2 * c, c)])
        self.out = nn.Conv2d(c, 1, 1)

    def inputs(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """rgb (N, H, W, 3) uint8, depth (N, H, W) metres NaN invalid -> (N, 5, H, W)."""
        x = rgb.permute(0, 3, 1, 2).float() / 127.5 - 1
        valid = torch.isfinite(depth)
        d = torch.where(valid, (depth - self.cfg.depth_mean) / self.cfg.depth_std, torch.zeros_like(depth))
        return torch.cat([x, d[:, None].float(), valid[:, None].float()], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for blk in self.enc:
            x = blk(x)
            skips.append(x)
            x = F.max_pool2d(x, 2)
        x = self.mid(x)
        for blk, skip in zip(self.dec, reversed(skips)):
            x = F.interpolate(x, scale_factor=2, mode='nearest')
            x = blk(torch.cat([x, skip], dim=1))
        return self.out(x)[:, 0]

    @torch.no_grad()
    def predict(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """(N, H, W) robot-mask probabilities."""
        return torch.sigmoid(self(self.inputs(rgb, depth)))
