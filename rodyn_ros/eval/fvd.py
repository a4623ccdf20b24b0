"""FVD: the Fréchet distance between I3D features of real and imagined clips (Unterthiner et al. 2018).

The network is an Inception-v1 I3D in plain torch, laid out like the widely used PyTorch port of the
Kinetics-400 I3D (module names `Conv3d_1a_7x7`, `Mixed_3b.b0`, ..., `logits`, each unit a `conv3d` + `bn`),
so its state dict converts one to one. Its weights are loaded from a **safetensors** file given by path
(`--i3d-weights`); nothing is downloaded and nothing is unpickled. To make that file from the port's
`rgb_imagenet.pt` on a machine of your own:
`python -c "import torch, safetensors.torch as s; s.save_file(torch.load('rgb_imagenet.pt'), 'i3d.safetensors')"`.
Without weights FVD is reported as "not computed", never estimated.

Features: the 400 Kinetics logits averaged over time, as the original FVD. Inputs are resized to 224x224,
scaled to [-1, 1]; clips shorter than 16 frames are stretched to 16 by repeating frames (the network's
temporal strides need at least 9; the repetition is a documented deviation that FVD numbers at this clip
length depend on). The final pooling is a global average, which equals the port's fixed 2x7x7 pooling for
16 x 224 x 224 inputs and also works for other sizes. With few clips the covariance estimate is
rank-deficient and FVD is biased upwards: compare numbers only at equal clip counts.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

I3D_FRAMES = 16
I3D_SIZE = 224


def _same_pad(size: int, k: int, s: int) -> tuple[int, int]:
    """TensorFlow 'SAME' padding (front, back) for one dimension."""
    total = max(k - s, 0) if size % s == 0 else max(k - size % s, 0)
    return total // 2, total - total // 2


def _pad3d(x: torch.Tensor, kernel: tuple[int, int, int], stride: tuple[int, int, int]) -> torch.Tensor:
    t, h, w = x.shape[2:]
    (tf, tb), (hf, hb), (wf, wb) = (_same_pad(n, k, s) for n, k, s in zip((t, h, w), kernel, stride))
    return F.pad(x, (wf, wb, hf, hb, tf, tb))


class Unit3D(nn.Module):
    """Conv3d with 'SAME' padding, then BatchNorm (eps 1e-3) and ReLU."""

    def __init__(self, cin: int, cout: int, kernel=(1, 1, 1), stride=(1, 1, 1), bn: bool = True,
                 relu: bool = True, bias: bool = False):
        super().__init__()
        self.kernel, self.stride, self.relu = tuple(kernel), tuple(stride), relu
        self.conv3d = nn.Conv3d(cin, cout, self.kernel, self.stride, padding=0, bias=bias)
        self.bn = nn.BatchNorm3d(cout, eps=1e-3, momentum=0.01) if bn else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv3d(_pad3d(x, self.kernel, self.stride))
        if self.bn is not None:
            x = self.bn(x)
        return F.relu(x) if self.relu else x


class MaxPool3dSame(nn.Module):
    def __init__(self, kernel, stride):
        super().__init__()
        self.kernel, self.stride = tuple(kernel), tuple(stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.max_pool3d(_pad3d(x, self.kernel, self.stride), self.kernel, self.stride)


class Inception(nn.Module):
    """Four branches: 1x1; 1x1 -> 3x3; 1x1 -> 3x3; 3x3 max-pool -> 1x1."""

    def __init__(self, cin: int, oc: tuple[int, int, int, int, int, int]):
        super().__init__()
        self.b0 = Unit3D(cin, oc[0])
        self.b1a, self.b1b = Unit3D(cin, oc[1]), Unit3D(oc[1], oc[2], (3, 3, 3))
        self.b2a, self.b2b = Unit3D(cin, oc[3]), Unit3D(oc[3], oc[4], (3, 3, 3))
        self.b3a, self.b3b = MaxPool3dSame((3, 3, 3), (1, 1, 1)), Unit3D(cin, oc[5])
        self.out_channels = oc[0] + oc[2] + oc[4] + oc[5]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.b0(x), self.b1b(self.b1a(x)), self.b2b(self.b2a(x)), self.b3b(self.b3a(x))], 1)


MIXED = [('Mixed_3b', (64, 96, 128, 16, 32, 32)), ('Mixed_3c', (128, 128, 192, 32, 96, 64)),
         ('MaxPool3d_4a_3x3', ((3, 3, 3), (2, 2, 2))),
         ('Mixed_4b', (192, 96, 208, 16, 48, 64)), ('Mixed_4c', (160, 112, 224, 24, 64, 64)),
         ('Mixed_4d', (128, 128, 256, 24, 64, 64)), ('Mixed_4e', (112, 144, 288, 32, 64, 64)),
         ('Mixed_4f', (256, 160, 320, 32, 128, 128)), ('MaxPool3d_5a_2x2', ((2, 2, 2), (2, 2, 2))),
         ('Mixed_5b', (256, 160, 320, 32, 128, 128)), ('Mixed_5c', (384, 192, 384, 48, 128, 128))]


class I3D(nn.Module):
    """Inception-v1 I3D: (B, 3, T, H, W) in [-1, 1] -> (B, num_classes) logits averaged over time."""

    def __init__(self, num_classes: int = 400):
        super().__init__()
        self.Conv3d_1a_7x7 = Unit3D(3, 64, (7, 7, 7), (2, 2, 2))
        self.MaxPool3d_2a_3x3 = MaxPool3dSame((1, 3, 3), (1, 2, 2))
        self.Conv3d_2b_1x1 = Unit3D(64, 64)
        self.Conv3d_2c_3x3 = Unit3D(64, 192, (3, 3, 3))
        self.MaxPool3d_3a_3x3 = MaxPool3dSame((1, 3, 3), (1, 2, 2))
        self.order = ['Conv3d_1a_7x7', 'MaxPool3d_2a_3x3', 'Conv3d_2b_1x1', 'Conv3d_2c_3x3', 'MaxPool3d_3a_3x3']
        c = 192
        for name, spec in MIXED:
            if name.startswith('MaxPool'):
                self.add_module(name, MaxPool3dSame(*spec))
            else:
                block = Inception(c, spec)
                self.add_module(name, block)
                c = block.out_channels
            self.order.append(name)
        self.logits = Unit3D(c, num_classes, bn=False, relu=False, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for name in self.order:
            x = getattr(self, name)(x)
        x = F.adaptive_avg_pool3d(x, (x.shape[2], 1, 1))        # spatial global average, keep time
        x = self.logits(x)                                      # (B, classes, T', 1, 1)
        return x.mean(dim=(2, 3, 4))


def load_i3d(path: str | Path, device: torch.device | str = 'cpu') -> I3D:
    """I3D with weights from a safetensors file; a file that does not fit is a clear error."""
    from safetensors.torch import load_file

    from ..model.checkpoint import CheckpointError, load_into

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f'I3D weights {path}: no such file')
    if path.suffix != '.safetensors':
        raise CheckpointError(f'I3D weights {path}: expected a .safetensors file (pickles are never loaded)')
    tensors = load_file(str(path))
    classes = tensors.get('logits.conv3d.weight')
    net = I3D(num_classes=int(classes.shape[0]) if classes is not None else 400)
    try:
        load_into(net, tensors)
    except CheckpointError as exc:
        raise CheckpointError(f'I3D weights {path}: {exc}') from exc
    return net.to(device).eval()


def i3d_inputs(clips: torch.Tensor, size: int = I3D_SIZE, frames: int = I3D_FRAMES) -> torch.Tensor:
    """(N, T, H, W, 3) uint8 clips -> (N, 3, T', size, size) floats in [-1, 1], T' >= frames (repeats)."""
    x = clips.float().permute(0, 1, 4, 2, 3) / 127.5 - 1.0                 # (N, T, 3, H, W)
    n, t = x.shape[:2]
    if t < frames:
        x = x.repeat_interleave(-(-frames // t), dim=1)[:, :max(frames, t)]
    if x.shape[-1] != size or x.shape[-2] != size:
        x = F.interpolate(x.flatten(0, 1), size=(size, size), mode='bilinear', align_corners=False)
        x = x.view(n, -1, 3, size, size)
    return x.permute(0, 2, 1, 3, 4).contiguous()


@torch.no_grad()
def i3d_features(net: I3D, clips: torch.Tensor, batch: int = 4, size: int = I3D_SIZE) -> np.ndarray:
    device = next(net.parameters()).device
    out = [net(i3d_inputs(clips[i:i + batch], size).to(device)).cpu() for i in range(0, clips.shape[0], batch)]
    return torch.cat(out).double().numpy()


def frechet_distance(mu1: np.ndarray, cov1: np.ndarray, mu2: np.ndarray, cov2: np.ndarray) -> float:
    """||mu1 - mu2||^2 + Tr(S1 + S2 - 2 (S1 S2)^(1/2)).

    Tr((S1 S2)^(1/2)) = sum of sqrt(eigenvalues of S1^(1/2) S2 S1^(1/2)), a symmetric PSD matrix, so only
    symmetric eigendecompositions are needed (stable for the rank-deficient covariances of few clips)."""
    mu1, mu2 = np.asarray(mu1, np.float64), np.asarray(mu2, np.float64)
    cov1, cov2 = np.asarray(cov1, np.float64), np.asarray(cov2, np.float64)
    w, v = np.linalg.eigh((cov1 + cov1.T) / 2)
    sqrt1 = (v * np.sqrt(np.clip(w, 0, None))) @ v.T
    m = sqrt1 @ cov2 @ sqrt1
    cross = np.sqrt(np.clip(np.linalg.eigvalsh((m + m.T) / 2), 0, None)).sum()
    return float(((mu1 - mu2) ** 2).sum() + np.trace(cov1) + np.trace(cov2) - 2 * cross)


def fvd_from_features(real: np.ndarray, fake: np.ndarray) -> float:
    """FVD between two (N, D) feature sets (N >= 2 each)."""
    if real.shape[0] < 2 or fake.shape[0] < 2:
        raise ValueError('FVD needs at least 2 clips per set')
    return frechet_distance(real.mean(0), np.cov(real, rowvar=False), fake.mean(0), np.cov(fake, rowvar=False))
