"""VGG16 feature extractor in plain torch (torchvision does not import beside the CPU torch here).

Weights are never downloaded: the user passes a path to torchvision's `vgg16` state dict (`.pth`, loaded with
`weights_only=True`, or `.safetensors`); only the `features.*` tensors are used.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

# torchvision vgg16 `features` layout: numbers are conv widths, 'M' max-pool
_CFG = [64, 64, 'M', 128, 128, 'M', 256, 256, 256, 'M', 512, 512, 512, 'M', 512, 512, 512, 'M']
TAPS = (3, 8, 15, 22)   # relu1_2, relu2_2, relu3_3, relu4_3 (indices in `features`): the perceptual loss
LPIPS_TAPS = (3, 8, 15, 22, 29)   # + relu5_3: the five layers LPIPS compares
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def load_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict from .safetensors or .pth/.pt (weights only: no arbitrary unpickling)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'weights file {path} does not exist')
    if path.suffix == '.safetensors':
        from safetensors.torch import load_file

        return load_file(str(path))
    obj = torch.load(str(path), map_location='cpu', weights_only=True)
    return obj.get('state_dict', obj) if isinstance(obj, dict) else obj


class VGG16Features(nn.Module):
    def __init__(self, weights: str | Path | None = None, taps: tuple[int, ...] = TAPS):
        super().__init__()
        self.taps = taps
        layers: list[nn.Module] = []
        ch = 3
        for v in _CFG:
            if v == 'M':
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(ch, v, 3, padding=1), nn.ReLU(inplace=False)]
                ch = v
        self.features = nn.Sequential(*layers[: max(taps) + 1])   # up to the last tap
        self.register_buffer('mean', torch.tensor(_MEAN).view(1, 3, 1, 1))
        self.register_buffer('std', torch.tensor(_STD).view(1, 3, 1, 1))
        if weights is not None:
            state = {k[len('features.'):]: v for k, v in load_tensors(weights).items() if k.startswith('features.')}
            own = self.features.state_dict()
            missing = sorted(set(own) - set(state))
            if missing:
                raise ValueError(f'{weights}: not a torchvision vgg16 state dict (missing features.{missing[0]} ...)')
            self.features.load_state_dict({k: state[k] for k in own})
        self.requires_grad_(False)
        self.eval()

    def forward(self, rgb: torch.Tensor, normalized: bool = False) -> list[torch.Tensor]:
        """rgb in [-1, 1], (N, 3, H, W) -> activations at the taps (`normalized`: input already scaled)."""
        x = rgb if normalized else ((rgb + 1) / 2 - self.mean) / self.std
        taps = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in self.taps:
                taps.append(x)
        return taps
