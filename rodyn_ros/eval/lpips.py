"""LPIPS (Zhang et al. 2018, VGG variant) from user-provided weights: torchvision vgg16 + the lpips package's
linear layers (`weights/v0.1/vgg.pth`, keys `lin{0..4}.model.1.weight`). Nothing is downloaded."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..model.vgg import LPIPS_TAPS, VGG16Features, load_tensors

_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)
_CHANNELS = (64, 128, 256, 512, 512)


class LPIPS(nn.Module):
    def __init__(self, vgg_weights: str, lin_weights: str):
        super().__init__()
        self.vgg = VGG16Features(vgg_weights, taps=LPIPS_TAPS)
        state = load_tensors(lin_weights)
        self.lins = nn.ParameterList()
        for i, ch in enumerate(_CHANNELS):
            key = f'lin{i}.model.1.weight'
            if key not in state or tuple(state[key].shape) != (1, ch, 1, 1):
                raise ValueError(f'{lin_weights}: expected {key} of shape (1, {ch}, 1, 1) (lpips vgg.pth)')
            self.lins.append(nn.Parameter(state[key].float(), requires_grad=False))
        self.register_buffer('shift', torch.tensor(_SHIFT).view(1, 3, 1, 1))
        self.register_buffer('scale', torch.tensor(_SCALE).view(1, 3, 1, 1))
        self.eval()

    @torch.no_grad()
    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Per-image distance of (N, H, W, 3) uint8 images (lower is closer)."""
        def prep(x):
            x = x.permute(0, 3, 1, 2).float() / 127.5 - 1.0
            return (x - self.shift) / self.scale

        fa, fb = self.vgg(prep(pred), normalized=True), self.vgg(prep(target), normalized=True)
        total = torch.zeros(pred.shape[0])
        for a, b, w in zip(fa, fb, self.lins):
            diff = (F.normalize(a, dim=1) - F.normalize(b, dim=1)) ** 2
            total = total + F.conv2d(diff, w).mean(dim=(1, 2, 3))
        return total
