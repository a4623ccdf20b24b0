"""Image, depth and mask metrics (torch, batched).

SSIM: the one implementation used everywhere here is Wang et al.'s, as in skimage `structural_similarity(
gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1)` and pytorch-msssim `ssim(
win_size=11, win_sigma=1.5, data_range=1)`: an 11x11 Gaussian window (sigma 1.5), K1 = 0.01, K2 = 0.03,
population statistics, averaged over the valid (unpadded) region and the RGB channels.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def _to_float01(rgb: torch.Tensor) -> torch.Tensor:
    """(N, H, W, 3) uint8 or float in [0, 1] -> (N, 3, H, W) float64 in [0, 1]."""
    x = rgb.double() / 255.0 if rgb.dtype == torch.uint8 else rgb.double()
    return x.permute(0, 3, 1, 2)


def psnr(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-image PSNR in dB of (N, H, W, 3) images (uint8 or [0, 1]); identical images give 100 dB (capped)."""
    mse = (_to_float01(pred) - _to_float01(target)).pow(2).flatten(1).mean(1)
    return (10 * torch.log10(1.0 / mse.clamp(min=1e-10))).clamp(max=100.0)


def masked_psnr(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """PSNR over the pixels where `mask` (N, H, W) is set (NaN for frames with an empty mask)."""
    err = (_to_float01(pred) - _to_float01(target)).pow(2).mean(1)      # (N, H, W)
    m = mask.double()
    n = m.flatten(1).sum(1)
    mse = (err * m).flatten(1).sum(1) / n.clamp(min=1)
    out = (10 * torch.log10(1.0 / mse.clamp(min=1e-10))).clamp(max=100.0)
    return torch.where(n > 0, out, torch.full_like(out, float('nan')))


def object_moved(real: torch.Tensor, last: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(N,) bool: the frame's pixels inside `mask` (N, H, W) differ from the newest context frame's `last`
    (N, H, W, 3): the object moved, or the arm passed over it. On the other frames copy-last-frame is exact
    (100 dB), so a mean of per-frame object PSNR mixes saturated static frames with the ones that matter;
    reporting the two groups apart keeps the figure readable."""
    diff = (_to_float01(real) - _to_float01(last)).abs().amax(1) > 0.5 / 255     # (N, H, W)
    return (diff & mask.bool()).flatten(1).any(1)


CHANGED_THRESHOLD = 8 / 255    # a pixel changed: some channel differs from the newest context frame by more
CHANGED_MIN_PIXELS = 3         # a frame counts when at least this many object pixels changed


def changed_object_pixels(real: torch.Tensor, last: torch.Tensor, mask: torch.Tensor,
                          threshold: float = CHANGED_THRESHOLD, min_pixels: int = CHANGED_MIN_PIXELS) -> torch.Tensor:
    """(N, H, W) bool: object pixels (`mask`) whose colour changed by more than `threshold` in some channel
    against the newest context frame `last`, in frames with at least `min_pixels` of them (the stricter split
    than `object_moved`: a one-level flicker of a still object is not motion; docs/model.md "Objects that
    move")."""
    changed = ((_to_float01(real) - _to_float01(last)).abs().amax(1) > threshold) & mask.bool()
    enough = changed.flatten(1).sum(1) >= min_pixels
    return changed & enough[:, None, None]


def pooled_psnr(pred: torch.Tensor, target: torch.Tensor, sel: torch.Tensor) -> float:
    """PSNR of the squared error pooled over every selected pixel (`sel` (N, H, W)) of all N frames, so a frame
    with 3 changed pixels weighs 3 and one with 300 weighs 300; NaN when nothing is selected."""
    n = int(sel.sum())
    if n == 0:
        return float('nan')
    err = (_to_float01(pred) - _to_float01(target)).pow(2).mean(1)
    mse = float((err * sel.double()).sum()) / n
    return min(100.0, 10 * float(torch.log10(torch.tensor(1.0 / max(mse, 1e-10)))))


def _gaussian(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-x ** 2 / (2 * sigma ** 2))
    return g / g.sum()


def ssim(pred: torch.Tensor, target: torch.Tensor, win: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Per-image SSIM of (N, H, W, 3) images (see the module docstring for the exact definition)."""
    x, y = _to_float01(pred), _to_float01(target)
    c = x.shape[1]
    g = _gaussian(win, sigma).to(x.device)
    kh = g.view(1, 1, 1, win).repeat(c, 1, 1, 1)
    kv = g.view(1, 1, win, 1).repeat(c, 1, 1, 1)

    def blur(z):
        return F.conv2d(F.conv2d(z, kh, groups=c), kv, groups=c)

    mu_x, mu_y = blur(x), blur(y)
    sxx = blur(x * x) - mu_x ** 2
    syy = blur(y * y) - mu_y ** 2
    sxy = blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (sxx + syy + c2))
    return s.flatten(1).mean(1)


def depth_errors(pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """AbsRel, RMSE (m) and delta < 1.25 per frame over pixels valid (finite, > 0) in both (N, H, W)."""
    valid = torch.isfinite(pred) & torch.isfinite(target) & (target > 0) & (pred > 0)
    p = torch.where(valid, pred.double(), torch.ones_like(pred, dtype=torch.float64))
    t = torch.where(valid, target.double(), torch.ones_like(target, dtype=torch.float64))
    n = valid.flatten(1).sum(1).clamp(min=1)
    v = valid.double()
    absrel = ((p - t).abs() / t * v).flatten(1).sum(1) / n
    rmse = torch.sqrt(((p - t) ** 2 * v).flatten(1).sum(1) / n)
    delta = ((torch.maximum(p / t, t / p) < 1.25).double() * v).flatten(1).sum(1) / n
    empty = valid.flatten(1).sum(1) == 0
    nan = torch.full_like(absrel, float('nan'))
    return {'absrel': torch.where(empty, nan, absrel), 'rmse': torch.where(empty, nan, rmse),
            'delta1': torch.where(empty, nan, delta)}


def mask_iou(pred_prob: torch.Tensor, target: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """Per-frame IoU of (N, H, W) masks; two empty masks count as 1."""
    p = pred_prob >= threshold
    t = target > 0
    inter = (p & t).flatten(1).sum(1).double()
    union = (p | t).flatten(1).sum(1).double()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(inter))
